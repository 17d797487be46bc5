#version 410 core
#include "common.glsl"
// Sky occlusion of the ground y = 0 by the objects, in ground space: texel (i, j) of a G x G target
// is the point centre.xz + ((i, j) + 0.5) / G x 2 extent - extent. Blocked E / pi from the sky
// regions; faded to zero over the outer tenth of the square, where it is below a few percent.
uniform int u_gao_size;
layout(location = 0) out vec4 o_block;
void main() {
    vec2 t = gl_FragCoord.xy / float(u_gao_size) * 2.0 - 1.0;
    vec3 p = vec3(u_bcentre.x + t.x * u_gao_extent, 0.0, u_bcentre.z + t.y * u_gao_extent);
    float edge = max(abs(t.x), abs(t.y));
    float fade = clamp((1.0 - edge) / 0.1, 0.0, 1.0);
    float rot = 2.0 * PI * ign(gl_FragCoord.xy);
    vec3 b = blocked_e_over_pi(u_nlights, u_nlights + u_nambient, p, vec3(0.0, 1.0, 0.0), rot);
    o_block = vec4(b * fade, 1.0);
}
