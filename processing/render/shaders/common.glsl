// Shared by object.frag and ground.frag: equirect lookups, SH9 irradiance, PCSS shadows.
const float PI = 3.14159265358979;
#define BLOCKER_SAMPLES 16
#define PCF_SAMPLES 32
#define AMBIENT_BLOCKER_SAMPLES 8
#define AMBIENT_PCF_SAMPLES 16

// ---- equirect: u = 0.5 + atan2(x, -z) / (2 pi), v = acos(y) / pi, v = 0 the top row (+Y).
vec2 dir_to_uv(vec3 d) {
    d = normalize(d);
    float u = (abs(d.x) + abs(d.z) > 1e-12) ? 0.5 + atan(d.x, -d.z) / (2.0 * PI) : 0.5;
    float v = acos(clamp(d.y, -1.0, 1.0)) / PI;
    return vec2(u, v);
}

// Explicit lod 0: no derivatives, so no seam artefact where u wraps from 1 to 0.
// Above the first (below the last) row centre, blend linearly in polar angle towards the pole
// value (ring average of the edge rows, extrapolated on the CPU): first-order exact at the poles.
vec3 sample_equirect(sampler2D tex, vec3 d, vec3 pole_top, vec3 pole_bottom) {
    vec2 uv = dir_to_uv(d);
    float half_row = 0.5 / float(textureSize(tex, 0).y);
    vec3 c = textureLod(tex, uv, 0.0).rgb;
    if (uv.y < half_row) return mix(pole_top, c, uv.y / half_row);
    if (uv.y > 1.0 - half_row) return mix(pole_bottom, c, (1.0 - uv.y) / half_row);
    return c;
}

// ---- diffuse: E / pi from the irradiance map or from SH9 (real orthonormal basis on world x, y, z).
uniform sampler2D u_irr;
uniform vec3 u_irr_poles[2];
uniform int u_use_sh;
uniform vec3 u_sh[9];

vec3 sh_e_over_pi(vec3 n) {
    vec3 r = u_sh[0] * 0.282095
           + u_sh[1] * (0.488603 * n.y) + u_sh[2] * (0.488603 * n.z) + u_sh[3] * (0.488603 * n.x)
           + u_sh[4] * (1.092548 * n.x * n.y) + u_sh[5] * (1.092548 * n.y * n.z)
           + u_sh[6] * (0.315392 * (3.0 * n.z * n.z - 1.0))
           + u_sh[7] * (1.092548 * n.x * n.z) + u_sh[8] * (0.546274 * (n.x * n.x - n.y * n.y));
    return max(r, vec3(0.0));
}

vec3 diffuse_e_over_pi(vec3 n) {
    return (u_use_sh != 0) ? sh_e_over_pi(n) : sample_equirect(u_irr, n, u_irr_poles[0], u_irr_poles[1]);
}

// ---- shadowed sources: the K caster lights (rows 0..K-1 of u_src), then the sky regions of
// ambient.py (rows K..K+N-1), each with an orthographic tile in its atlas (R32F) storing light-space
// depth z = R - dot(p - c, L) in world units (0 at the near side of the casters' bounding sphere).
// Row texels: 0 = (direction towards the source, tan angular radius), 1 = (e1, world texel size),
// 2 = (e2, 0), 3 = (irradiance at normal incidence, 0), 4 = atlas tile (uv origin, uv size).
uniform sampler2D u_src;
uniform int u_nlights;
uniform int u_nambient;
uniform sampler2D u_atlas;           // caster lights
uniform sampler2D u_atlas_amb;       // sky regions
uniform vec3 u_bcentre;              // casters' bounding sphere centre
uniform float u_bradius;             // half extent of every tile (world units)

vec4 src_texel(int i, int k) { return texelFetch(u_src, ivec2(k, i), 0); }
vec3 src_dir(int i) { return src_texel(i, 0).xyz; }
vec3 src_irradiance(int i) { return src_texel(i, 3).rgb; }

float fetch_depth(sampler2D atlas, vec4 tile, vec2 st) {
    vec2 uv = st / u_bradius * 0.5 + 0.5;
    if (any(lessThan(uv, vec2(0.0))) || any(greaterThan(uv, vec2(1.0)))) return 1e30;
    return textureLod(atlas, tile.xy + uv * tile.zw, 0.0).r;
}

vec2 vogel(int k, int n, float rot) {
    float r = sqrt((float(k) + 0.5) / float(n));
    float a = float(k) * 2.39996323 + rot;
    return r * vec2(cos(a), sin(a));
}

float ign(vec2 p) {  // interleaved gradient noise: per-pixel rotation of the sample disc
    return fract(52.9829189 * fract(dot(p, vec2(0.06711056, 0.00583715))));
}

// PCSS visibility (1 = fully lit) of a source at world point p with normal n, from its tile.
float pcss(sampler2D atlas, vec4 tile, vec3 L, vec3 e1, vec3 e2, float tn, float texel,
           int nblock, int npcf, vec3 p, vec3 n, float rot) {
    float nl = dot(n, L);
    if (nl <= 0.0) return 1.0;
    vec3 d = p - u_bcentre;
    vec2 st = vec2(dot(d, e1), dot(d, e2));
    float zr = u_bradius - dot(d, L);
    if (zr <= 0.0) return 1.0;                        // in front of every caster
    // Blocker search: a blocker at height h above the receiver can shadow it from h tan(theta) away.
    float search = clamp(zr * tn, 1.5 * texel, u_bradius);
    if (max(abs(st.x), abs(st.y)) > u_bradius + search) return 1.0;   // beside the whole tile
    // Receiver-plane depth: moving by o across the light, the tangent plane recedes by dot(grad, o).
    vec2 grad = vec2(dot(n, e1), dot(n, e2)) / max(nl, 0.02);
    float bias = texel * (1.0 + length(grad));       // texel quantisation, slope scaled
    float zsum = 0.0;
    int nb = 0;
    for (int k = 0; k < nblock; ++k) {
        vec2 o = vogel(k, nblock, rot) * search;
        float zb = fetch_depth(atlas, tile, st + o);
        if (zb < zr + dot(grad, o) - bias) { zsum += zb; nb += 1; }
    }
    if (nb == 0) return 1.0;
    // Penumbra half-width = (receiver - blocker distance) x tan(angular radius).
    float radius = clamp((zr - zsum / float(nb)) * tn, texel, u_bradius);
    float occ = 0.0;
    for (int k = 0; k < npcf; ++k) {
        vec2 o = vogel(k, npcf, rot + 1.3) * radius;
        if (fetch_depth(atlas, tile, st + o) < zr + dot(grad, o) - bias) occ += 1.0;
    }
    return 1.0 - occ / float(npcf);
}

// Visibility of source i (a caster light for i < u_nlights, else a sky region: fewer taps, since
// the N regions' noise averages out, and a small tile).
float source_visibility(int i, vec3 p, vec3 n, float rot) {
    vec4 a = src_texel(i, 0), b = src_texel(i, 1), c = src_texel(i, 2), tile = src_texel(i, 4);
    if (i < u_nlights)
        return pcss(u_atlas, tile, a.xyz, b.xyz, c.xyz, a.w, b.w, BLOCKER_SAMPLES, PCF_SAMPLES, p, n, rot);
    return pcss(u_atlas_amb, tile, a.xyz, b.xyz, c.xyz, a.w, b.w, AMBIENT_BLOCKER_SAMPLES,
                AMBIENT_PCF_SAMPLES, p, n, rot + 0.618034 * float(i) * 2.0 * PI);
}

// E / pi at p minus the blocked share of every shadowed source (lights and sky regions): the
// irradiance map already contains them all, so a receiver that sees everything is unchanged.
vec3 shadowed_e_over_pi(vec3 p, vec3 n, vec3 e) {
    float rot = 2.0 * PI * ign(gl_FragCoord.xy);
    for (int i = 0; i < u_nlights + u_nambient; ++i) {
        float nl = dot(n, src_dir(i));
        if (nl <= 0.0) continue;
        float vis = source_visibility(i, p, n, rot);
        e -= (1.0 - vis) * src_irradiance(i) * (nl / PI);
    }
    return max(e, vec3(0.0));
}
