"""Reads a Rust-written cleartrace episode with the official Python mcap
reader and checks its topics, counts and content against docs/FORMAT.md;
validates every cleartrace message against schemas/json/.

usage: read_episode.py SCHEMA_DIR FILE.mcap...    prints one JSON line per file
"""

import base64
import collections
import hashlib
import json
import sys

import jsonschema
from mcap.reader import make_reader

REQUIRED = ["/cleartrace/step/observation", "/camera/rgb", "/cleartrace/step/prompt", "/cleartrace/step/vlm",
            "/cleartrace/step/action", "/cleartrace/step/trajectory", "/cleartrace/step/outcome"]


def check(schema_dir, path):
    validators = {}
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
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json", channel.topic
            counts[channel.topic] += 1
            msg = json.loads(message.data)
            if schema.name.startswith("cleartrace."):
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
            for part in parts.values():
                assert part.get("step", k) == k
        attachments = [a.name for a in reader.iter_attachments()]
        assert "scene.json" in attachments, attachments
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        index = json.loads(metadata["cleartrace.index"]["index"])
        assert len(index["steps"]) == len(steps)
    return {"path": path, "steps": len(steps), "messages": sum(counts.values()), "topics": dict(sorted(counts.items()))}


def main():
    schema_dir = sys.argv[1]
    for path in sys.argv[2:]:
        print(json.dumps(check(schema_dir, path)))


if __name__ == "__main__":
    main()
