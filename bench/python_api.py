"""The Python package against the pure-Python MCAP library, on the same steps.

Recording: the steps of real recordings (read once into Python objects: numpy
trajectories, dicts, PNG bytes) are written again (a) through
`cleartrace.Recorder` and (b) with the official `mcap` writer, each message
built as docs/FORMAT.md says (samples as dicts, hashes computed), json.dumps
and zstd chunks closed after every step. Neither syncs to disk.

Reading: every file cleartrace wrote, in full, (a) with
`cleartrace.read_episode` into numpy arrays and (b) with the `mcap` reader,
`json.loads` of every JSON message and the protobuf trajectory (format 1.2)
decoded by mcap-protobuf-support; (c) is (b) plus the trajectories gathered
into numpy arrays, which is what (a) hands out; (d) is the `mcap` reader and
`json.loads` of the files Python wrote (JSON trajectories, as format 1.1).

usage: python bench/python_api.py EPISODES_DIR [--repeat N]
Prints the times and the ratios; docs/PERFORMANCE.md has the figures.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap.writer import CompressionType, Writer

import cleartrace as ct

sys.path.insert(0, str(Path(__file__).resolve().parent))
from perf_io import best  # noqa: E402  (the best-of-N timer of the other peer measurements)

ROOT = Path(__file__).resolve().parents[1]
SCHEMAS = ROOT / "schemas" / "json"
TOPICS = [
    ("/cleartrace/episode", "cleartrace.EpisodeHeader"),
    ("/cleartrace/step/observation", "cleartrace.Observation"),
    ("/camera/rgb", "foxglove.CompressedImage"),
    ("/cleartrace/step/prompt", "cleartrace.Prompt"),
    ("/cleartrace/step/vlm", "cleartrace.VlmExchange"),
    ("/cleartrace/step/action", "cleartrace.StepAction"),
    ("/cleartrace/step/trajectory", "cleartrace.Trajectory"),
    ("/cleartrace/step/outcome", "cleartrace.StepOutcome"),
    ("/cleartrace/episode/outcome", "cleartrace.EpisodeOutcome"),
]


def step_dict(s: ct.Step) -> dict:
    """A step as a Python user hands it to the recorder."""
    o = s.observation
    a = s.action
    return {
        "step": s.index, "t_ns": o["t_ns"], "t_end_ns": s.outcome["t_end_ns"],
        "image": s.image.data, "camera": o["camera"], "objects": o["objects"],
        "prompt": {"template_version": s.prompt["template_version"], "messages": s.prompt["messages"]},
        "vlm": s.vlm, "action": a.get("action"), "reason": a.get("reason", ""), "error": a.get("error"),
        "trajectory": s.trajectory,
        "feedback": s.outcome["feedback"], "target_lift_m": s.outcome["target_lift_m"],
        "knocked_out": s.outcome["knocked_out"], "objects_after": s.outcome.get("objects_after", []),
    }


def pose(row: np.ndarray) -> dict:
    return {"translation_m": row[:3].tolist(), "rotation_xyzw": row[3:].tolist()}


def samples_of(tr: ct.Trajectory) -> list:
    """The trajectory message's samples, from the arrays (as a Python recorder must)."""
    poses = {int(i): k for k, i in enumerate(tr.obstacle_pose_index)}
    contacts: dict = {}
    for at, o, link, f in zip(tr.contact_sample, tr.contact_object, tr.contact_link, tr.contact_force_n):
        contacts.setdefault(int(at), []).append(
            {"object": tr.contact_objects[o], "link": tr.contact_links[link], "force_n": float(f)})
    out = []
    q = tr.q_rad.tolist()
    for i in range(len(tr)):
        s = {
            "t_ns": int(tr.t_ns[i]), "q_rad": q[i],
            "world_from_tcp": pose(tr.world_from_tcp[i]), "world_from_target": pose(tr.world_from_target[i]),
            "finger_contacts": int(tr.finger_contacts[i]), "digest": f"{int(tr.digest[i]):016x}",
        }
        if tr.geograsp is not None and not np.isnan(tr.geograsp[i]).all():
            s["geograsp"] = tr.geograsp[i].tolist()
        if i in contacts:
            s["obstacle_contacts"] = contacts[i]
        if i in poses:
            k = poses[i]
            s["obstacle_poses"] = [
                {"name": n, "world_from_object": pose(tr.obstacle_poses[k, m])}
                for m, n in enumerate(tr.obstacle_names) if not np.isnan(tr.obstacle_poses[k, m]).all()
            ]
        out.append(s)
    return out


def write_python(path: str, ep: ct.Episode, steps: list) -> None:
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="cleartrace", library="python-mcap")
        ch = {}
        for topic, schema in TOPICS:
            sid = w.register_schema(schema, "jsonschema", (SCHEMAS / f"{schema}.json").read_bytes())
            ch[topic] = w.register_channel(topic, "json", sid)

        def put(topic: str, seq: int, t: int, msg: dict) -> None:
            w.add_message(ch[topic], t, json.dumps(msg, separators=(",", ":")).encode(), t, sequence=seq)

        put("/cleartrace/episode", 0, 0, ep.header)
        for s in steps:
            k, t = s["step"], s["t_ns"]
            sha = hashlib.sha256(s["image"]).hexdigest()
            put("/cleartrace/step/observation", k, t, {
                "step": k, "t_ns": t, "objects": s["objects"], "camera": s["camera"],
                "image": {"sha256": sha, "format": "png", "width": 0, "height": 0, "topic": "/camera/rgb"}})
            put("/camera/rgb", k, t, {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "camera",
                                      "data": base64.b64encode(s["image"]).decode(), "format": "png"})
            msgs = s["prompt"]["messages"]
            put("/cleartrace/step/prompt", k, t, {
                "step": k, "template_version": s["prompt"]["template_version"], "messages": msgs,
                "sha256": hashlib.sha256(json.dumps(msgs, separators=(",", ":"), ensure_ascii=False).encode()).hexdigest()})
            put("/cleartrace/step/vlm", k, t, s["vlm"])
            put("/cleartrace/step/action", k, t, {"step": k, "action": s["action"], "reason": s["reason"],
                                                   "error": s["error"], "warnings": []})
            tr = s["trajectory"]
            put("/cleartrace/step/trajectory", k, t, {"step": k, "control_rate_hz": tr.control_rate_hz,
                                                       "samples": samples_of(tr), "final_digest": tr.final_digest})
            put("/cleartrace/step/outcome", k, s["t_end_ns"], {
                "step": k, "feedback": s["feedback"], "t_end_ns": s["t_end_ns"], "target_lift_m": s["target_lift_m"],
                "knocked_out": s["knocked_out"], "objects_after": s["objects_after"]})
            w.flush()
        put("/cleartrace/episode/outcome", len(steps), 0, ep.outcome or {})
        w.finish()


def write_cleartrace(path: str, ep: ct.Episode, steps: list) -> None:
    # The current format (the golden episodes are 1.1 files; an older minor
    # in the header would be written as that minor).
    header = {**ep.header, "format_version": ct.FORMAT_VERSION}
    with ct.Recorder(path, header=header, durability="none") as rec:
        for s in steps:
            rec.write_step(s)
        rec.finish(ep.outcome)


def read_python(path: str, arrays: bool) -> int:
    n = 0
    factory, decoders = DecoderFactory(), {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "protobuf":
                if channel.id not in decoders:
                    decoders[channel.id] = factory.decoder_for("protobuf", schema)
                t = decoders[channel.id](message.data)
                if arrays:
                    np.array(t.q_rad).reshape(-1, 19)
                    np.array(t.world_from_tcp).reshape(-1, 7)
                    np.array(t.world_from_target).reshape(-1, 7)
                    np.array(t.t_ns, dtype=np.uint64)
                n += 1
                continue
            m = json.loads(message.data)
            if arrays and channel.topic == "/cleartrace/step/trajectory":
                smp = m["samples"]
                np.array([s["q_rad"] for s in smp])
                np.array([s["world_from_tcp"]["translation_m"] + s["world_from_tcp"]["rotation_xyzw"] for s in smp])
                np.array([s["world_from_target"]["translation_m"] + s["world_from_target"]["rotation_xyzw"] for s in smp])
                np.array([s["t_ns"] for s in smp], dtype=np.uint64)
            n += 1
    return n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("episodes", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    files = sorted(args.episodes.rglob("*.mcap"))
    if not files:
        print(f"error: no .mcap files below {args.episodes}", file=sys.stderr)
        return 2
    eps = [ct.read_episode(f) for f in files]
    eps = [e for e in eps if e.outcome is not None and e.damage is None]
    inputs = [(e, [step_dict(s) for s in e.steps]) for e in eps]
    n_steps = sum(len(s) for _, s in inputs)
    samples = sum(len(s["trajectory"]) for _, st in inputs for s in st)
    with tempfile.TemporaryDirectory() as tmp:
        def run(writer, prefix):
            for i, (e, st) in enumerate(inputs):
                writer(os.path.join(tmp, f"{prefix}{i}.mcap"), e, st)

        w_py = best(args.repeat, lambda: run(write_python, "py-"))
        w_ct = best(args.repeat, lambda: run(write_cleartrace, "ct-"))
        written = [os.path.join(tmp, f"ct-{i}.mcap") for i in range(len(inputs))]
        by_python = [os.path.join(tmp, f"py-{i}.mcap") for i in range(len(inputs))]
        sizes = sum(os.path.getsize(f) for f in written)
        sizes_py = sum(os.path.getsize(f) for f in by_python)
        r_ct = best(args.repeat, lambda: [ct.read_episode(f) for f in written])
        r_py = best(args.repeat, lambda: [read_python(f, False) for f in written])
        r_np = best(args.repeat, lambda: [read_python(f, True) for f in written])
        r_json = best(args.repeat, lambda: [read_python(f, False) for f in by_python])
    print(f"{len(inputs)} episodes, {n_steps} steps, {samples} trajectory samples, {sizes / 1e6:.1f} MB as cleartrace writes them"
          f" ({sizes_py / 1e6:.1f} MB as the python writer does, JSON trajectories)")
    print(f"record  cleartrace.Recorder {w_ct:7.3f} s   python mcap writer {w_py:7.3f} s   ratio {w_py / w_ct:5.1f}x (goal >= 5x)")
    print(f"read    cleartrace.read_episode {r_ct:7.3f} s   python mcap + json.loads + protobuf {r_py:7.3f} s   ratio {r_py / r_ct:5.1f}x")
    print(f"        python mcap + json.loads + protobuf + numpy arrays {r_np:7.3f} s   ratio {r_np / r_ct:5.1f}x")
    print(f"        python mcap + json.loads of the JSON files python wrote {r_json:7.3f} s   ratio {r_json / r_ct:5.1f}x (goal >= 10x)")
    print(json.dumps({"episodes": len(inputs), "steps": n_steps, "samples": samples, "record_cleartrace_s": w_ct,
                      "record_python_s": w_py, "read_cleartrace_s": r_ct, "read_python_s": r_py, "read_python_numpy_s": r_np,
                      "read_python_json_s": r_json, "bytes_cleartrace": sizes, "bytes_python": sizes_py}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
