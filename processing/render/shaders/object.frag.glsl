#version 410 core
#include "common.glsl"
in vec3 v_pos;
in vec3 v_nrm;
uniform vec3 u_cam_pos;
uniform vec3 u_albedo;
uniform float u_roughness;
uniform float u_metalness;
uniform sampler2D u_spec_a;     // the two baked levels bracketing u_roughness
uniform sampler2D u_spec_b;
uniform float u_spec_t;
uniform vec3 u_spec_poles[4];  // top, bottom of level a; top, bottom of level b
uniform sampler2D u_dfg;        // x = NdotV, y = roughness: (scale, bias)
layout(location = 0) out vec4 o_obj;
layout(location = 1) out vec4 o_gwith;
layout(location = 2) out vec4 o_gwithout;
void main() {
    vec3 V = normalize(u_cam_pos - v_pos);
    vec3 N = normalize(v_nrm);
    // Two-sided: turn the shading normal to the side of the triangle that faces the camera.
    vec3 ng = cross(dFdx(v_pos), dFdy(v_pos));
    if (dot(ng, ng) > 0.0) {
        if (dot(ng, V) < 0.0) ng = -ng;
        if (dot(N, ng) < 0.0) N = -N;
    }
    float nv = clamp(dot(N, V), 1e-4, 1.0);
    vec3 R = reflect(-V, N);
    vec3 e = shadowed_e_over_pi(v_pos, N, diffuse_e_over_pi(N));
    vec3 diffuse = u_albedo * (1.0 - u_metalness) * e;
    vec3 pre = mix(sample_equirect(u_spec_a, R, u_spec_poles[0], u_spec_poles[1]),
                   sample_equirect(u_spec_b, R, u_spec_poles[2], u_spec_poles[3]), u_spec_t);
    vec2 ab = textureLod(u_dfg, vec2(nv, u_roughness), 0.0).rg;
    vec3 f0 = mix(vec3(0.04), u_albedo, u_metalness);
    o_obj = vec4(diffuse + pre * (f0 * ab.x + ab.y), 1.0);
    o_gwith = vec4(0.0);
    o_gwithout = vec4(0.0);
}
