// Visibility cube maps by instanced rasterisation into a tile atlas.
//
// One instance = one (sample point, cube face) pair, drawn into one R x R tile
// of a large single-channel framebuffer (the tile index is an instance attribute,
// so a multi-draw of mesh clusters can give each cluster its own list of tiles).  Every fragment that survives means
// "something lies in this texel's direction": the host clears to 0 and reads
// 0 as visible.  There is no depth test (any hit occludes), and no culling:
// back faces occlude too.
//
// Face projection (bake/cubemap.py): for r = p - eye,
//   x_clip = dot(r, U[f]) = sc,  y_clip = dot(r, V[f]) = tc,  w = dot(r, M[f]) = ma,
// so the tile-local NDC is (u, v) and texel (row, col) of the face is pixel
// (col, row) of its tile counted from the bottom-left, as glReadPixels returns it.
// The tile is placed in the atlas by an affine map applied in clip space
// (scaled x plus offset * w), which keeps the perspective divide intact.
//
// Clip distances (host enables GL_CLIP_DISTANCE0..4):
//   0: dot(r, n) >= -u_horizon_eps |r|, the upper hemisphere of the sample (texels
//      below are discarded by the host anyway, so geometry there is dead work).
//      The angular tolerance (a few hundredths of a texel, well above the
//      rasteriser's sub-pixel snapping) keeps texels that lie on the horizon up
//      to round-off, which the host may classify as up, covered by geometry there;
//   1-4: the face frustum w +- x >= 0, w +- y >= 0, so a triangle only ever
//      rasterises inside its own tile.
// Near plane: z_clip = w - 2 near, i.e. an infinite-far projection clipping at w = near.

#if defined VERTEX_SHADER

in vec3 in_pos;      // mesh vertex (mesh units, recentred by the host)
in vec3 in_eye;      // per instance: origin + offset * normal
in vec3 in_normal;   // per instance: unit surface normal
in int in_face;      // per instance: cube face 0..5 (+X, -X, +Y, -Y, +Z, -Z)
in int in_tile;      // per instance: atlas tile, row-major from the bottom-left

uniform vec3 u_face_u[6];     // world axis of u (sc) per face
uniform vec3 u_face_v[6];     // world axis of v (tc) per face
uniform vec3 u_face_m[6];     // world axis of ma per face
uniform int u_tiles_per_row;  // tiles across the atlas
uniform vec2 u_tile_scale;    // tile size / atlas size, per axis
uniform float u_near;         // near clip distance along ma (mesh units)
uniform float u_horizon_eps;  // hemisphere clip tolerance (radians)

out float gl_ClipDistance[5];
flat out int v_tile;

void main() {
    vec3 r = in_pos - in_eye;
    float x = dot(r, u_face_u[in_face]);
    float y = dot(r, u_face_v[in_face]);
    float w = dot(r, u_face_m[in_face]);

    gl_ClipDistance[0] = dot(r, in_normal) + u_horizon_eps * length(r);
    gl_ClipDistance[1] = w - x;
    gl_ClipDistance[2] = w + x;
    gl_ClipDistance[3] = w - y;
    gl_ClipDistance[4] = w + y;

    int tile = in_tile;
    vec2 cell = vec2(float(tile % u_tiles_per_row), float(tile / u_tiles_per_row));
    // tile-local NDC t in [-1, 1] -> atlas NDC  t * scale + (2 cell + 1) * scale - 1
    vec2 centre = (2.0 * cell + 1.0) * u_tile_scale - 1.0;
    gl_Position = vec4(x * u_tile_scale.x + centre.x * w,
                       y * u_tile_scale.y + centre.y * w,
                       w - 2.0 * u_near,
                       w);
    v_tile = tile;
}

#elif defined FRAGMENT_SHADER

flat in int v_tile;

uniform int u_tiles_per_row;
uniform int u_resolution;   // R, tile size in pixels

out vec4 f_hit;

void main() {
    // Tile-local NDC of this pixel centre, from the window position (exact, and
    // free of the interpolation trouble of clip-space varyings near w = 0).
    ivec2 cell = ivec2(v_tile % u_tiles_per_row, v_tile / u_tiles_per_row);
    vec2 local = (gl_FragCoord.xy - vec2(cell * u_resolution)) / float(u_resolution) * 2.0 - 1.0;
    if (abs(local.x) > 1.0 || abs(local.y) > 1.0) {
        discard;   // safety net: the frustum clip distances already keep us inside the tile
    }
    f_hit = vec4(1.0);
}

#endif
