#version 410 core
#include "common.glsl"
in vec3 in_pos;
in vec3 in_nrm;
uniform mat4 u_model;
uniform mat3 u_normal_mat;
uniform mat4 u_viewproj;
uniform int u_sky_back;       // 1: the inner side may be seen (open meshes)
out vec3 v_pos;
out vec3 v_nrm;
out vec3 v_sky_front;   // blocked sky E / pi for the normal and for its opposite (two-sided shading)
out vec3 v_sky_back;
void main() {
    vec4 w = u_model * vec4(in_pos, 1.0);
    v_pos = w.xyz;
    v_nrm = u_normal_mat * in_nrm;
    // Sky occlusion is smooth: evaluated per vertex (a vertex shared by several triangles gets the
    // same disc rotation, hashed from its position, so there is no seam between them).
    vec3 n = normalize(v_nrm);
    float rot = 2.0 * PI * ign(vec2(dot(w.xyz, vec3(913.7, 171.3, 457.9)), dot(w.xyz, vec3(311.1, 733.9, 97.3))));
    v_sky_front = blocked_e_over_pi(u_nlights, u_nlights + u_nambient, w.xyz, n, rot);
    v_sky_back = (u_sky_back != 0) ? blocked_e_over_pi(u_nlights, u_nlights + u_nambient, w.xyz, -n, rot) : v_sky_front;
    gl_Position = u_viewproj * w;
}
