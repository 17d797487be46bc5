#version 410 core
#include "common.glsl"
// Shadow catcher on y = 0: white Lambertian rendered with (o_gwith) and without (o_gwithout) objects.
uniform mat3 u_cam_rot;         // camera to world rotation, OpenCV axes
uniform vec3 u_cam_pos;
uniform vec4 u_intr;            // fx, fy, cx, cy in render pixels (row 0 = image top)
uniform mat4 u_viewproj;
uniform int u_ground;
layout(location = 0) out vec4 o_obj;
layout(location = 1) out vec4 o_gwith;
layout(location = 2) out vec4 o_gwithout;
void main() {
    vec2 px = gl_FragCoord.xy - 0.5;
    vec3 dw = u_cam_rot * vec3((px.x - u_intr.z) / u_intr.x, (px.y - u_intr.w) / u_intr.y, 1.0);
    o_obj = vec4(0.0);
    if (u_ground == 0 || u_cam_pos.y <= 0.0 || dw.y >= 0.0) {
        o_gwith = vec4(0.0);
        o_gwithout = vec4(0.0);
        gl_FragDepth = 1.0;
        return;
    }
    vec3 p = u_cam_pos + (-u_cam_pos.y / dw.y) * dw;
    p.y = 0.0;
    vec4 clip = u_viewproj * vec4(p, 1.0);
    gl_FragDepth = clamp(clip.z / clip.w * 0.5 + 0.5, 0.0, 1.0);
    vec3 n = vec3(0.0, 1.0, 0.0);
    vec3 e0 = diffuse_e_over_pi(n);
    float rot = 2.0 * PI * ign(gl_FragCoord.xy);
    vec3 e = e0 - blocked_e_over_pi(0, u_nlights, p, n, rot) - ground_sky_blocked(p);
    o_gwith = vec4(max(e, vec3(0.0)), 1.0);
    o_gwithout = vec4(e0, 1.0);
}
