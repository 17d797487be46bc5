#version 410 core
in float v_z;
layout(location = 0) out float o_z;
void main() { o_z = v_z; }
