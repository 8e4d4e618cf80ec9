"""Reads a Rust-written cleartrace episode with the official Python mcap
reader and checks its topics, counts and content against docs/FORMAT.md;
validates every JSON cleartrace message against schemas/json/ and decodes
the protobuf trajectory (format 1.2) with the descriptor set the file
carries, through mcap-protobuf-support.

usage: read_episode.py SCHEMA_DIR FILE.mcap...    prints one JSON line per file
"""

import base64
import collections
import hashlib
import json
import sys

import jsonschema
from google.protobuf.json_format import MessageToDict
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

REQUIRED = ["/cleartrace/step/observation", "/camera/rgb", "/cleartrace/step/prompt", "/cleartrace/step/vlm",
            "/cleartrace/step/action", "/cleartrace/step/trajectory", "/cleartrace/step/outcome"]


def trajectory_samples(columns):
    """The JSON shape of a protobuf trajectory, from its columns (docs/FORMAT.md)."""
    n = len(columns.t_ns)
    assert len(columns.q_rad_count) == n and len(columns.digest) == n
    assert len(columns.world_from_tcp) == 7 * n and len(columns.world_from_target) == 7 * n
    assert len(columns.q_rad) == sum(columns.q_rad_count)
    assert len(columns.geograsp) == sum(columns.geograsp_count)
    q, at = [], 0
    for c in columns.q_rad_count:
        q.append(list(columns.q_rad[at:at + c]))
        at += c
    fields = MessageToDict(columns, preserving_proto_field_name=True)
    return {"step": columns.step, "control_rate_hz": columns.control_rate_hz,
            "final_digest": f"{columns.final_digest:016x}", "fields": sorted(fields),
            "samples": [{"t_ns": t, "q_rad": qi, "digest": f"{d:016x}"} for t, qi, d in zip(columns.t_ns, q, columns.digest)]}


def check(schema_dir, path):
    validators = {}
    decoders = {}
    protobuf = DecoderFactory()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, "no summary"
        assert summary.statistics is not None
        counts = collections.Counter()
        steps = collections.defaultdict(dict)
        first_topic = None
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            first_topic = first_topic or channel.topic
            counts[channel.topic] += 1
            if channel.message_encoding == "protobuf":
                assert channel.topic == "/cleartrace/step/trajectory", channel.topic
                assert schema.encoding == "protobuf" and schema.name == "cleartrace.Trajectory"
                if channel.id not in decoders:
                    decoders[channel.id] = protobuf.decoder_for("protobuf", schema)
                msg = trajectory_samples(decoders[channel.id](message.data))
            else:
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json", channel.topic
                msg = json.loads(message.data)
            if schema.encoding == "jsonschema" and schema.name.startswith("cleartrace."):
                if schema.name not in validators:
                    with open(f"{schema_dir}/{schema.name}.json") as s:
                        validators[schema.name] = jsonschema.Draft202012Validator(json.load(s))
                validators[schema.name].validate(msg)
            if channel.topic in REQUIRED:
                steps[message.sequence][channel.topic] = msg
        assert first_topic == "/cleartrace/episode", first_topic
        assert sum(counts.values()) == summary.statistics.message_count
        for k, parts in sorted(steps.items()):
            missing = [t for t in REQUIRED if t not in parts]
            assert not missing, (k, missing)
            obs = parts["/cleartrace/step/observation"]
            img = base64.b64decode(parts["/camera/rgb"]["data"])
            assert hashlib.sha256(img).hexdigest() == obs["image"]["sha256"], k
            assert img.startswith(b"\x89PNG"), k
            prompt = parts["/cleartrace/step/prompt"]
            h = hashlib.sha256(json.dumps(prompt["messages"], separators=(",", ":"), ensure_ascii=False).encode()).hexdigest()
            assert h == prompt["sha256"], (k, "prompt hash")
            traj = parts["/cleartrace/step/trajectory"]
            assert all(len(s["q_rad"]) == 19 for s in traj["samples"])
            if traj["samples"]:
                assert traj["samples"][-1]["digest"] == traj["final_digest"], (k, "final digest")
            for part in parts.values():
                assert part.get("step", k) == k
        attachments = [a.name for a in reader.iter_attachments()]
        assert "scene.json" in attachments, attachments
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        index = json.loads(metadata["cleartrace.index"]["index"])
        assert len(index["steps"]) == len(steps)
    trajectories = [parts["/cleartrace/step/trajectory"] for _, parts in sorted(steps.items())]
    return {"path": path, "steps": len(steps), "messages": sum(counts.values()), "topics": dict(sorted(counts.items())),
            "samples": [len(t["samples"]) for t in trajectories],
            "digests": [[s["digest"] for s in t["samples"]] + [t["final_digest"]] for t in trajectories]}


def main():
    schema_dir = sys.argv[1]
    for path in sys.argv[2:]:
        print(json.dumps(check(schema_dir, path)))


if __name__ == "__main__":
    main()
