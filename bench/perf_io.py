"""Peer measurement for `cleartrace perf io`: the official Python mcap
library records the same messages and reads the Rust-written file.

Write: from the messages as Python objects (dicts, as a Python recorder
holds them) to a file: json.dumps each, zstd chunks of the same size, a
chunk closed at the end of every step as cleartrace does. Read: every
message of the Rust-written file, each JSON decoded. Prints JSON timings."""

import base64
import json
import sys
import time

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer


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

    def read() -> None:
        n = 0
        with open(rust_file, "rb") as f:
            for _schema, _channel, message in make_reader(f).iter_messages():
                json.loads(message.data)
                n += 1
        assert n == len(msgs), (n, len(msgs))

    print(json.dumps({"write_s": best(repeat, write), "read_s": best(repeat, read), "messages": len(msgs)}))


if __name__ == "__main__":
    main()
