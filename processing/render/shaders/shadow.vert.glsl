#version 410 core
in vec3 in_pos;
uniform mat4 u_model;
uniform vec3 u_L;
uniform vec3 u_e1;
uniform vec3 u_e2;
uniform vec3 u_c;
uniform float u_R;
out float v_z;
void main() {
    vec3 d = (u_model * vec4(in_pos, 1.0)).xyz - u_c;
    float z = u_R - dot(d, u_L);
    v_z = z;
    gl_Position = vec4(dot(d, u_e1) / u_R, dot(d, u_e2) / u_R, z / u_R - 1.0, 1.0);
}
