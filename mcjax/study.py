"""Run a sweep end to end: phase 1 (vmapped traffic per chunk, in this process) feeds
phase 2 (one task per (point, planner, episode) on an executor); rows stream to the output
directory as they arrive.

Order of work, so that a run that cannot succeed touches nothing: every point's config and
input file is validated (when the sweep is loaded), the output directory's preconditions
are checked (:meth:`mcjax.io.OutputDir.check`), a resume is compared with the run it
continues (sweep, input files by content hash, mcjax's code), the output is locked, the
executor is started (a Dask scheduler must answer within a few seconds); only then is the
first manifest written. An interrupted run keeps the rows it wrote (``--resume``
continues it); an interrupted overwrite leaves the old output as it was.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import json
import logging
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

from mcjax.config import config_hash, to_dict
from mcjax.io import (
    FORMAT,
    OutputDir,
    OutputError,
    code_fingerprint,
    file_sha256,
    provenance,
    row_keys,
    versions,
    worker_fingerprint,
)
from mcjax.planners import get_spec
from mcjax.sweep import Sweep, input_files

__all__ = ["run_study", "input_hashes", "IncompleteRun", "UserCodeError"]

log = logging.getLogger("mcjax")


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def input_hashes(sweep: Sweep, points) -> dict[str, str]:
    """sha256 of everything outside the sweep file that shapes the results: each
    distribution file (the shipped one too), each user metric's module and mcjax's code."""
    from importlib import resources

    from mcjax.distribution import BUILTIN_FILE
    from mcjax.metrics import resolve_metric

    out: dict[str, str] = {"mcjax code": code_fingerprint()}
    for pt in points:
        if not pt.config.distribution.path:
            ref = resources.files("mcjax").joinpath("data", BUILTIN_FILE)
            out["distribution (built in)"] = hashlib.sha256(ref.read_bytes()).hexdigest()
        for key, path in input_files(pt.config).items():
            out[f"{key} {path}"] = file_sha256(path)
    for spec in sweep.metrics:
        from mcjax import metrics

        fn = metrics._REGISTRY[resolve_metric(spec)]
        src = inspect.getsourcefile(fn)
        out[f"metric {spec}"] = file_sha256(src) if src else "unknown"
    return out


def _tasks(sweep: Sweep, points, done: set, traces: bool, chunk: int | None) -> Iterator[dict]:
    """One task per (point, planner, episode) not yet done; the traffic of each chunk of
    episodes comes from one vmapped call, shared by every planner (common random numbers)."""
    from mcjax.executors import check_stop
    from mcjax.traffic.phase import POLICIES, traffic_for_episodes

    for pt in points:
        cfg = pt.config
        key = config_hash(cfg)
        data = to_dict(cfg)
        todo = [e for e in range(sweep.episodes)
                if any((pt.index, p, e) not in done for p in sweep.planners)]
        if not todo:
            continue
        policies = sorted({get_spec(p).occupancy for p in sweep.planners if get_spec(p).occupancy},
                          key=POLICIES.index) or ["estimated"]
        for idx, batch in traffic_for_episodes(cfg, todo, policies, chunk, lean=True):
            check_stop()
            for j, e in enumerate(idx):
                shared = {"sv_x": batch.sv_x[j], "sv_v": batch.sv_v[j], "sv_a": batch.sv_a[j],
                          "acc_bounds": batch.acc_bounds[j], "ev_init": batch.ev_init[j],
                          "init_draws": int(batch.init_draws[j]),
                          "init_ok": bool(batch.init_ok[j])}
                for planner in sweep.planners:
                    if (pt.index, planner, int(e)) in done:
                        continue
                    pol = get_spec(planner).occupancy
                    occ = {pol: batch.occupancy[pol][j]} if pol else {}
                    yield {"point": pt.index, "planner": planner, "episode": int(e),
                           "cfg_key": key, "cfg": data, "trace": traces,
                           "metrics": list(sweep.metrics),
                           "import_paths": list(sweep.import_paths),
                           "traffic": {**shared, "occupancy": occ}}


def _check_resume(old: dict | None, sweep: Sweep, inputs: dict[str, str], options: dict,
                  root: str) -> None:
    """A resume continues only the same sweep on the same inputs, with the same output
    options and the same dependency versions: rows of two of them never mix."""
    if old is None:
        return
    if old.get("sweep") != json.loads(json.dumps(sweep.to_dict())):
        raise OutputError(f"--resume {root}: the sweep differs from the one this "
                          "directory was started with")
    before = old.get("inputs", {})
    for k in sorted(set(before) | set(inputs)):
        if before.get(k) != inputs.get(k):
            was, now = (str(x)[:12] if x else "absent" for x in (before.get(k), inputs.get(k)))
            raise OutputError(f"--resume {root}: {k} changed since the run started "
                              f"(sha256 {was}… -> {now}…); rows of two inputs would mix "
                              "(use a new --out, or --overwrite)")
    was_opts = old.get("options", {"traces": False, "format": "parquet"})
    for k, v in options.items():
        if was_opts.get(k) != v:
            flag = {"traces": "--traces", "format": "--format"}.get(k, k)
            raise OutputError(f"--resume {root}: {flag} = {v!r} but the run was started with "
                              f"{was_opts.get(k)!r}; resume with the same options (or use "
                              "--overwrite)")
    for k, v in versions().items():
        if k in old and old[k] != v:
            raise OutputError(f"--resume {root}: {k} {old[k]} -> {v} since the run started; "
                              "rows computed by two versions would mix (use a new --out, or "
                              "--overwrite)")


def _expected(sweep: Sweep, points) -> set[tuple[int, str, int]]:
    return {(p.index, pl, e) for p in points for pl in sweep.planners
            for e in range(sweep.episodes)}


class UserCodeError(OutputError):
    """A user's metric (or other plugin code) broke a rule of the dataset (e.g. returned a
    column that collides with a key or a built-in): the run stops, nothing is mixed."""


class IncompleteRun(OutputError):
    """The run ended without every expected row (infrastructure failures): ``--resume``
    computes the rest."""


def run_study(sweep: Sweep, out_dir: str | Path, executor: str = "process",
              workers: int | None = None, scheduler: str | None = None,
              dask_local: int | None = None, resume: bool = False, overwrite: bool = False,
              traces: bool = False, fmt: str = "parquet", quiet: bool = False,
              flush_rows: int = 50, flush_s: float = 10.0, dask_batch: int = 4):
    """Run ``sweep`` into ``out_dir``; returns the final episode DataFrame. ``dask_batch``:
    episodes per Dask task.

    The run is complete only when every expected (point, planner, episode) row is there and
    every row was computed by a worker running this process's code and dependency versions.
    A worker that died or ran other code is an infrastructure failure: its episodes get no
    row (never a planner failure), the run ends as ``incomplete`` with an
    :class:`IncompleteRun` error, and ``--resume`` computes them."""
    from tqdm import tqdm

    from mcjax.executors import check_stop, make_executor

    points = sweep.points()
    inputs = input_hashes(sweep, points)
    options = {"traces": bool(traces), "format": fmt}
    out = OutputDir(out_dir, resume=resume, overwrite=overwrite)
    old = out.check()
    _check_resume(old, sweep, inputs, options, out.label)
    expected = _expected(sweep, points)
    total = len(expected)
    mine = worker_fingerprint()
    # workers build the first point's planners while phase 1 starts; the others lazily, on
    # their first task (a sweep of many points need not wait for all of them)
    first = points[0]
    prebuild = [(config_hash(first.config), to_dict(first.config), planner,
                 first.config.scenario.n_svs) for planner in sweep.planners]
    out.open()
    wrote = False
    ex = None
    manifest: dict = {}
    try:
        done = out.done_keys(expected, traces) if resume else set()
        ex = make_executor(executor, workers, scheduler, dask_local, prebuild, dask_batch)
        manifest = {
            "format": FORMAT,
            "sweep": sweep.to_dict(),
            "points": [{"point": p.index, "params": p.params,
                        "config_hash": config_hash(p.config), "config": to_dict(p.config)}
                       for p in points],
            "master_seed": sweep.seed, "executor": executor, "workers": ex.workers,
            "inputs": inputs, "options": options, "worker_fingerprint": mine,
            "started": (old or {}).get("started", _now()),
            "resumed": [*((old or {}).get("resumed") or [])] + ([_now()] if resume else []),
            "status": "running", "counts": {"total": total, "done_before": len(done)},
            **provenance(),
        }
        out.write_manifest(manifest)
        wrote = bool(done)
        meta = {"mcjax.provenance": json.dumps(
            {k: manifest[k] for k in ("sweep", "master_seed", "inputs", "mcjax", "git_commit",
                                      "python", "jax", "casadi", "numpy", "host")},
            default=str)}
        params_of = {p.index: p.params for p in points}
        buf: list[dict] = []
        tbuf: list = []
        infra: list[str] = []  # episodes that got no row: why
        last_flush = time.monotonic()
        failures = 0
        remaining = {p.index: sum((p.index, pl, e) not in done for pl in sweep.planners
                                  for e in range(sweep.episodes)) for p in points}
        bar = tqdm(total=total, initial=len(done), disable=quiet, unit="ep",
                   dynamic_ncols=True, desc=sweep.name)

        def flush() -> None:
            nonlocal last_flush, wrote
            if buf or tbuf:
                out.write_rows(buf, meta, tbuf)
                wrote = True
            buf.clear()
            tbuf.clear()
            last_flush = time.monotonic()

        def on_result(res: dict) -> None:
            nonlocal failures
            check_stop()
            task = res.get("task") or res["row"]
            if res.get("infra") is None and res.get("worker") != mine:
                res = {"task": task, "infra": "a worker running other mcjax code or "
                       f"dependency versions (fingerprint {str(res['worker'])[:12]}…, this "
                       f"process {mine[:12]}…)"}
            if res.get("infra") is not None:
                infra.append(f"{task['planner']} episode {task['episode']} (point "
                             f"{task['point']}): {res['infra']}")
                bar.update(1)
                return
            row = {**params_of[res["row"]["point"]], **res["row"]}
            if str(row.get("error", "")).startswith("metric: "):
                raise UserCodeError(f"{row['error'].splitlines()[0][8:].split(' | ')[0]} "
                                    f"(in {row['planner']} episode {row['episode']})")
            buf.append(row)
            failures += bool(row.get("failed"))
            if res.get("trace") is not None:
                tr = res["trace"]
                tr.insert(0, "episode", row["episode"])
                tr.insert(0, "planner", row["planner"])
                tr.insert(0, "point", row["point"])
                tbuf.append(tr)
            bar.update(1)
            bar.set_postfix(failures=failures, refresh=False)
            remaining[row["point"]] -= 1
            if remaining[row["point"]] == 0 and not quiet:
                params = ", ".join(f"{k}={v}" for k, v in params_of[row["point"]].items())
                bar.write(f"point {row['point']}{f' ({params})' if params else ''}: done")
            if len(buf) >= flush_rows or time.monotonic() - last_flush > flush_s:
                flush()

        t0 = time.perf_counter()
        try:
            ex.run(_tasks(sweep, points, done, traces, None), on_result)
        finally:
            flush()
            bar.close()
        wall = time.perf_counter() - t0
        df = out.compact(meta, expected)
        if fmt == "csv":
            out.write_csv(df)
        got = row_keys(df) if len(df) else set()
        missing = expected - got
        counts = {"total": total, "done_before": len(done), "rows": int(len(df)),
                  "failed": int(df["failed"].sum()) if len(df) else 0,
                  "missing": len(missing)}
        if missing:
            manifest.update({"status": "incomplete", "stopped": _now(), "counts": counts,
                             "infrastructure_failures": infra[:200]})
            out.write_manifest(manifest)
            why = infra[0] if infra else "rows missing after the run"
            then = ("the old output is left as it was; run the --overwrite again"
                    if out.work != out.root else "nothing was kept; run it again"
                    if not wrote else "`mcjax run ... --resume` computes them")
            raise IncompleteRun(f"--out {out.label}: {len(missing)} of {total} episodes have "
                                f"no row ({why}{'; ...' if len(infra) > 1 else ''}); they are "
                                f"not counted as planner failures; {then}")
        manifest.update({"status": "complete", "finished": _now(), "wall_s": round(wall, 2),
                         "counts": counts})
        out.write_manifest(manifest)
        out.finish()
        return df
    except BaseException as e:
        if ex is not None:
            with contextlib.suppress(Exception):
                ex.close(kill=True)
            ex = None
        err = e
        if isinstance(e, OSError):  # a full disk, a vanished folder: one line, what to do
            then = ("the old output is left as it was" if out.work != out.root else
                    "rows written so far are kept; fix it and `mcjax run ... --resume` "
                    "continues" if wrote else "nothing was kept")
            err = OutputError(f"--out {out.label}: {e.strerror or e} while writing "
                              f"({getattr(e, 'filename', None) or 'the output'}); {then}")
        try:
            if out.work != out.root or not wrote:  # an overwrite, or nothing written yet
                out.abort(wrote)
            elif not isinstance(e, IncompleteRun):  # its manifest says so already
                m = out.read_manifest() or manifest
                m.update({"status": "interrupted", "error": f"{type(e).__name__}: {e}"[:300],
                          "stopped": _now()})
                out.write_manifest(m)
        except (OSError, OutputError) as e2:  # e.g. the disk still full: the first error wins
            log.warning("--out %s: could not record the run's status (%s)", out.label, e2)
        if err is not e:
            raise err from None
        raise
    finally:
        if ex is not None:
            ex.close()
        out.close()
