"""Fan a cleartrace bench or replay suite out over a Ray cluster.

One Ray task per shard runs the cleartrace CLI with `--shard I/N` as a
subprocess; a task that fails is retried (`--retries`). The results are
gathered into one place: the bench shards' runs into one dataset (with
`analyze export --append`) and one report, the replay verdicts into one list.
The CLI must be installed at the same path on every node, and the output
directory must be on a file system that every node shares.

usage:
  python scale/cleartrace_ray.py bench  --shards N --out DIR [--limit K] [--methods full,no-vlm]
  python scale/cleartrace_ray.py replay PATH... --shards N [--mode strict]

common options:
  --address ADDR     Ray cluster to join (default: start a local one; `auto`
                     joins the cluster of this machine)
  --num-cpus W       CPUs of a local cluster (default: all of this machine)
  --cleartrace PATH  the cleartrace binary (default: `cleartrace` on PATH)
  --cpus-per-task C  CPUs Ray reserves per task, also passed as --jobs (default 1)
  --retries R        retries of a failed task (default 2)

Exit code: 0 when every shard succeeded (and, for replay, every episode
replayed identically), 1 otherwise.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

import ray


def run_cli(cmd):
    """Runs the CLI; raises with its output when it fails, so Ray retries."""
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode not in (0, 1):
        raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}:\n{p.stderr[-4000:]}")
    return p.returncode, p.stdout, p.stderr


@ray.remote
def bench_shard(cli, shard, count, out, limit, methods, jobs):
    # A retried task starts its shard afresh: the directory is its own.
    if os.path.exists(out):
        shutil.rmtree(out)
    cmd = [cli, "bench", "--shard", f"{shard}/{count}", "--out", out, "--jobs", str(jobs)]
    if limit is not None:
        cmd += ["--limit", str(limit)]
    if methods:
        cmd += ["--methods", methods]
    code, _, err = run_cli(cmd)
    if code != 0:
        raise RuntimeError(f"bench shard {shard}/{count} exited {code}:\n{err[-4000:]}")
    return shard, out


@ray.remote
def replay_shard(cli, shard, count, paths, mode, jobs):
    cmd = [cli, "replay", *paths, "--check", "--json", "--mode", mode, "--jobs", str(jobs), "--shard", f"{shard}/{count}"]
    code, out, _ = run_cli(cmd)
    return shard, code, json.loads(out) if out.strip() else []


def gather(futures, what):
    """Waits for every task, printing progress; returns their results."""
    done, pending = [], list(futures)
    start = time.time()
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        done.extend(ray.get(ready))
        print(f"{what}: {len(done)}/{len(futures)} shards done ({time.time() - start:.0f} s)", file=sys.stderr, flush=True)
    return done


def bench(args, cli):
    out = os.path.abspath(args.out)
    if os.path.exists(os.path.join(out, "dataset")):
        sys.exit(f"{out}: already holds a dataset; choose another --out")
    os.makedirs(out, exist_ok=True)
    task = bench_shard.options(num_cpus=args.cpus_per_task, max_retries=args.retries, retry_exceptions=True)
    futures = [
        task.remote(cli, i, args.shards, os.path.join(out, f"shard-{i}"), args.limit, args.methods, args.cpus_per_task)
        for i in range(args.shards)
    ]
    results = sorted(gather(futures, "bench"))
    dataset = os.path.join(out, "dataset")
    for i, (shard, shard_out) in enumerate(results):
        cmd = [cli, "analyze", "export", os.path.join(shard_out, "episodes"), "--run-name", f"shard-{shard}", "-o", dataset]
        if i > 0:
            cmd.append("--append")
        code, _, err = run_cli(cmd)
        if code != 0:
            sys.exit(f"gathering shard {shard} failed:\n{err}")
    code, report, err = run_cli([cli, "analyze", "report", dataset, "-o", os.path.join(out, "report")])
    print(report)
    print(f"dataset: {dataset}\nreport:  {os.path.join(out, 'report', 'report.html')}")
    return 0 if code == 0 else 1


def replay(args, cli):
    task = replay_shard.options(num_cpus=args.cpus_per_task, max_retries=args.retries, retry_exceptions=True)
    paths = [os.path.abspath(p) for p in args.paths]
    futures = [task.remote(cli, i, args.shards, paths, args.mode, args.cpus_per_task) for i in range(args.shards)]
    reports = []
    worst = 0
    for _, code, shard_reports in sorted(gather(futures, "replay"), key=lambda r: r[0]):
        worst = max(worst, code)
        reports.extend(shard_reports)
    reports.sort(key=lambda r: r["source"])
    identical = sum(1 for r in reports if r["verdict"]["verdict"] == "identical")
    if args.json:
        print(json.dumps(reports))
    else:
        for r in reports:
            print(f"{r['verdict']['verdict']:<10} {r['source']}")
    print(f"{len(reports)} episodes replayed in {args.shards} shards: {identical} identical, {len(reports) - identical} diverged or failed", file=sys.stderr)
    return 0 if worst == 0 and identical == len(reports) else 1


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--address", default=None)
    ap.add_argument("--num-cpus", type=int, default=None)
    ap.add_argument("--cleartrace", default=shutil.which("cleartrace") or "cleartrace")
    ap.add_argument("--cpus-per-task", type=int, default=1)
    ap.add_argument("--retries", type=int, default=2)
    sub = ap.add_subparsers(dest="command", required=True)
    b = sub.add_parser("bench", help="cleartrace bench, one task per shard, gathered into one dataset and report")
    b.add_argument("--shards", type=int, required=True)
    b.add_argument("--out", required=True)
    b.add_argument("--limit", type=int)
    b.add_argument("--methods")
    r = sub.add_parser("replay", help="cleartrace replay --check, one task per shard, verdicts gathered")
    r.add_argument("paths", nargs="+")
    r.add_argument("--shards", type=int, required=True)
    r.add_argument("--mode", default="strict", choices=["strict", "sequential", "actions"])
    r.add_argument("--json", action="store_true", help="print the gathered reports as JSON")
    args = ap.parse_args()
    if args.shards < 1:
        ap.error("--shards must be at least 1")
    cli = os.path.abspath(args.cleartrace) if os.path.exists(args.cleartrace) else args.cleartrace
    local = {"num_cpus": args.num_cpus} if args.address is None and args.num_cpus else {}
    ray.init(address=args.address, include_dashboard=False, logging_level="ERROR", log_to_driver=False, **local)
    try:
        code = bench(args, cli) if args.command == "bench" else replay(args, cli)
    finally:
        ray.shutdown()
    sys.exit(code)


if __name__ == "__main__":
    main()
