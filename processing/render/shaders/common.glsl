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

// Vogel (golden-angle) discs of unit radius, precomputed: rotating a whole disc costs one sin/cos.
const vec2 VOGEL8[8] = vec2[](
    vec2(0.250000, 0.000000), vec2(-0.319290, 0.292496), vec2(0.048872, -0.556877), vec2(0.402444, 0.524918),
    vec2(-0.738535, -0.130636), vec2(0.699605, -0.445031), vec2(-0.234004, 0.870484), vec2(-0.446271, -0.859268));
const vec2 VOGEL16[16] = vec2[](
    vec2(0.176777, 0.000000), vec2(-0.225772, 0.206826), vec2(0.034558, -0.393771), vec2(0.284571, 0.371173),
    vec2(-0.522223, -0.092374), vec2(0.494695, -0.314685), vec2(-0.165466, 0.615525), vec2(-0.315561, -0.607594),
    vec2(0.684642, 0.250030), vec2(-0.712256, 0.294009), vec2(0.343355, -0.733729), vec2(0.253730, 0.808932),
    vec2(-0.764746, -0.443186), vec2(0.897134, -0.197232), vec2(-0.547507, 0.778772), vec2(-0.126487, -0.976090));
const vec2 VOGEL32[32] = vec2[](
    vec2(0.125000, 0.000000), vec2(-0.159645, 0.146248), vec2(0.024436, -0.278438), vec2(0.201222, 0.262459),
    vec2(-0.369268, -0.065318), vec2(0.349802, -0.222516), vec2(-0.117002, 0.435242), vec2(-0.223136, -0.429634),
    vec2(0.484115, 0.176798), vec2(-0.503641, 0.207896), vec2(0.242788, -0.518824), vec2(0.179414, 0.572001),
    vec2(-0.540757, -0.313380), vec2(0.634370, -0.139464), vec2(-0.387146, 0.550675), vec2(-0.089440, -0.690200),
    vec2(0.549072, 0.462758), vec2(-0.738878, 0.030555), vec2(0.538955, -0.536332), vec2(-0.036058, 0.779792),
    vec2(-0.512818, -0.614527), vec2(0.812360, 0.109302), vec2(-0.688311, 0.478909), vec2(0.188086, -0.836061),
    vec2(0.435033, 0.759191), vec2(-0.850448, -0.271316), vec2(0.826102, -0.381680), vec2(-0.357888, 0.855156),
    vec2(-0.319407, -0.888034), vec2(0.849909, 0.446688), vec2(-0.944035, 0.248844), vec2(0.536596, -0.834530));
vec2 vogel(int k, int n, mat2 rot) {
    vec2 o = (n == 8) ? VOGEL8[k] : (n == 16) ? VOGEL16[k] : VOGEL32[k];
    return rot * o;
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
    mat2 r0 = mat2(cos(rot), sin(rot), -sin(rot), cos(rot));
    for (int k = 0; k < nblock; ++k) {
        vec2 o = vogel(k, nblock, r0) * search;
        float zb = fetch_depth(atlas, tile, st + o);
        if (zb < zr + dot(grad, o) - bias) { zsum += zb; nb += 1; }
    }
    if (nb == 0) return 1.0;
    // Penumbra half-width = (receiver - blocker distance) x tan(angular radius).
    float radius = clamp((zr - zsum / float(nb)) * tn, texel, u_bradius);
    float occ = 0.0;
    mat2 r1 = mat2(cos(rot + 1.3), sin(rot + 1.3), -sin(rot + 1.3), cos(rot + 1.3));
    for (int k = 0; k < npcf; ++k) {
        vec2 o = vogel(k, npcf, r1) * radius;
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

// Blocked share of E / pi at p (normal n) from sources [i0, i1): the irradiance map already
// contains every source, so a receiver that sees them all loses nothing.
vec3 blocked_e_over_pi(int i0, int i1, vec3 p, vec3 n, float rot) {
    vec3 b = vec3(0.0);
    for (int i = i0; i < i1; ++i) {
        float nl = dot(n, src_dir(i));
        if (nl <= 0.0) continue;
        b += (1.0 - source_visibility(i, p, n, rot)) * src_irradiance(i) * (nl / PI);
    }
    return b;
}

// Sky occlusion of the ground catcher, precomputed in ground space (groundao.frag) over the square
// centre.xz +- u_gao_extent; zero outside it.
uniform sampler2D u_gao;
uniform float u_gao_extent;
vec3 ground_sky_blocked(vec3 p) {
    if (u_nambient == 0) return vec3(0.0);
    vec2 uv = (p.xz - u_bcentre.xz) / (2.0 * u_gao_extent) + 0.5;
    if (any(lessThan(uv, vec2(0.0))) || any(greaterThan(uv, vec2(1.0)))) return vec3(0.0);
    return textureLod(u_gao, uv, 0.0).rgb;
}
