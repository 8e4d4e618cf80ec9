"""The peer of `cleartrace perf analyze`: the aggregations of a report, run
by DuckDB over the same Parquet dataset. Prints one JSON line with the wall
time of the eight aggregations (`seconds`, the peer of earlier figures), of
every query the report runs (`seconds_all`, the same work as the in-process
figure), the process's peak memory and the row counts it saw.

Usage: python analyze_duckdb.py DATASET [REPEAT]
"""

import json
import sys
import time

import duckdb


def tables(root: str) -> tuple[str, str]:
    """The episodes and steps tables of a dataset, as DuckDB scans them."""
    scan = "read_parquet('{}/{}/*/*.parquet', hive_partitioning = true, hive_types = {{'run': VARCHAR}})"
    return scan.format(root, "episodes"), scan.format(root, "steps")


def queries(root: str) -> list[str]:
    ep, st = tables(root)
    return [
        # Table I cells.
        f"SELECT target, level, method, count(*) AS n, sum(success::BIGINT) AS k FROM {ep} GROUP BY ALL",
        # Outcomes for pairing, sorted.
        f"SELECT method, level, target, scene, run, episode_id, success FROM {ep} ORDER BY method, scene, run, episode_id",
        # Root causes.
        f"SELECT method, level, coalesce(root_cause, 'unclassified') AS root_cause, count(*) AS n FROM {ep} WHERE NOT success GROUP BY ALL",
        # Step-error labels.
        f"SELECT method, label, sum(vlm_called::BIGINT) AS with_call, count(*) AS n FROM (SELECT method, unnest(labels) AS label, vlm_called FROM {st}) GROUP BY ALL",
        # Planner cost.
        f"""SELECT method, count(*) AS steps, sum(vlm_called::BIGINT) AS calls,
                   median(latency_s) FILTER (WHERE vlm_called) AS median,
                   quantile_cont(latency_s, 0.95) FILTER (WHERE vlm_called) AS p95,
                   max(latency_s) FILTER (WHERE vlm_called) AS max,
                   sum(latency_s) FILTER (WHERE vlm_called) AS total,
                   sum(total_tokens) AS tokens, count(total_tokens) AS with_usage,
                   sum((cache = 'hit')::BIGINT) AS cache_hits
            FROM {st} GROUP BY method""",
        # Steps to success.
        f"SELECT method, steps, success, count(*) AS n FROM {ep} GROUP BY ALL",
        # Recovery.
        f"SELECT method, level, count(*) AS n, sum(success::BIGINT) AS k FROM {ep} WHERE first_failure_step IS NOT NULL GROUP BY ALL",
        # Grasps per object.
        f"SELECT target, method, count(*) AS n, sum(success::BIGINT) AS k FROM {st} WHERE action = 'grasp' AND valid GROUP BY ALL",
    ]


def report_queries(root: str) -> list[str]:
    """The rest of what `Report::build` asks of the dataset: the episodes
    left out of the rates, the root-cause details and the diagnosis (every
    counted episode with its first action, and the knock-outs). With
    `queries`, the same work as the in-process figure."""
    ep, st = tables(root)
    not_infrastructure = "(root_cause IS NULL OR root_cause <> 'infrastructure_error')"
    # cleartrace_schemas::ActionKind::ALL, as the report's query names them.
    skills = ", ".join(
        f"'{k}'" for k in ["push", "pull", "move_to", "lift", "lower", "grasp", "initarm", "inithand"]
    )
    observation_only = f"(action IS NOT NULL AND valid AND success AND action NOT IN ({skills}))"
    return [
        f"SELECT count(*) FROM {ep} WHERE NOT {not_infrastructure}",
        f"SELECT count(*) FROM {ep} WHERE success IS NULL AND {not_infrastructure}",
        f"""SELECT method, level, root_cause, coalesce(root_cause_detail, '(no detail)') AS detail, count(*) AS n
            FROM {ep} WHERE NOT success AND root_cause IS NOT NULL GROUP BY ALL""",
        f"""SELECT e.run, e.episode_id, method, planner, level, target, success, root_cause,
                   root_cause_detail, planner_finding, steps, clearing_actions, f.first_action
            FROM {ep} e LEFT JOIN (
                SELECT run, episode_id, arg_min_null(action, step) AS first_action
                FROM {st} WHERE NOT {observation_only} GROUP BY ALL
            ) f USING (run, episode_id)
            WHERE {not_infrastructure} AND success IS NOT NULL
            ORDER BY e.run, e.episode_id""",
        f"""SELECT run, episode_id, method, level, knockout_object, knockout_phase, knockout_mover,
                   knockout_target_state
            FROM {st} WHERE knockout_object IS NOT NULL ORDER BY run, episode_id""",
    ]


def peak_memory_kb() -> float:
    """VmHWM of this process. Unlike ru_maxrss, it is not inherited from
    the parent across fork and exec."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return float(line.split()[1])
    return float("nan")


def main() -> int:
    root = sys.argv[1]
    repeat = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    best = float("inf")
    best_all = float("inf")
    rows = 0
    for _ in range(repeat):
        con = duckdb.connect()
        t = time.perf_counter()
        rows = sum(len(con.execute(q).fetchall()) for q in queries(root))
        first = time.perf_counter() - t
        rows += sum(len(con.execute(q).fetchall()) for q in report_queries(root))
        best = min(best, first)
        best_all = min(best_all, time.perf_counter() - t)
        con.close()
    peak_kb = peak_memory_kb()
    print(
        json.dumps(
            {
                "seconds": best,
                "seconds_all": best_all,
                "peak_rss_mb": peak_kb / 1024.0,
                "result_rows": rows,
                "duckdb": duckdb.__version__,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
