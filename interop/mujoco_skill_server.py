"""A user's own MCP skill server on an independent engine (MuJoCo): free
boxes on a table, a mocap finger that pushes, a weld that grasps. Its skills
do not have cleartrace's signatures: `push(object, dist_m)`, `grasp(target)`.
`observe` returns a camera frame as MCP image content (a top-down raster of
the MuJoCo state) and the poses as JSON in the FORMAT.md object shape. The
feedback is JSON with the server's own codes (`collision_with_obstacle`,
`invalid_action`, `knocked_out`).

usage: mujoco_skill_server.py SCENE   (clear, blocked, knockout, unknown_tool, bad_args, far)
"""

import base64
import json
import struct
import sys
import zlib

import mujoco
import numpy as np
from mcp.types import ImageContent, TextContent

try:  # mcp >= 2
    from mcp.server.mcpserver import MCPServer as Server
except ImportError:  # mcp 1.x
    from mcp.server.fastmcp import FastMCP as Server

SCENES = {
    # target position, obstacles (name, x, y)
    "clear": ((0.0, 0.0), [("can", 0.15, 0.10)]),
    "blocked": ((0.0, 0.0), [("box", 0.0, 0.05)]),
    "knockout": ((0.05, 0.0), [("can", 0.0, 0.2)]),
    "unknown_tool": ((0.0, -0.05), [("can", 0.12, -0.12)]),
    "bad_args": ((-0.05, 0.0), [("box", 0.1, 0.1)]),
    "far": ((0.08, 0.08), [("can", -0.12, 0.0)]),
}
HALF_TABLE_M = 0.3


def model_xml(target, obstacles):
    bodies = [("mug", target[0], target[1])] + obstacles
    free = "".join(
        f'<body name="{n}" pos="{x} {y} 0.03"><freejoint/><geom type="box" size="0.025 0.025 0.03" mass="0.2"/></body>'
        for n, x, y in bodies
    )
    return f"""<mujoco><option timestep="0.004"/>
<worldbody>
  <geom name="table" type="box" size="{HALF_TABLE_M} {HALF_TABLE_M} 0.01" pos="0 0 -0.01"/>
  <body name="finger" mocap="true" pos="0 -0.5 0.5"><geom type="sphere" size="0.015" contype="1" conaffinity="1"/></body>
  {free}
</worldbody>
<equality><weld name="grip" body1="finger" body2="mug" active="false"/></equality>
</mujoco>"""


scene = sys.argv[1] if len(sys.argv) > 1 else "clear"
target_xy, obstacles = SCENES[scene]
model = mujoco.MjModel.from_xml_string(model_xml(target_xy, obstacles))
data = mujoco.MjData(model)
names = ["mug"] + [o[0] for o in obstacles]
mujoco.mj_forward(model, data)
z0 = float(data.body("mug").xpos[2])
server = Server("mujoco-skills")


def settle(seconds):
    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)


settle(0.2)


def poses():
    out = []
    for n in names:
        b = data.body(n)
        w, x, y, z = (float(v) for v in b.xquat)
        out.append({
            "name": n,
            "role": "target" if n == "mug" else "obstacle",
            "world_from_object": {
                "translation_m": [round(float(v), 5) for v in b.xpos],
                "rotation_xyzw": [round(v, 5) for v in (x, y, z, w)],
            },
        })
    return out


def frame():
    """A 32x32 top-down raster of the table: one grey level per object."""
    img = np.full((32, 32, 3), 230, dtype=np.uint8)
    for i, n in enumerate(names):
        x, y = data.body(n).xpos[:2]
        c, r = int((x + HALF_TABLE_M) / (2 * HALF_TABLE_M) * 31), int((y + HALF_TABLE_M) / (2 * HALF_TABLE_M) * 31)
        if 0 <= c < 32 and 0 <= r < 32:
            img[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = (40 * i, 200 - 40 * i, 90)
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(32))

    def chunk(kind, payload):
        c = kind + payload
        return struct.pack(">I", len(payload)) + c + struct.pack(">I", zlib.crc32(c) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", 32, 32, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def off_table():
    return [n for n in names if max(abs(data.body(n).xpos[0]), abs(data.body(n).xpos[1])) > HALF_TABLE_M or data.body(n).xpos[2] < -0.05]


def reply(**fields):
    return json.dumps(fields, sort_keys=True)


@server.tool()
def observe() -> list:
    """The camera frame and the object poses."""
    pose_json = json.dumps({"objects": poses()}, sort_keys=True)
    return [
        ImageContent(type="image", data=base64.b64encode(frame()).decode(), mimeType="image/png"),
        TextContent(type="text", text=pose_json),
    ]


@server.tool()
def push(object: str, dist_m: float) -> str:
    """Push the named object away from the robot (+y) by dist_m metres."""
    if object not in names or not (0.0 < dist_m <= 0.3):
        return reply(action="push", success=False, error="invalid_action", message=f"cannot push {object!r} by {dist_m} m")
    before = set(off_table())
    x, y, _ = data.body(object).xpos
    data.mocap_pos[0] = [x, y - 0.05, 0.03]
    settle(0.05)
    steps = 60
    for k in range(steps):
        data.mocap_pos[0] = [x, y - 0.05 + (dist_m + 0.02) * (k + 1) / steps, 0.03]
        settle(0.02)
    data.mocap_pos[0] = [0, -0.5, 0.5]
    settle(0.5)
    knocked = sorted(set(off_table()) - before)
    if knocked:
        return reply(action="push", success=False, error="knocked_out", knocked_out=knocked, message=f"{', '.join(knocked)} left the table")
    return reply(action="push", success=True, message=f"pushed {object} {dist_m:.2f} m")


@server.tool()
def grasp(target: str) -> str:
    """Grasp the named target and lift it 20 cm."""
    if target not in names:
        return reply(action="grasp", success=False, error="invalid_action", message=f"no object {target!r}")
    tx, ty, tz = data.body(target).xpos
    for n in names:
        if n != target and np.hypot(*(data.body(n).xpos[:2] - [tx, ty])) < 0.07:
            return reply(action="grasp", success=False, error="collision_with_obstacle", message=f"the hand would hit {n}")
    data.mocap_pos[0] = [tx, ty, tz + 0.045]
    settle(0.05)
    # The weld holds the target where it is relative to the finger now.
    f = data.body("finger")
    model.eq_data[0][3:6] = np.array([tx, ty, tz]) - f.xpos
    model.eq_data[0][6:10] = data.body(target).xquat
    data.eq_active[0] = 1
    for k in range(50):
        data.mocap_pos[0] = [tx, ty, tz + 0.045 + 0.2 * (k + 1) / 50]
        settle(0.01)
    settle(0.2)
    lift = float(data.body(target).xpos[2]) - z0
    ok = lift > 0.15
    return reply(action="grasp", success=ok, lift_m=round(lift, 4), error=None if ok else "grasp_failed",
                 message=f"target lifted {lift * 100:.1f} cm")


@server.tool()
def reset() -> str:
    """End the episode."""
    return reply(action="reset", success=True, message="episode over")


if __name__ == "__main__":
    server.run()
