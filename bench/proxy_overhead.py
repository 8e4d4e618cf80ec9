"""Overhead of `cleartrace proxy vlm` per request, with concurrent clients.

    python bench/proxy_overhead.py PATH/TO/cleartrace [--clients 8] [--requests 200]

Starts the loopback fake upstream (interop/fake_vlm.py) and the proxy, then
sends the same kind of request (a 128x128-sized PNG as a data URL and a
prompt of the engine's size) from N client threads with keep-alive
connections, in three ways, and prints median and p99 latency of each:

  direct   straight to the fake upstream (the peer)
  miss     through the proxy, every request new (keyed, forwarded, stored)
  hit      through the proxy, every request already cached (offline replay)

The overhead of a miss is `miss - direct`; a hit never reaches the upstream.
"""

import argparse
import base64
import http.client
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
IMAGE = base64.b64encode(os.urandom(30_000)).decode()  # about a 128x128 camera PNG
PROMPT = "x" * 3000  # about the engine's step prompt


def body(i):
    return json.dumps({
        "model": "plain",
        "temperature": 0.0,
        "max_tokens": 256,
        "messages": [
            {"role": "system", "content": PROMPT},
            {"role": "user", "content": [
                {"type": "image_url", "image_url": {"url": "data:image/png;base64," + IMAGE}},
                {"type": "text", "text": "request %d" % i},
            ]},
        ],
    })


def run(port, ids, clients):
    lat = []
    lock = threading.Lock()
    chunks = [ids[k::clients] for k in range(clients)]

    def worker(mine):
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        for i in mine:
            b = body(i)
            t = time.perf_counter()
            c.request("POST", "/v1/chat/completions", b, {"Content-Type": "application/json"})
            r = c.getresponse()
            r.read()
            dt = time.perf_counter() - t
            if r.status != 200:
                raise SystemExit("HTTP %d" % r.status)
            with lock:
                lat.append(dt)
        c.close()

    threads = [threading.Thread(target=worker, args=(m,)) for m in chunks]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    lat.sort()
    return {
        "median_ms": 1000 * statistics.median(lat),
        "p99_ms": 1000 * lat[min(len(lat) - 1, int(0.99 * len(lat)))],
        "requests_per_s": len(lat) / wall,
    }


def start(cmd, stream):
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = getattr(p, stream).readline()
    return p, line


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cleartrace")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--requests", type=int, default=200)
    a = ap.parse_args()
    up, line = start([sys.executable, os.path.join(ROOT, "interop/fake_vlm.py"), "--lifetime", "600"], "stdout")
    up_port = int(line.split()[-1])
    cache = tempfile.mkdtemp()
    proxy, line = start([a.cleartrace, "proxy", "vlm", "--listen", "127.0.0.1:0", "--cache", cache,
                         "--upstream", "http://127.0.0.1:%d" % up_port], "stderr")
    port = int(line.split("http://127.0.0.1:")[1].split("/")[0])
    try:
        n = a.requests
        run(up_port, list(range(-50, 0)), a.clients)  # warm up
        direct = run(up_port, list(range(n)), a.clients)
        miss = run(port, list(range(n)), a.clients)
        hit = run(port, list(range(n)), a.clients)
    finally:
        proxy.terminate()
        up.terminate()
    out = {"clients": a.clients, "requests": a.requests, "direct": direct, "miss": miss, "hit": hit,
           "miss_overhead_median_ms": miss["median_ms"] - direct["median_ms"],
           "miss_overhead_p99_ms": miss["p99_ms"] - direct["p99_ms"],
           "miss_over_direct": miss["median_ms"] / direct["median_ms"]}
    for k in ["direct", "miss", "hit"]:
        print("%-7s median %7.2f ms  p99 %7.2f ms  %7.0f req/s" % (k, out[k]["median_ms"], out[k]["p99_ms"], out[k]["requests_per_s"]))
    print("miss overhead over direct: median %+.2f ms, p99 %+.2f ms (ratio %.2f)" % (
        out["miss_overhead_median_ms"], out["miss_overhead_p99_ms"], out["miss_over_direct"]))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
