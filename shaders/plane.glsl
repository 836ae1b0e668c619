// Optional ground plane: a horizontal square at y = u_height whose linear
// radiance is an image supplied by the caller (app/render_gl.py PlaneSpec).
//
// The image (Hp, Wp, 3) covers x in [x0, x0 + size] along its columns and
// z in [z0, z0 + size] along its rows (row 0 at z0); texel (i, j) has its
// centre at x0 + (j + 0.5) size / Wp, z0 + (i + 0.5) size / Hp.  It is
// uploaded row 0 first, so texture coordinate t = (z - z0) / size, and read
// with bilinear filtering, clamped at the edges.

#if defined VERTEX_SHADER

in vec2 in_st;               // corner of the unit square, (0,0)..(1,1)

uniform mat4 u_view_proj;
uniform vec2 u_origin;       // (x0, z0), mesh units
uniform float u_size;        // side length, mesh units
uniform float u_height;      // y of the plane, mesh units

out vec2 v_st;

void main() {
    vec2 xz = u_origin + in_st * u_size;
    gl_Position = u_view_proj * vec4(xz.x, u_height, xz.y, 1.0);
    v_st = in_st;
}

#elif defined FRAGMENT_SHADER

in vec2 v_st;

uniform sampler2D u_radiance;   // RGB32F plane radiance image

out vec4 f_colour;

void main() {
    f_colour = vec4(texture(u_radiance, v_st).rgb, 1.0);
}

#endif
