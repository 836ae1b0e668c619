// Full-screen environment background.
//
// One triangle covers the viewport.  For every pixel the fragment shader turns
// its window position into NDC, maps the far-plane point (ndc.x, ndc.y, 1)
// through u_inv_view_proj = inverse(P @ R), where R is the view rotation
// without the eye translation (a direction does not depend on where the eye
// is), and looks the direction up in the environment.
//
// u_environment is a real samplerCube.  The host uploads the faces of a
// bake.cubemap array (6, N, N, 3) in OpenGL order +X, -X, +Y, -Y, +Z, -Z with
// row 0 first; OpenGL's cube lookup selects the face and (s, t) with exactly the
// sc/tc/ma table of bake/cubemap.py, and t = (row + 0.5) / N for the row
// uploaded row-th, so direction d reads texel direction_to_texel(d) unchanged.
// (With no environment the host clears to a constant colour and skips this pass.)

#if defined VERTEX_SHADER

void main() {
    // Vertices (-1,-1), (3,-1), (-1,3): one triangle over the whole viewport.
    vec2 p = vec2(float((gl_VertexID & 1) << 2) - 1.0, float((gl_VertexID & 2) << 1) - 1.0);
    gl_Position = vec4(p, 0.0, 1.0);   // depth is irrelevant: drawn with the depth test off
}

#elif defined FRAGMENT_SHADER

uniform mat4 u_inv_view_proj;   // inverse(P @ R), column-major
uniform vec2 u_viewport;        // framebuffer size in pixels
uniform samplerCube u_environment;   // linear radiance, RGB32F

out vec4 f_colour;

void main() {
    vec2 ndc = gl_FragCoord.xy / u_viewport * 2.0 - 1.0;
    vec4 h = u_inv_view_proj * vec4(ndc, 1.0, 1.0);
    vec3 direction = normalize(h.xyz / h.w);
    f_colour = vec4(texture(u_environment, direction).rgb, 0.0);  // alpha 0: not the object
}

#endif
