"""The MuJoCo peer of `cleartrace sim perf --episodes`: the same motions on
an equivalent scene, stepped at the same 240 Hz, in the same run.

For every simulated episode under EPISODES_DIR, each step's recorded motion
is played back in MuJoCo: the hand's palm follows the recorded TCP pose
(a mocap body), its 12 joints track the recorded hand joint angles with
position actuators of the same stiffness, damping and torque limit as
cleartrace's finger motors, and the objects stand where the step's
observation saw them, with their recorded sizes. Four 240 Hz physics steps
per 60 Hz control sample, as cleartrace runs them. Only `mj_step` is timed.

The scene is equivalent, not identical:
- the hand has cleartrace's dimensions (palm box, 9 mm capsule phalanges of
  56 and 42 mm, knuckles), its joint axes and order, and its masses;
- the arm's links are left out (in cleartrace they are kinematic capsules
  that rarely touch an object; the palm and fingers do the contact work);
- objects are boxes, cylinders or spheres of their recorded size, with
  MuJoCo's default density, where cleartrace uses the catalog's primitives
  and YCB masses;
- MuJoCo's `ncon` counts contacts, where cleartrace counts rapier's
  solver contact points, so the two counts are not equal measures.

usage: python bench/mujoco_peer.py EPISODES_DIR [--cleartrace BIN]
Runs `BIN sim perf --episodes EPISODES_DIR` first (same machine, same run)
and prints both figures and their ratio.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

import cleartrace as ct

DT = 1.0 / 240.0
PALM = (0.04, 0.045, 0.012)  # half extents, sim/src/robot.rs PALM_HALF_M
PHALANX = (0.056, 0.042)
RADIUS = 0.009
# Finger motors: stiffness (N m / rad), damping (N m s / rad), torque limit (N m).
KP, KV, TORQUE = 2.0, 0.05, 0.6
LIMITS = [  # HAND_LIMITS, in the order of the recorded hand joints
    (0.0, 1.832), (-0.698, 1.745), (0.0, 1.745), (-0.174, 0.174), (0.0, 1.919), (0.0, 1.919),
    (0.0, 1.919), (0.0, 1.919), (0.0, 1.919), (0.0, 1.919), (0.0, 1.919), (0.0, 1.919),
]
ROUND = ("apple", "orange", "pear", "lemon", "peach", "plum", "ball", "soccer")
CYLINDER = ("can", "mug", "cup", "bottle", "jar", "cleanser", "bleach", "mustard")


def finger(name: str, x: float, y: float, direction: float, flex: float, pre, j1: int, j2: int) -> str:
    """MJCF of one finger: an optional sideways joint `pre` (index, axis) on a
    knuckle, then the proximal (joint j1) and distal (joint j2) phalanges."""
    d = direction
    axis_flex = f"0 {flex:g} 0"
    lim = lambda j: f'range="{LIMITS[j][0]} {LIMITS[j][1]}"'  # noqa: E731
    distal = (f'<body name="{name}_distal" pos="{d * PHALANX[0]:g} 0 0">'
              f'<joint name="j{j2}" type="hinge" axis="{axis_flex}" {lim(j2)}/>'
              f'<geom type="capsule" fromto="0 0 0 {d * PHALANX[1]:g} 0 0" size="{RADIUS}" mass="0.02"/></body>')
    at = "0 0 0" if pre is not None else f"{x:g} {y:g} 0"
    prox = (f'<body name="{name}_proximal" pos="{at}">'
            f'<joint name="j{j1}" type="hinge" axis="{axis_flex}" {lim(j1)}/>'
            f'<geom type="capsule" fromto="0 0 0 {d * PHALANX[0]:g} 0 0" size="{RADIUS}" mass="0.025"/>{distal}</body>')
    if pre is None:
        return prox
    ji, axis = pre
    return (f'<body name="{name}_knuckle" pos="{x:g} {y:g} 0">'
            f'<joint name="j{ji}" type="hinge" axis="{axis}" {lim(ji)}/>'
            f'<geom type="sphere" size="{RADIUS}" mass="0.04"/>{prox}</body>')


def hand_xml() -> tuple[str, str]:
    parts = []
    for name, y, pre, j1, j2 in [("index", 0.03, (3, "0 0 1"), 4, 5), ("middle", 0.01, None, 6, 7),
                                 ("ring", -0.01, None, 8, 9), ("pinky", -0.03, None, 10, 11)]:
        parts.append(finger(name, PALM[0], y, 1.0, -1.0, pre, j1, j2))
    parts.append(finger("thumb", -PALM[0], 0.0, -1.0, 1.0, (1, "1 0 0"), 2, 0))
    actuators = "".join(
        f'<position joint="j{j}" kp="{KP}" kv="{KV}" forcerange="-{TORQUE} {TORQUE}" forcelimited="true"/>'
        for j in range(12))
    # The palm is kinematic (a mocap body) and the fingers are dynamic
    # bodies on its joints, driven by their motors, as in cleartrace.
    palm = (f'<body name="palm" mocap="true">'
            f'<geom type="box" pos="0 0 {-PALM[2]:g}" size="{PALM[0]} {PALM[1]} {PALM[2]}"/>'
            f'{"".join(parts)}</body>')
    return palm, actuators


def object_geom(o: dict) -> str:
    sx, sy, sz = o.get("size_m") or (0.06, 0.06, 0.06)
    oid = o["object_id"].lower()
    if any(k in oid for k in ROUND):
        return f'<geom type="sphere" size="{min(sx, sy, sz) / 2:g}"/>'
    if any(k in oid for k in CYLINDER):
        return f'<geom type="cylinder" size="{min(sx, sy) / 2:g} {sz / 2:g}"/>'
    return f'<geom type="box" size="{sx / 2:g} {sy / 2:g} {sz / 2:g}"/>'


def scene_xml(objects: list) -> str:
    palm, actuators = hand_xml()
    bodies = []
    for o in objects:
        p = o["world_from_object"]
        x, y, z = p["translation_m"]
        qx, qy, qz, qw = p["rotation_xyzw"]
        bodies.append(f'<body name="{o["name"]}" pos="{x} {y} {z}" quat="{qw} {qx} {qy} {qz}">'
                      f'<freejoint/>{object_geom(o)}</body>')
    return f"""<mujoco>
  <option timestep="{DT}" gravity="0 0 -9.81" integrator="implicitfast"/>
  <default><geom friction="0.8 0.005 0.0001" contype="1" conaffinity="1"/><joint armature="0.001"/></default>
  <worldbody>
    <geom name="table" type="box" pos="0 0 -0.02" size="0.6 0.6 0.02"/>
    {palm}
    {''.join(bodies)}
  </worldbody>
  <actuator>{actuators}</actuator>
</mujoco>"""


def exclude_hand_self_contacts(model: mujoco.MjModel) -> None:
    """Robot links ignore each other, as cleartrace's robot collision group does."""
    hand = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "palm")}
    for b in range(model.nbody):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or ""
        if name.endswith(("_knuckle", "_proximal", "_distal")):
            hand.add(b)
    for g in range(model.ngeom):
        if model.geom_bodyid[g] in hand:
            model.geom_contype[g] = 2
            model.geom_conaffinity[g] = 1
    table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")
    model.geom_contype[table] = 1
    model.geom_conaffinity[table] = 3


def run_step(step) -> tuple[int, int, float]:
    """Physics steps, contacts and seconds of one recorded step."""
    tr = step.trajectory
    n = len(tr.t_ns)
    if n == 0:
        return 0, 0, 0.0
    model = mujoco.MjModel.from_xml_string(scene_xml(step.observation["objects"]))
    exclude_hand_self_contacts(model)
    data = mujoco.MjData(model)
    tcp = tr.world_from_tcp
    q = tr.q_rad[:, 7:19]
    data.mocap_pos[0] = tcp[0, :3]
    data.mocap_quat[0] = [tcp[0, 6], tcp[0, 3], tcp[0, 4], tcp[0, 5]]
    data.qpos[:12] = q[0]
    mujoco.mj_forward(model, data)
    steps = contacts = 0
    took = 0.0
    for i in range(n):
        data.mocap_pos[0] = tcp[i, :3]
        data.mocap_quat[0] = [tcp[i, 6], tcp[i, 3], tcp[i, 4], tcp[i, 5]]
        data.ctrl[:] = q[i]
        t = time.perf_counter()
        for _ in range(4):
            mujoco.mj_step(model, data)
            contacts += data.ncon
        took += time.perf_counter() - t
        steps += 4
    return steps, contacts, took


def cleartrace_figure(binary: str, episodes: Path) -> dict:
    out = subprocess.run([binary, "sim", "perf", "--episodes", str(episodes)], check=True,
                         capture_output=True, text=True).stdout
    m = re.search(r"all\s+(\d+) steps/s .* real-time factor (\d+)x, ([\d.]+) active contacts", out)
    if not m:
        raise SystemExit(f"cannot read the figure of `sim perf`:\n{out}")
    return {"steps_per_s": float(m.group(1)), "rtf": float(m.group(2)), "contacts": float(m.group(3)), "output": out.strip()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("episodes", type=Path)
    ap.add_argument("--cleartrace", default="target/release/cleartrace")
    args = ap.parse_args()
    ours = cleartrace_figure(args.cleartrace, args.episodes)
    steps = contacts = 0
    took = 0.0
    episodes = 0
    for f in sorted(args.episodes.rglob("*.mcap")):
        ep = ct.read_episode(f)
        if ep.header.get("source") != "sim":
            continue
        episodes += 1
        for s in ep.steps:
            if not s.action.get("action"):
                continue
            n, c, t = run_step(s)
            steps, contacts, took = steps + n, contacts + c, took + t
    if steps == 0:
        print(f"error: no simulated steps below {args.episodes}", file=sys.stderr)
        return 2
    sps = steps / took
    print(ours["output"])
    print(f"mujoco {mujoco.__version__}: the recorded motions of {episodes} episodes ({steps} physics steps), one thread")
    print(f"  all       {sps:.0f} steps/s ({took / steps * 1e6:.1f} us/step), real-time factor {sps * DT:.0f}x, "
          f"{contacts / steps:.1f} contacts per step")
    print(f"ratio: cleartrace / mujoco = {ours['steps_per_s'] / sps:.3f} (steps/s)")
    print(json.dumps({"cleartrace_steps_per_s": ours["steps_per_s"], "cleartrace_contacts_per_step": ours["contacts"],
                      "mujoco_steps_per_s": sps, "mujoco_contacts_per_step": contacts / steps,
                      "ratio": ours["steps_per_s"] / sps}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
