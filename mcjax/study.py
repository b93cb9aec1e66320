"""Run a sweep end to end: phase 1 (vmapped traffic per chunk, in this process) feeds
phase 2 (one task per (point, planner, episode) on an executor); rows stream to the output
directory as they arrive."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

from mcjax.config import config_hash, to_dict
from mcjax.io import OutputDir, OutputError, provenance
from mcjax.planners import get_spec
from mcjax.sweep import Sweep

__all__ = ["run_study"]

log = logging.getLogger("mcjax")


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _tasks(sweep: Sweep, points, done: set, traces: bool, chunk: int | None) -> Iterator[dict]:
    """One task per (point, planner, episode) not yet done; the traffic of each chunk of
    episodes comes from one vmapped call, shared by every planner (common random numbers)."""
    from mcjax.montecarlo import POLICIES, traffic_for_episodes

    for pt in points:
        cfg = pt.config
        key = config_hash(cfg)
        data = to_dict(cfg)
        todo = [e for e in range(sweep.episodes)
                if any((pt.index, p, e) not in done for p in sweep.planners)]
        if not todo:
            continue
        policies = sorted({get_spec(p).policy for p in sweep.planners if get_spec(p).policy},
                          key=POLICIES.index) or ["estimated"]
        for idx, batch in traffic_for_episodes(cfg, todo, policies, chunk):
            for j, e in enumerate(idx):
                shared = {"sv_x": batch.sv_x[j], "sv_v": batch.sv_v[j], "sv_a": batch.sv_a[j],
                          "acc_bounds": batch.acc_bounds[j]}
                for planner in sweep.planners:
                    if (pt.index, planner, int(e)) in done:
                        continue
                    pol = get_spec(planner).policy
                    occ = {pol: batch.occupancy[pol][j]} if pol else {}
                    yield {"point": pt.index, "planner": planner, "episode": int(e),
                           "cfg_key": key, "cfg": data, "trace": traces,
                           "traffic": {**shared, "occupancy": occ}}


def run_study(sweep: Sweep, out_dir: str | Path, executor: str = "process",
              workers: int | None = None, scheduler: str | None = None,
              dask_local: int | None = None, resume: bool = False, overwrite: bool = False,
              traces: bool = False, fmt: str = "parquet", quiet: bool = False,
              flush_rows: int = 50, flush_s: float = 10.0):
    """Run ``sweep`` into ``out_dir``; returns the final episode DataFrame."""
    from tqdm import tqdm

    from mcjax.executors import make_executor

    points = sweep.points()
    out = OutputDir(out_dir, resume=resume, overwrite=overwrite)
    old = out.read_manifest() if resume else None
    if old is not None and old.get("sweep") != json.loads(json.dumps(sweep.to_dict())):
        raise OutputError(f"--resume {str(out.root)!r}: the sweep differs from the one this "
                          "directory was started with")
    done = out.done_keys() if resume else set()
    total = len(points) * len(sweep.planners) * sweep.episodes
    manifest = {
        "sweep": sweep.to_dict(),
        "points": [{"point": p.index, "params": p.params, "config_hash": config_hash(p.config),
                    "config": to_dict(p.config)} for p in points],
        "master_seed": sweep.seed, "executor": executor,
        "started": (old or {}).get("started", _now()), "resumed": _now() if resume else None,
        "status": "running", "counts": {"total": total, "done_before": len(done)},
        **provenance(),
    }
    out.write_manifest(manifest)
    meta = {"mcjax.provenance": json.dumps({k: manifest[k] for k in
                                            ("sweep", "master_seed", "mcjax", "git_commit",
                                             "python", "jax", "casadi", "numpy", "host")},
                                           default=str)}
    params_of = {p.index: p.params for p in points}
    prebuild = []
    for p in points:
        for planner in sweep.planners:
            prebuild.append((config_hash(p.config), to_dict(p.config), planner,
                             p.config.scenario.n_svs))
    ex = make_executor(executor, workers, scheduler, dask_local, prebuild)
    manifest["workers"] = ex.workers
    buf: list[dict] = []
    last_flush = time.monotonic()
    failures = 0
    remaining = {p.index: sum((p.index, pl, e) not in done for pl in sweep.planners
                              for e in range(sweep.episodes)) for p in points}
    bar = tqdm(total=total, initial=len(done), disable=quiet, unit="ep", dynamic_ncols=True,
               desc=sweep.name)

    def on_result(res: dict) -> None:
        nonlocal last_flush, failures
        row = res["row"]
        row = {**params_of[row["point"]], **row}
        buf.append(row)
        failures += bool(row.get("failed"))
        if res.get("trace") is not None:
            out.write_trace(row["planner"], row["point"], row["episode"], res["trace"])
        bar.update(1)
        bar.set_postfix(failures=failures, refresh=False)
        remaining[row["point"]] -= 1
        if remaining[row["point"]] == 0 and not quiet:
            params = ", ".join(f"{k}={v}" for k, v in params_of[row["point"]].items())
            bar.write(f"point {row['point']}{f' ({params})' if params else ''}: done")
        if len(buf) >= flush_rows or time.monotonic() - last_flush > flush_s:
            out.write_rows(buf, meta)
            buf.clear()
            last_flush = time.monotonic()

    t0 = time.perf_counter()
    try:
        ex.run(_tasks(sweep, points, done, traces, None), on_result)
    finally:
        out.write_rows(buf, meta)
        buf.clear()
        bar.close()
        ex.close()
    wall = time.perf_counter() - t0
    df = out.compact(meta)
    if fmt == "csv":
        out.write_csv(df)
    manifest.update({"status": "complete", "finished": _now(), "wall_s": round(wall, 2),
                     "counts": {"total": total, "done_before": len(done),
                                "rows": int(len(df)),
                                "failed": int(df["failed"].sum()) if len(df) else 0}})
    out.write_manifest(manifest)
    return df
