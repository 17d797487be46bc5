"""``lightrig devices``: the V4L2 nodes, DepthAI devices, gphoto2 cameras and USB devices this machine can see.

Always exits 0: a missing USB backend, missing permission or missing library is one line in the
listing, not an error (discovery is how a user finds out what is wrong).
"""
from __future__ import annotations

import json


def _hexid(v) -> str:
    return f"{v:04x}" if isinstance(v, int) else "-"


def render(d) -> list[str]:
    """Plain-text lines for a ``drivers.discovery.Discovery``."""
    lines = [f"V4L2 video nodes: {len(d.v4l2)}"]
    for n in d.v4l2:
        port = f" usb {n.port_path}" if n.port_path else ""
        ids = f" [{_hexid(n.vendor_id)}:{_hexid(n.product_id)}]" if n.vendor_id is not None else ""
        uvc = " UVC" if n.interface_class == 0x0E else ""
        main = "" if n.capture_index in (None, 0) else f" (node {n.capture_index} of its device)"
        lines.append(f"  {n.path}  {n.name}{ids}{uvc}{port}{main}")
    lines.append(f"DepthAI devices: {len(d.depthai)}")
    for x in d.depthai:
        lines.append(f"  {x.device_id}  name {x.name}  {x.state}  {x.protocol}  {x.platform}")
    lines.append(f"gphoto2 cameras: {len(d.gphoto2)}")
    for g in d.gphoto2:
        lines.append(f"  {g.port}  {g.model}")
    lines.append(f"USB devices: {len(d.usb)}")
    for u in d.usb:
        tags = " ".join(t for t, on in (("Luxonis", u.is_luxonis), ("UVC", u.is_uvc)) if on)
        lines.append(f"  bus {u.bus:03d} addr {u.address:03d}  {_hexid(u.vendor_id)}:{_hexid(u.product_id)}  "
                     f"port {u.port_path or '-'}  {u.speed}{'  ' + tags if tags else ''}")
    lines += [f"note: {n}" for n in d.notes]
    return lines


def cmd_devices(args) -> int:
    from drivers.discovery import discover

    d = discover()
    if args.json:
        print(json.dumps(d.to_json(), indent=1))
    else:
        print("\n".join(render(d)))
    return 0


def add_parser(subparsers, sim_subparsers=None) -> None:
    p = subparsers.add_parser("devices", help="list V4L2, DepthAI, gphoto2 and USB camera devices (USB port paths for roles)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_devices)
