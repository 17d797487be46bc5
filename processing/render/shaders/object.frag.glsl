#version 410 core
#include "common.glsl"
in vec3 v_pos;
in vec3 v_nrm;
in vec3 v_sky_front;
in vec3 v_sky_back;
uniform vec3 u_cam_pos;
uniform vec3 u_albedo;
uniform float u_roughness;
uniform float u_metalness;
uniform sampler2D u_spec_a;     // the two baked levels bracketing u_roughness
uniform sampler2D u_spec_b;
uniform float u_spec_t;
uniform vec3 u_spec_poles[4];  // top, bottom of level a; top, bottom of level b
uniform sampler2D u_dfg;        // x = NdotV, y = roughness: (scale, bias)
// Each caster light's share of a specular level per unit irradiance (highlights.py): row
// light x u_nlevels + level, column x = sqrt(angle(R, light) / pi) at texel centres.
uniform sampler2D u_lobe;
uniform int u_nlevels;
uniform int u_level_a;
uniform int u_level_b;
layout(location = 0) out vec4 o_obj;
layout(location = 1) out vec4 o_gwith;
layout(location = 2) out vec4 o_gwithout;

float lobe(int row, float x) {
    float w = float(textureSize(u_lobe, 0).x);
    return textureLod(u_lobe, vec2((x * (w - 1.0) + 0.5) / w, (float(row) + 0.5) / float(textureSize(u_lobe, 0).y)), 0.0).r;
}

void main() {
    vec3 V = normalize(u_cam_pos - v_pos);
    vec3 N = normalize(v_nrm);
    // Two-sided: turn the shading normal to the side of the triangle that faces the camera.
    vec3 ng = cross(dFdx(v_pos), dFdy(v_pos));
    bool flipped = false;
    if (dot(ng, ng) > 0.0) {
        if (dot(ng, V) < 0.0) ng = -ng;
        if (dot(N, ng) < 0.0) { N = -N; flipped = true; }
    }
    float nv = clamp(dot(N, V), 1e-4, 1.0);
    vec3 R = reflect(-V, N);
    // Shadows: a caster light's blocked share leaves the diffuse and the prefiltered specular (its
    // lobe response at R); the sky regions' (per vertex) leaves the diffuse only.
    vec3 e = diffuse_e_over_pi(N) - (flipped ? v_sky_back : v_sky_front);
    vec3 spec_out = vec3(0.0);
    float rot = 2.0 * PI * ign(gl_FragCoord.xy);
    for (int i = 0; i < u_nlights; ++i) {
        vec3 L = src_dir(i);
        float nl = dot(N, L);
        if (nl <= 0.0) continue;
        float blocked = 1.0 - source_visibility(i, v_pos, N, rot);
        if (blocked <= 0.0) continue;
        e -= blocked * src_irradiance(i) * (nl / PI);
        float x = sqrt(acos(clamp(dot(R, L), -1.0, 1.0)) / PI);
        float g = mix(lobe(i * u_nlevels + u_level_a, x), lobe(i * u_nlevels + u_level_b, x), u_spec_t);
        spec_out += blocked * src_irradiance(i) * g;
    }
    e = max(e, vec3(0.0));
    vec3 diffuse = u_albedo * (1.0 - u_metalness) * e;
    vec3 pre = mix(sample_equirect(u_spec_a, R, u_spec_poles[0], u_spec_poles[1]),
                   sample_equirect(u_spec_b, R, u_spec_poles[2], u_spec_poles[3]), u_spec_t);
    pre = max(pre - spec_out, vec3(0.0));
    vec2 ab = textureLod(u_dfg, vec2(nv, u_roughness), 0.0).rg;
    vec3 f0 = mix(vec3(0.04), u_albedo, u_metalness);
    o_obj = vec4(diffuse + pre * (f0 * ab.x + ab.y), 1.0);
    o_gwith = vec4(0.0);
    o_gwithout = vec4(0.0);
}
