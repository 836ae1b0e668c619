// Headless display of a relit mesh: per-vertex linear radiance, optionally
// multiplied by a procedural marble factor evaluated per fragment.
//
// The host (app/render_gl.py) uploads u_view_proj as column-major P @ V
// (app/camera.py), renders into a float32 target and reads linear radiance back,
// so nothing here clamps, tone-maps or gamma-encodes.
//
// Marble (u_texture == 1): Perlin-style gradient noise on an integer lattice
// (pcg3d hash -> pseudo-random gradient, quintic fade), turbulence as a sum of
// |noise| octaves, and sine stripes along x perturbed by the turbulence.  The
// factor is 1 on the light stone and u_vein_colour in the darkest veins; its
// mean over a surface is about 0.8.  The pattern lives in object space,
// normalised by the bounding sphere: p = (position - u_marble_centre) * u_marble_scale.

#if defined VERTEX_SHADER

in vec3 in_pos;        // mesh vertex (mesh units, world = object space)
in vec3 in_radiance;   // linear radiance of the vertex (env-map units)

uniform mat4 u_view_proj;
uniform vec3 u_marble_centre;
uniform float u_marble_scale;

// With MSAA the fragment shader runs once per pixel.  At a pixel that a triangle
// covers only in part, plain interpolation evaluates at the pixel centre, outside the
// triangle, and extrapolates the per-vertex radiance: negative or overshooting values
// along silhouettes.  ``centroid`` keeps the evaluation point inside the covered part.
// The perspective division is done here by hand (``noperspective`` attributes carry
// a / w and 1 / w): Mesa's llvmpipe evaluates perspective-correct centroid
// attributes with 1 / w taken at the pixel centre, which scales even a constant
// attribute by up to 1.5% near edges; linear attributes at the centroid are exact.
noperspective centroid out vec4 v_radiance_w;    // (radiance / w, 1 / w)
noperspective centroid out vec3 v_marble_pos_w;  // marble position / w

void main() {
    gl_Position = u_view_proj * vec4(in_pos, 1.0);
    float inv_w = 1.0 / gl_Position.w;
    v_radiance_w = vec4(in_radiance * inv_w, inv_w);
    v_marble_pos_w = (in_pos - u_marble_centre) * u_marble_scale * inv_w;
}

#elif defined FRAGMENT_SHADER

noperspective centroid in vec4 v_radiance_w;
noperspective centroid in vec3 v_marble_pos_w;

uniform int u_texture;        // 0: plain vertex radiance, 1: times the marble factor
uniform float u_turbulence;   // phase amplitude of the turbulence in the stripes (radians)
uniform float u_stripes;      // stripe frequency along x (radians per unit of p)
uniform vec3 u_vein_colour;   // factor in the darkest veins

out vec4 f_colour;

uvec3 pcg3d(uvec3 v) {
    v = v * 1664525u + 1013904223u;
    v.x += v.y * v.z; v.y += v.z * v.x; v.z += v.x * v.y;
    v ^= v >> 16u;
    v.x += v.y * v.z; v.y += v.z * v.x; v.z += v.x * v.y;
    return v;
}

// Pseudo-random unit gradient of a lattice point.
vec3 lattice_gradient(ivec3 c) {
    uvec3 h = pcg3d(uvec3(c));
    vec3 g = vec3(h & uvec3(0xFFFFu)) / 32767.5 - 1.0;
    return normalize(g + vec3(1e-4));
}

// Gradient noise in about [-1, 1], zero at lattice points.
float gradient_noise(vec3 p) {
    ivec3 i = ivec3(floor(p));
    vec3 f = p - floor(p);
    vec3 w = f * f * f * (f * (f * 6.0 - 15.0) + 10.0);
    float n000 = dot(lattice_gradient(i + ivec3(0, 0, 0)), f - vec3(0, 0, 0));
    float n100 = dot(lattice_gradient(i + ivec3(1, 0, 0)), f - vec3(1, 0, 0));
    float n010 = dot(lattice_gradient(i + ivec3(0, 1, 0)), f - vec3(0, 1, 0));
    float n110 = dot(lattice_gradient(i + ivec3(1, 1, 0)), f - vec3(1, 1, 0));
    float n001 = dot(lattice_gradient(i + ivec3(0, 0, 1)), f - vec3(0, 0, 1));
    float n101 = dot(lattice_gradient(i + ivec3(1, 0, 1)), f - vec3(1, 0, 1));
    float n011 = dot(lattice_gradient(i + ivec3(0, 1, 1)), f - vec3(0, 1, 1));
    float n111 = dot(lattice_gradient(i + ivec3(1, 1, 1)), f - vec3(1, 1, 1));
    float nx00 = mix(n000, n100, w.x);
    float nx10 = mix(n010, n110, w.x);
    float nx01 = mix(n001, n101, w.x);
    float nx11 = mix(n011, n111, w.x);
    return 1.6 * mix(mix(nx00, nx10, w.y), mix(nx01, nx11, w.y), w.z);
}

// Sum of |noise| over five octaves (Perlin's turbulence), about [0, 1.5].
float turbulence(vec3 p) {
    float sum = 0.0;
    float amplitude = 1.0;
    for (int octave = 0; octave < 5; ++octave) {
        sum += amplitude * abs(gradient_noise(p));
        p = p * 2.0 + vec3(17.13, 3.71, 29.97);   // offset decorrelates the octaves
        amplitude *= 0.5;
    }
    return sum;
}

vec3 marble_factor(vec3 p) {
    float phase = u_stripes * p.x + u_turbulence * turbulence(p);
    float light = 0.5 + 0.5 * sin(phase);          // 0 in the veins, 1 between them
    float vein = pow(1.0 - light, 4.0);            // narrow dark veins
    return mix(vec3(1.0), u_vein_colour, vein);
}

void main() {
    vec3 radiance = v_radiance_w.xyz / v_radiance_w.w;
    if (u_texture == 1) {
        radiance *= marble_factor(v_marble_pos_w / v_radiance_w.w);
    }
    f_colour = vec4(radiance, 1.0);
}

#endif
