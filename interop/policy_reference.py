"""Independent reference for the GeoGrasp MLP runner, in numpy.

  policy_reference.py gen WEIGHTS.safetensors
      writes the committed random weight file (59 -> 256 -> 256 -> 256 -> 19,
      tensor names 0.weight ... 6.bias as a PyTorch nn.Sequential saves them)
  policy_reference.py eval WEIGHTS.safetensors OBS.json
      prints the tanh outputs for each 59-value observation in OBS.json
"""

import json
import struct
import sys

import numpy as np

SIZES = [59, 256, 256, 256, 19]
NAMES = [("0.weight", "0.bias"), ("2.weight", "2.bias"), ("4.weight", "4.bias"), ("6.weight", "6.bias")]


def gen(path):
    rng = np.random.RandomState(20260)
    tensors = {}
    for i, (wn, bn) in enumerate(NAMES):
        fan_in, fan_out = SIZES[i], SIZES[i + 1]
        bound = 1.0 / np.sqrt(fan_in)
        tensors[wn] = rng.uniform(-bound, bound, size=(fan_out, fan_in)).astype("<f4")
        tensors[bn] = rng.uniform(-bound, bound, size=(fan_out,)).astype("<f4")
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        data = tensors[name].tobytes()
        header[name] = {"dtype": "F32", "shape": list(tensors[name].shape), "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)


def load(path):
    raw = open(path, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    data = raw[8 + n :]
    out = {}
    for name, t in header.items():
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(data[a:b], dtype="<f4").reshape(t["shape"])
    return out


def forward(t, x):
    x = np.asarray(x, dtype=np.float64)
    for i, (wn, bn) in enumerate(NAMES):
        x = t[wn].astype(np.float64) @ x + t[bn].astype(np.float64)
        x = np.tanh(x) if i == len(NAMES) - 1 else np.maximum(x, 0.0)
    return x


def main():
    if sys.argv[1] == "gen":
        gen(sys.argv[2])
    else:
        t = load(sys.argv[2])
        obs = json.load(open(sys.argv[3]))
        print(json.dumps([forward(t, o).tolist() for o in obs]))


if __name__ == "__main__":
    main()
