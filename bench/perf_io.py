"""Peer measurement for `cleartrace perf io`: the official Python mcap
library records the same messages and reads the Rust-written file.

Write: from the messages as Python objects (dicts, as a Python recorder
holds them) to a file: json.dumps each (the trajectory as the JSON
trajectory docs/FORMAT.md also allows), zstd chunks of the same size, a
chunk closed at the end of every step as cleartrace does. Read: every
message of the Rust-written file, JSON decoded with json.loads and the
protobuf trajectory with mcap-protobuf-support (read_s); and every message of
the file Python wrote, with json.loads (read_json_s); and the Rust-written
file without the Foxglove view topics, which the Rust read into typed steps
skips too (read_steps_s). Prints JSON timings."""

import base64
import json
import sys
import time

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap.writer import CompressionType, Writer


# The Foxglove views the writer derives from the step messages; the Rust
# read into typed steps does not decode them (validate does).
VIEWS = {"/tf", "/scene", "/log"}


def best(repeat: int, fn) -> float:
    """The shortest of `repeat` timed runs of `fn`."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    messages_path, rust_file, out_file, repeat = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    msgs = []
    with open(messages_path) as f:
        for line in f:
            m = json.loads(line)
            m["obj"] = json.loads(base64.b64decode(m["data"]))
            del m["data"]
            msgs.append(m)

    def write() -> None:
        with open(out_file, "wb") as f:
            w = Writer(f, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
            w.start(profile="cleartrace", library="python-mcap")
            channels = {}
            step = 0
            for m in msgs:
                if m["sequence"] != step and m["topic"].startswith("/cleartrace/step/observation"):
                    w.flush()  # close the chunk at the end of each step, as cleartrace does
                    step = m["sequence"]
                cid = channels.get(m["topic"])
                if cid is None:
                    sid = w.register_schema(m["schema"], "jsonschema", m["schema_data"].encode())
                    cid = w.register_channel(m["topic"], "json", sid)
                    channels[m["topic"]] = cid
                data = json.dumps(m["obj"], separators=(",", ":")).encode()
                w.add_message(cid, m["log_time"], data, m["log_time"], sequence=m["sequence"])
            w.finish()

    def read(path: str, views: bool = True):
        def run() -> None:
            n = 0
            factory, decoders = DecoderFactory(), {}
            with open(path, "rb") as f:
                for schema, channel, message in make_reader(f).iter_messages():
                    if not views and channel.topic in VIEWS:
                        n += 1
                        continue
                    if channel.message_encoding == "protobuf":
                        if channel.id not in decoders:
                            decoders[channel.id] = factory.decoder_for("protobuf", schema)
                        decoders[channel.id](message.data)
                    else:
                        json.loads(message.data)
                    n += 1
            assert n == len(msgs), (n, len(msgs))
        return run

    write_s = best(repeat, write)
    print(json.dumps({"write_s": write_s, "read_s": best(repeat, read(rust_file)),
                      "read_steps_s": best(repeat, read(rust_file, views=False)),
                      "read_json_s": best(repeat, read(out_file)), "messages": len(msgs)}))


if __name__ == "__main__":
    main()
