"""Opens a cleartrace dataset with pyarrow, DuckDB and Polars, checks that
all three see the same rows, and prints what they saw as JSON.

Usage: python read_dataset.py DATASET
"""

import json
import pathlib
import sys

import duckdb
import polars as pl
import pyarrow.dataset as ds


def main() -> int:
    root = pathlib.Path(sys.argv[1])
    manifest = json.loads((root / "dataset.json").read_text())
    want_episodes = sum(r["episodes"] for r in manifest["runs"])
    want_steps = sum(r["steps"] for r in manifest["runs"])

    out = {}
    # pyarrow: one dataset per table, hive partitioning adds `run`.
    for table in ("episodes", "steps"):
        d = ds.dataset(root / table, format="parquet", partitioning="hive")
        t = d.to_table()
        out[f"pyarrow_{table}"] = t.num_rows
        out[f"pyarrow_{table}_columns"] = t.column_names
    ep = ds.dataset(root / "episodes", format="parquet", partitioning="hive").to_table()
    by_method = {}
    for m, s in zip(ep.column("method").to_pylist(), ep.column("success").to_pylist()):
        k, n = by_method.get(m, (0, 0))
        by_method[m] = (k + int(s), n + 1)
    out["pyarrow_success_by_method"] = {m: list(v) for m, v in sorted(by_method.items())}
    out["pyarrow_runs"] = sorted(set(ep.column("run").to_pylist()))

    # DuckDB: glob over the partitions.
    con = duckdb.connect()
    q = f"""
        SELECT method, sum(success::INT) AS k, count(*) AS n
        FROM read_parquet('{root}/episodes/*/*.parquet', hive_partitioning = true)
        GROUP BY method ORDER BY method
    """
    out["duckdb_success_by_method"] = {m: [k, n] for m, k, n in con.execute(q).fetchall()}
    # As the report counts them: infrastructure errors left out.
    q = f"""
        SELECT method, sum(success::INT) AS k, count(*) AS n
        FROM read_parquet('{root}/episodes/*/*.parquet', hive_partitioning = true)
        WHERE root_cause IS DISTINCT FROM 'infrastructure_error'
        GROUP BY method ORDER BY method
    """
    out["duckdb_counted_success_by_method"] = {m: [k, n] for m, k, n in con.execute(q).fetchall()}
    out["duckdb_steps"] = con.execute(
        f"SELECT count(*) FROM read_parquet('{root}/steps/*/*.parquet', hive_partitioning = true)"
    ).fetchone()[0]
    labels = con.execute(
        f"""SELECT label, count(*) FROM (
              SELECT unnest(labels) AS label
              FROM read_parquet('{root}/steps/*/*.parquet', hive_partitioning = true))
            GROUP BY label ORDER BY label"""
    ).fetchall()
    out["duckdb_labels"] = {l: c for l, c in labels}
    out["duckdb_runs"] = [
        r[0]
        for r in con.execute(
            f"SELECT DISTINCT run FROM read_parquet('{root}/episodes/*/*.parquet', hive_partitioning = true) ORDER BY run"
        ).fetchall()
    ]

    # Polars (Python): a lazy scan with hive partitioning.
    lf = pl.scan_parquet(root / "episodes", hive_partitioning=True)
    g = lf.group_by("method").agg(pl.col("success").sum().alias("k"), pl.len().alias("n")).sort("method").collect()
    out["polars_success_by_method"] = {r["method"]: [r["k"], r["n"]] for r in g.iter_rows(named=True)}

    problems = []
    if out["pyarrow_episodes"] != want_episodes:
        problems.append(f"pyarrow read {out['pyarrow_episodes']} episodes, dataset.json says {want_episodes}")
    if out["pyarrow_steps"] != want_steps or out["duckdb_steps"] != want_steps:
        problems.append(f"steps: pyarrow {out['pyarrow_steps']}, duckdb {out['duckdb_steps']}, dataset.json {want_steps}")
    if not (out["pyarrow_success_by_method"] == out["duckdb_success_by_method"] == out["polars_success_by_method"]):
        problems.append("the three readers disagree on success by method")
    out["problems"] = problems
    print(json.dumps(out, sort_keys=True))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
