"""Writes a cleartrace episode with the official Python mcap writer, using
nothing but docs/FORMAT.md and the JSON Schemas in schemas/json/. The test
suite then checks that `cleartrace validate` and the Rust reader accept it.

usage: write_episode.py SCHEMA_DIR OUT.mcap [STEPS] [--foreign-object] [--protobuf-trajectory]

--foreign-object puts an object outside the simulation catalog on the table
(a valid file that `validate` warns cannot be replayed).
--protobuf-trajectory writes a format 1.2 file whose trajectories are the
protobuf columns of docs/FORMAT.md ("Trajectories"), compiling
SCHEMA_DIR/../proto/cleartrace/trajectory.proto with protoc (grpcio-tools).
"""

import hashlib
import json
import math
import struct
import sys
import zlib

from mcap.writer import CompressionType, Writer

JOINTS = [f"joint{i}" for i in range(1, 8)] + [
    "thumb_bend", "thumb_rota1", "thumb_rota2", "index_abduction", "index_joint1", "index_joint2",
    "middle_joint1", "middle_joint2", "ring_joint1", "ring_joint2", "pinky_joint1", "pinky_joint2",
]
CREATED_NS = 1_700_000_000_000_000_000


def png_rgb(width, height, pixel):
    """A minimal PNG encoder: 8-bit RGB, no filter."""
    raw = b"".join(b"\x00" + b"".join(bytes(pixel(x, y)) for x in range(width)) for y in range(height))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def sha256(b):
    return hashlib.sha256(b).hexdigest()


def pose(x, y, z, yaw=0.0):
    return {"translation_m": [x, y, z], "rotation_xyzw": [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]}


def compact(value):
    """Compact JSON as docs/FORMAT.md defines it for hashes and cache keys."""
    return json.dumps(value, separators=(",", ":"), ensure_ascii=False).encode()


def index_action(action):
    """The index's action string, by the grammar in docs/FORMAT.md ("[index]")."""
    a = action["args"]
    if action["action"] in ("push", "pull"):
        return f"{action['action']}({a['side']}, {a['dist_m']:.3f})"
    if action["action"] in ("lift", "lower"):
        return f"{action['action']}({a['height_m']:.3f})"
    if action["action"] == "move_to":
        return f"move_to({a['name']})"
    return f"{action['action']}()"


def trajectory_class(proto_dir):
    """The protobuf class of cleartrace.Trajectory and its FileDescriptorSet
    bytes, compiled from the committed .proto."""
    import os
    import tempfile

    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from grpc_tools import protoc

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "set.bin")
        rc = protoc.main(["protoc", f"-I{proto_dir}", f"--descriptor_set_out={out}", "cleartrace/trajectory.proto"])
        assert rc == 0, "protoc failed"
        with open(out, "rb") as f:
            data = f.read()
    fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("cleartrace.Trajectory")), data


def trajectory_columns(cls, k, samples, final_digest):
    """The JSON trajectory's samples as the protobuf columns."""
    m = cls(step=k, control_rate_hz=60.0, final_digest=int(final_digest, 16))
    for s in samples:
        m.t_ns.append(s["t_ns"])
        m.finger_contacts.append(s["finger_contacts"])
        m.digest.append(int(s["digest"], 16))
        m.q_rad_count.append(len(s["q_rad"]))
        m.q_rad.extend(s["q_rad"])
        tcp, target = s["world_from_tcp"], s["world_from_target"]
        m.world_from_tcp.extend(tcp["translation_m"] + tcp["rotation_xyzw"])
        m.world_from_target.extend(target["translation_m"] + target["rotation_xyzw"])
    return m.SerializeToString()


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    foreign = "--foreign-object" in sys.argv
    binary = "--protobuf-trajectory" in sys.argv
    schema_dir, out = args[0], args[1]
    steps = int(args[2]) if len(args) > 2 else 3
    brick = ("banana", "011_banana") if foreign else ("foam_brick", "061_foam_brick")
    scene = {
        "benchmark": "clutter-bench",
        "scene_id": "python-mug-l1-00",
        "target": {"name": "mug", "object_id": "025_mug", "pose": {"x_m": 0.0, "y_m": 0.01, "yaw_rad": 0.3}},
        "obstacles": [
            {"name": "apple", "object_id": "013_apple", "pose": {"x_m": 0.07, "y_m": 0.0, "yaw_rad": 0.0}},
            {"name": brick[0], "object_id": brick[1], "pose": {"x_m": -0.06, "y_m": 0.04, "yaw_rad": 1.0}},
        ],
        "level": 1,
        "scene_index": 0,
    }
    header = {
        "format_version": "1.2" if binary else "1.0",
        "episode_id": "python-written",
        "created_unix_ns": CREATED_NS,
        "source": "external",
        "robot": {"name": "xarm7+xhand", "joint_names": JOINTS, "control_rate_hz": 60.0},
        "method": "full",
        "planner": {"kind": "external", "max_steps": 40, "max_replans": 5},
        "scene": scene,
        "software": {"name": "python-interop", "version": "1"},
        "seed": 0,
    }
    topics = [
        ("/cleartrace/episode", "cleartrace.EpisodeHeader"),
        ("/cleartrace/step/observation", "cleartrace.Observation"),
        ("/camera/rgb", "foxglove.CompressedImage"),
        ("/cleartrace/step/prompt", "cleartrace.Prompt"),
        ("/cleartrace/step/vlm", "cleartrace.VlmExchange"),
        ("/cleartrace/step/action", "cleartrace.StepAction"),
        ("/log", "foxglove.Log"),
        ("/cleartrace/step/trajectory", "cleartrace.Trajectory"),
        ("/cleartrace/step/outcome", "cleartrace.StepOutcome"),
        ("/cleartrace/episode/outcome", "cleartrace.EpisodeOutcome"),
    ]
    with open(out, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="cleartrace", library="python-interop")
        ch = {}
        for topic, schema in topics:
            if binary and topic == "/cleartrace/step/trajectory":
                import os
                cls, descriptor_set = trajectory_class(os.path.join(schema_dir, "..", "proto"))
                sid = w.register_schema(schema, "protobuf", descriptor_set)
                ch[topic] = w.register_channel(topic, "protobuf", sid)
                continue
            with open(f"{schema_dir}/{schema}.json", "rb") as s:
                sid = w.register_schema(schema, "jsonschema", s.read())
            ch[topic] = w.register_channel(topic, "json", sid)

        def put(topic, seq, t_ns, msg):
            data = msg if isinstance(msg, bytes) else json.dumps(msg).encode()
            w.add_message(ch[topic], CREATED_NS + t_ns, data, CREATED_NS + t_ns, sequence=seq)

        w.add_attachment(CREATED_NS, CREATED_NS, "scene.json", "application/json", json.dumps(scene).encode())
        put("/cleartrace/episode", 0, 0, header)
        t = 0
        dt = 1_000_000_000 // 60
        index_steps = []
        for k in range(steps):
            img = png_rgb(32, 32, lambda x, y: (x * 8 % 256, y * 8 % 256, (k * 40) % 256))
            stamp = {"sec": (CREATED_NS + t) // 1_000_000_000, "nsec": (CREATED_NS + t) % 1_000_000_000}
            objects = [
                {"name": "mug", "object_id": "025_mug", "role": "target", "world_from_object": pose(0.0, 0.01, 0.04, 0.3)},
                {"name": "apple", "object_id": "013_apple", "role": "obstacle", "world_from_object": pose(0.07 + 0.02 * k, 0.0, 0.037)},
                {"name": brick[0], "object_id": brick[1], "role": "obstacle", "world_from_object": pose(-0.06, 0.04, 0.025, 1.0)},
            ]
            obs = {
                "step": k, "t_ns": t, "objects": objects,
                "camera": {"frame_id": "camera", "width": 32, "height": 32, "fx": 30.0, "fy": 30.0, "cx": 16.0, "cy": 16.0,
                           "world_from_camera": pose(0.5, 0.0, 0.4)},
                "image": {"sha256": sha256(img), "format": "png", "width": 32, "height": 32, "topic": "/camera/rgb"},
            }
            put("/cleartrace/step/observation", k, t, obs)
            import base64
            put("/camera/rgb", k, t, {"timestamp": stamp, "frame_id": "camera", "data": base64.b64encode(img).decode(), "format": "png"})
            messages = [
                {"role": "system", "content": [{"type": "text", "text": "You are a careful and disciplined robot manipulation planner."}]},
                {"role": "user", "content": [
                    {"type": "image_url", "image_sha256": sha256(img), "media_type": "image/png"},
                    {"type": "text", "text": f"Step {k}: the target is a mug. Output the next action in JSON."},
                ]},
            ]
            prompt_hash = sha256(compact(messages))
            put("/cleartrace/step/prompt", k, t, {"step": k, "template_version": "python-v1", "messages": messages, "sha256": prompt_hash})
            last = k == steps - 1
            if last:
                action, reply = {"action": "grasp", "args": {}}, '{"action": "grasp", "args": {}, "reason": "clear"}'
            else:
                action = {"action": "push", "args": {"side": "right", "dist_m": 0.05}}
                reply = json.dumps({**action, "reason": "apple blocks the approach"})
            # The cache key: "Cache key" in docs/FORMAT.md, request fields in its order.
            request = {"model": "some-vlm", "temperature": 0.0, "seed": 0, "max_tokens": 256}
            put("/cleartrace/step/vlm", k, t, {
                "step": k, "source": "live", "request": request, "raw_reply": reply, "latency_s": 0.4,
                "cache_key": sha256(compact([request, messages])), "cache": "bypass", "attempts": 1,
            })
            put("/cleartrace/step/action", k, t, {"step": k, "action": action, "reason": "python", "error": None, "warnings": []})
            put("/log", k, t, {"timestamp": stamp, "level": 2, "message": f"step {k}: {index_action(action)} | python", "name": "planner", "file": "", "line": k})
            samples = []
            for i in range(10):
                t += dt
                samples.append({
                    "t_ns": t, "q_rad": [0.1 * j + 0.01 * i for j in range(19)],
                    "world_from_tcp": pose(0.3, 0.0, 0.2 - 0.01 * i), "world_from_target": pose(0.0, 0.01, 0.04 + (0.02 * i if last else 0.0), 0.3),
                    "finger_contacts": 3 if last else 0, "digest": f"{(k * 1000 + i) * 2654435761 % (1 << 64):016x}",
                })
            if binary:
                put("/cleartrace/step/trajectory", k, t, trajectory_columns(cls, k, samples, samples[-1]["digest"]))
            else:
                put("/cleartrace/step/trajectory", k, t, {"step": k, "control_rate_hz": 60.0, "samples": samples, "final_digest": samples[-1]["digest"]})
            t += dt
            lift = 0.18 if last else 0.0
            feedback = {"action": action["action"], "success": True, "error": None, "message": "ok"}
            put("/cleartrace/step/outcome", k, t, {"step": k, "feedback": feedback, "t_end_ns": t, "target_lift_m": lift, "knocked_out": []})
            index_steps.append({"step": k, "action": index_action(action), "success": feedback["success"], "error": feedback["error"], "t_end_ns": t})
        outcome = {
            "success": True, "termination": "success", "steps": steps, "replans": 0, "final_target_lift_m": 0.18,
            "max_target_lift_m": 0.18, "hold_time_s": 2.0, "episode_time_s": t / 1e9, "wall_time_s": 1.0, "message": "lifted and held",
        }
        put("/cleartrace/episode/outcome", steps, t, outcome)
        w.add_metadata("cleartrace.index", {
            "format_version": header["format_version"], "episode_id": header["episode_id"],
            "index": json.dumps({"header": header, "steps": index_steps, "outcome": outcome}),
        })
        w.finish()


if __name__ == "__main__":
    main()
