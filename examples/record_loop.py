"""An AdaClearGrasp-shaped planning loop, recorded with cleartrace.

Each planning step observes the table (camera image and object poses), asks
the VLM for the next atomic action with the image in the prompt, runs the
skill, and records all of it as one step of an MCAP episode:

    pip install ./python
    python examples/record_loop.py episode.mcap
    cleartrace validate episode.mcap
    cleartrace replay episode.mcap      # the actions re-run in the simulation, step by step

The robot and the VLM here are stand-ins (`ToyTable`, `StubVLM`) so that the
example runs anywhere; replace them with your simulator or robot and your
OpenAI-compatible client. The recording code stays the same. The stand-in
robot moves objects by kinematics alone, so the replay's sim-to-real table
shows where real physics disagrees with it.
"""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np

import cleartrace as ct

RATE_HZ = 60.0
SCENE = {
    "benchmark": "clutter-bench",
    "scene_id": "example-mug-l1-00",
    "target": {"name": "mug", "object_id": "025_mug", "pose": {"x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.3}},
    "obstacles": [
        {"name": "apple", "object_id": "013_apple", "pose": {"x_m": 0.13, "y_m": 0.0, "yaw_rad": 0.0}},
        {"name": "foam_brick", "object_id": "061_foam_brick", "pose": {"x_m": -0.15, "y_m": 0.1, "yaw_rad": 1.0}},
    ],
    "level": 1,
    "scene_index": 0,
}
HEIGHTS = {"mug": 0.04, "apple": 0.037, "foam_brick": 0.025}
PROMPT = (
    "You are a careful and disciplined robot manipulation planner. The target is the {target}. "
    "Objects: {objects}. Previous feedback: {feedback}. Choose one action among push, pull, move_to, "
    'grasp, lift, lower and answer in JSON: {{"action": ..., "args": {{...}}, "reason": ...}}.'
)


def quat_z(yaw: float) -> list:
    return [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]


class ToyTable:
    """A stand-in for the simulator or the robot: kinematics, no physics."""

    def __init__(self) -> None:
        self.xy = {o["name"]: np.array([o["pose"]["x_m"], o["pose"]["y_m"]]) for o in [SCENE["target"], *SCENE["obstacles"]]}
        self.yaw = {o["name"]: o["pose"]["yaw_rad"] for o in [SCENE["target"], *SCENE["obstacles"]]}
        self.lift = 0.0
        self.t_ns = 0
        self.q = np.zeros(19)

    def pose(self, name: str) -> dict:
        x, y = self.xy[name]
        z = HEIGHTS[name] + (self.lift if name == "mug" else 0.0)
        return {"translation_m": [float(x), float(y), z], "rotation_xyzw": quat_z(self.yaw[name])}

    def observe(self) -> tuple:
        """The camera image (a top view, 96x96 RGB) and the detected objects."""
        img = np.full((96, 96, 3), 200, dtype=np.uint8)
        colours = {"mug": (40, 90, 200), "apple": (200, 40, 40), "foam_brick": (230, 200, 40)}
        for name, (x, y) in self.xy.items():
            u, v = int(48 + y * 300), int(48 + x * 300)
            img[max(v - 5, 0) : v + 5, max(u - 5, 0) : u + 5] = colours[name]
        objects = [
            {"name": n, "object_id": oid, "role": "target" if n == "mug" else "obstacle", "world_from_object": self.pose(n)}
            for n, oid in [("mug", "025_mug"), ("apple", "013_apple"), ("foam_brick", "061_foam_brick")]
        ]
        return img, objects

    def run(self, action: dict) -> tuple:
        """Runs a skill: its control-rate trajectory, feedback and the target's lift."""
        name = action["action"]
        n = 90 if name != "grasp" else 300
        t = self.t_ns + (np.arange(1, n + 1) * (1e9 / RATE_HZ)).astype(np.uint64)
        s = np.linspace(0.0, 1.0, n)
        q = self.q + np.outer(s, np.linspace(0.1, 0.5, 19))
        tcp = np.zeros((n, 7))
        tcp[:, 6] = 1.0
        target = np.tile(np.array(self.pose("mug")["translation_m"] + quat_z(self.yaw["mug"])), (n, 1))
        if name == "push":
            # The nearest obstacle is pushed away from the target along x.
            other = min(("apple", "foam_brick"), key=lambda o: np.linalg.norm(self.xy[o] - self.xy["mug"]))
            start = self.xy[other].copy()
            direction = np.sign(start[0] - self.xy["mug"][0]) or 1.0
            self.xy[other] = start + np.array([direction * action["args"]["dist_m"], 0.0])
            tcp[:, 0] = start[0] + s * direction * action["args"]["dist_m"]
            tcp[:, 1], tcp[:, 2] = start[1], 0.05
            feedback = {"action": "push", "success": True, "error": None, "message": f"pushed {other}"}
        else:
            # Grasp: approach, close, lift 20 cm and hold for three seconds.
            self.lift = 0.20
            rise = np.clip((s - 0.2) / 0.2, 0.0, 1.0) * self.lift
            target[:, 2] = HEIGHTS["mug"] + rise
            tcp[:, :3] = target[:, :3] + np.array([0.0, 0.0, 0.06])
            feedback = {"action": "grasp", "success": True, "error": None, "message": "lifted the mug"}
        self.t_ns = int(t[-1])
        self.q = q[-1]
        traj = ct.Trajectory(
            control_rate_hz=RATE_HZ,
            t_ns=t,
            q_rad=q,
            world_from_tcp=tcp,
            world_from_target=target,
            finger_contacts=np.where(target[:, 2] > HEIGHTS["mug"] + 0.01, 4, 0).astype(np.uint32),
        )
        return traj, feedback, self.lift


class StubVLM:
    """A stand-in for an OpenAI-compatible VLM: clears the apple, then grasps."""

    model = "stub-vlm"

    def chat(self, messages: list, step: int) -> str:
        if step == 0:
            return json.dumps({"action": "push", "args": {"side": "right", "dist_m": 0.08}, "reason": "the apple blocks the approach"})
        return json.dumps({"action": "grasp", "args": {}, "reason": "the mug is clear"})


def main(out: str) -> int:
    robot, vlm = ToyTable(), StubVLM()
    header = {
        "episode_id": f"example/record-loop-{int(time.time())}",
        "source": "real",
        "planner": {"kind": "vlm", "request": {"model": vlm.model, "temperature": 0.0}, "max_steps": 10, "max_replans": 3},
        "scene": SCENE,
        "software": {"name": "record_loop.py", "version": "1"},
    }
    camera = {"frame_id": "camera", "width": 96, "height": 96, "fx": 90.0, "fy": 90.0, "cx": 48.0, "cy": 48.0,
              "world_from_camera": {"translation_m": [0.0, 0.0, 0.8], "rotation_xyzw": [1.0, 0.0, 0.0, 0.0]}}
    feedback = "none"
    with ct.Recorder(out, header=header) as rec:
        for step in range(10):
            t_obs = robot.t_ns
            image, objects = robot.observe()
            text = PROMPT.format(target="mug", objects=", ".join(o["name"] for o in objects), feedback=feedback)
            messages = [
                {"role": "user", "content": [
                    {"type": "image_url", "image_sha256": "", "media_type": "image/png"},
                    {"type": "text", "text": text},
                ]},
            ]
            started = time.monotonic()
            reply = vlm.chat(messages, step)
            latency = time.monotonic() - started
            parsed = json.loads(reply)
            action = {"action": parsed["action"], "args": parsed["args"]}
            traj, fb, lift = robot.run(action)
            rec.write_step({
                "step": step, "t_ns": t_obs, "t_end_ns": robot.t_ns,
                "image": image, "camera": camera, "objects": objects,
                "prompt": {"template_version": "example-v1", "messages": messages},
                "vlm": {"source": "live", "request": {"model": vlm.model, "temperature": 0.0}, "raw_reply": reply, "latency_s": latency},
                "action": action, "reason": parsed["reason"],
                "trajectory": traj,
                "feedback": fb, "target_lift_m": lift,
            })
            feedback = fb["message"]
            if action["action"] == "grasp" and fb["success"]:
                break
        summary = rec.finish(success=True, termination="success", message="lifted and held the mug")
    print(f"{out}: {summary['steps']} steps, {summary['bytes']} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "record_loop.mcap"))
