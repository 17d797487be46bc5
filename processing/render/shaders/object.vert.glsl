#version 410 core
in vec3 in_pos;
in vec3 in_nrm;
uniform mat4 u_model;
uniform mat3 u_normal_mat;
uniform mat4 u_viewproj;
out vec3 v_pos;
out vec3 v_nrm;
void main() {
    vec4 w = u_model * vec4(in_pos, 1.0);
    v_pos = w.xyz;
    v_nrm = u_normal_mat * in_nrm;
    gl_Position = u_viewproj * w;
}
