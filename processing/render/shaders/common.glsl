// Shared by object.frag and ground.frag: equirect lookups, SH9 irradiance, PCSS shadows.
const float PI = 3.14159265358979;
#define MAX_CASTERS 16
#define BLOCKER_SAMPLES 16
#define PCF_SAMPLES 32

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

// ---- shadows: one orthographic tile per caster light in an R32F atlas storing light-space depth
// z = R - dot(p - c, L) in world units (0 at the near side of the casters' bounding sphere).
uniform int u_ncasters;
uniform vec3 u_ldir[MAX_CASTERS];    // unit, towards the light
uniform vec3 u_le1[MAX_CASTERS];     // light-space basis
uniform vec3 u_le2[MAX_CASTERS];
uniform vec3 u_lirr[MAX_CASTERS];    // irradiance at normal incidence
uniform float u_ltan[MAX_CASTERS];   // tan(angular radius)
uniform vec4 u_ltile[MAX_CASTERS];   // atlas uv origin (xy) and uv size (zw)
uniform sampler2D u_atlas;
uniform vec3 u_bcentre;              // casters' bounding sphere centre
uniform float u_bradius;             // half extent of every tile (world units)
uniform float u_texel;               // world size of one shadow-map texel

float fetch_depth(int i, vec2 st) {
    vec2 uv = st / u_bradius * 0.5 + 0.5;
    if (any(lessThan(uv, vec2(0.0))) || any(greaterThan(uv, vec2(1.0)))) return 1e30;
    return textureLod(u_atlas, u_ltile[i].xy + uv * u_ltile[i].zw, 0.0).r;
}

vec2 vogel(int k, int n, float rot) {
    float r = sqrt((float(k) + 0.5) / float(n));
    float a = float(k) * 2.39996323 + rot;
    return r * vec2(cos(a), sin(a));
}

float ign(vec2 p) {  // interleaved gradient noise: per-pixel rotation of the sample disc
    return fract(52.9829189 * fract(dot(p, vec2(0.06711056, 0.00583715))));
}

// PCSS visibility of light i at world point p with normal n (1 = fully lit).
float shadow_visibility(int i, vec3 p, vec3 n, float rot) {
    vec3 L = u_ldir[i];
    float nl = dot(n, L);
    if (nl <= 0.0) return 1.0;
    vec3 d = p - u_bcentre;
    vec2 st = vec2(dot(d, u_le1[i]), dot(d, u_le2[i]));
    float zr = u_bradius - dot(d, L);
    // Receiver-plane depth: moving by o across the light, the tangent plane recedes by dot(grad, o).
    vec2 grad = vec2(dot(n, u_le1[i]), dot(n, u_le2[i])) / max(nl, 0.02);
    float bias = u_texel * (1.0 + length(grad));       // texel quantisation, slope scaled
    float tn = u_ltan[i];
    // Blocker search: a blocker at height h above the receiver can shadow it from h tan(theta) away.
    float search = clamp(zr * tn, 1.5 * u_texel, u_bradius);
    float zsum = 0.0;
    int nb = 0;
    for (int k = 0; k < BLOCKER_SAMPLES; ++k) {
        vec2 o = vogel(k, BLOCKER_SAMPLES, rot) * search;
        float zb = fetch_depth(i, st + o);
        if (zb < zr + dot(grad, o) - bias) { zsum += zb; nb += 1; }
    }
    if (nb == 0) return 1.0;
    // Penumbra half-width = (receiver - blocker distance) x tan(angular radius).
    float radius = clamp((zr - zsum / float(nb)) * tn, u_texel, u_bradius);
    float occ = 0.0;
    for (int k = 0; k < PCF_SAMPLES; ++k) {
        vec2 o = vogel(k, PCF_SAMPLES, rot + 1.3) * radius;
        if (fetch_depth(i, st + o) < zr + dot(grad, o) - bias) occ += 1.0;
    }
    return 1.0 - occ / float(PCF_SAMPLES);
}

// E / pi at p minus the shadowed share of every caster light.
vec3 shadowed_e_over_pi(vec3 p, vec3 n, vec3 e) {
    float rot = 2.0 * PI * ign(gl_FragCoord.xy);
    for (int i = 0; i < u_ncasters; ++i) {
        float nl = dot(n, u_ldir[i]);
        if (nl <= 0.0) continue;
        float vis = shadow_visibility(i, p, n, rot);
        e -= (1.0 - vis) * u_lirr[i] * (nl / PI);
    }
    return max(e, vec3(0.0));
}
