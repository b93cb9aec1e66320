"""mcjax: Monte-Carlo evaluation of uncertainty-aware forced-merging planners.

The Python API, for notebooks and scripts (the command line does the same)::

    import mcjax

    df = mcjax.run("sweeps/demo.toml", "results/demo", overwrite=True, workers=2)
    df = mcjax.run({"planners": ["dmpc"], "episodes": 20,
                    "grid": {"scenario.sv_x0_m": [[800.0, 770.0], [810.0, 770.0]]}},
                   "results/mine")
    res, rows = mcjax.estimate("sweeps/dmpc_collisions.toml", "results/est",
                               event='failure_cause == "collision_sv"', budget=2000)
    df = mcjax.load("results/demo")                  # the episode rows of a finished run
    tr = mcjax.load_traces("results/demo", planner="dmpc", episodes=[0, 1])  # with traces
    man = mcjax.manifest("results/demo")             # its provenance

An SV model registered in the calling process (a notebook cell, a ``main()``) is used as
it is on every executor: the traffic runs in this process, and workers rebuild the resolved
config without consulting any registry. Planners and metrics run in the workers, so on the
process pool and on Dask they come from an importable module: the sweep's ``modules``,
``metrics = ["module:function"]`` or an installed package's entry point (``executor =
"serial"`` runs everything in this process). Importing mcjax does not import JAX
(process-pool workers never need it) and changes no process-wide setting.
"""

from __future__ import annotations

import threading

__version__ = "0.1.0"
__all__ = ["run", "estimate", "load", "load_traces", "load_sweep", "manifest"]

# one run at a time in a process: CasADi's solvers and the serial executor's caches are not
# thread-safe (two threads running at once crashed the process); a second call waits
_ONE_RUN = threading.RLock()


def run(sweep, out_dir, *, episodes: int | None = None, overrides: dict | None = None,
        executor: str = "process", workers: int | None = None, scheduler: str | None = None,
        dask_local: int | None = None, dask_batch: int = 4, resume: bool = False,
        overwrite: bool = False, traces: bool = False, fmt: str = "parquet",
        quiet: bool = True):
    """Run a sweep into ``out_dir`` and return its episode rows as a DataFrame.

    ``sweep``: a sweep file's path, the data of one (a dict, as in a sweep file) or a
    :class:`mcjax.sweep.Sweep`; ``episodes`` and dotted ``overrides`` apply on top (like
    ``--episodes`` and ``--set``). The options are those of ``mcjax run``; errors are
    :class:`mcjax.config.ConfigError` (bad input) or :class:`mcjax.io.OutputError`. Calls
    from several threads run one after the other."""
    from pathlib import Path

    from mcjax.config import apply_overrides
    from mcjax.study import run_study
    from mcjax.sweep import Sweep, from_data
    from mcjax.sweep import load_sweep as _load_sweep

    with _ONE_RUN:
        if isinstance(sweep, (str, Path)):
            sw = _load_sweep(sweep, episodes, overrides)
        elif isinstance(sweep, dict):
            raw = dict(sweep)
            if episodes is not None:
                raw["episodes"] = episodes
            if overrides:
                raw["base"] = apply_overrides(raw.get("base", {}), overrides)
            sw = from_data(raw, raw.get("name", "sweep"))
        elif isinstance(sweep, Sweep):
            if episodes is not None or overrides:
                raise TypeError("run: episodes/overrides apply to a sweep file or its data, "
                                "not to a Sweep object")
            sw = sweep
        else:
            raise TypeError(f"run: sweep must be a path, a dict or a Sweep, not "
                            f"{type(sweep).__name__}")
        return run_study(sw, out_dir, executor=executor, workers=workers, scheduler=scheduler,
                         dask_local=dask_local, dask_batch=dask_batch, resume=resume,
                         overwrite=overwrite, traces=traces, fmt=fmt, quiet=quiet)


def estimate(sweep, out_dir, *, event: str | None = None, overrides: dict | None = None,
             executor: str = "process", workers: int | None = None,
             scheduler: str | None = None, dask_local: int | None = None, dask_batch: int = 4,
             resume: bool = False, overwrite: bool = False, quiet: bool = True,
             progress: bool = False, **options):
    """Estimate the probability of a rare ``event`` for every point and planner of a sweep
    into ``out_dir`` (``mcjax estimate``): returns ``(results, rows)``, one dict per (point,
    planner) with the keys of ``mcjax estimate --json`` (p_hat, ci_low, ci_high, method,
    rel_error, reached, trusted, warnings, ...; a non-finite number is None) and the
    output's episode rows as a DataFrame.

    ``sweep``: a sweep file's path, the data of one (a dict) or a :class:`mcjax.sweep.Sweep`;
    ``options``: the estimate's options (``budget``, ``method``, ``rel_error``, ``score``,
    ``threshold``, ... as the flags, on top of the sweep's ``[estimate]`` table), checked as
    the command line checks them: a bad one is a :class:`mcjax.config.ConfigError` of one
    line naming it, raised before anything is written."""
    import math
    from pathlib import Path

    from mcjax.estimation import EstimateError, EstimateOptions, options_from, run_estimate
    from mcjax.estimation import summaries as _summaries
    from mcjax.io import load as _load
    from mcjax.sweep import Sweep, from_data
    from mcjax.sweep import load_sweep as _load_sweep

    known = {f for f in EstimateOptions.__dataclass_fields__} - {"event"}
    for k in options:
        if k not in known:
            raise EstimateError(f"estimate.{k}: unknown option (known: "
                                f"{', '.join(sorted(known))})")
    if isinstance(sweep, (str, Path)):
        sw = _load_sweep(sweep, None, overrides)
    elif isinstance(sweep, dict):
        from mcjax.config import apply_overrides

        raw = dict(sweep)
        if overrides:
            raw["base"] = apply_overrides(raw.get("base", {}), overrides)
        sw = from_data(raw, raw.get("name", "sweep"))
    elif isinstance(sweep, Sweep):
        if overrides:
            raise TypeError("estimate: overrides apply to a sweep file or its data, not to a "
                            "Sweep object")
        sw = sweep
    else:
        raise TypeError(f"estimate: sweep must be a path, a dict or a Sweep, not "
                        f"{type(sweep).__name__}")
    opts = options_from(sw.estimate, {"event": event, **options})
    results = run_estimate(sw, out_dir, opts, executor=executor, workers=workers,
                           scheduler=scheduler, dask_local=dask_local, dask_batch=dask_batch,
                           resume=resume, overwrite=overwrite, quiet=quiet, progress=progress)
    clean = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
              for k, v in obj.items()} for obj in _summaries(results)]
    return clean, _load(out_dir)


def load(out_dir):
    """A study's episode rows (one per point, planner, episode) as a DataFrame, every part
    verified against its checksum."""
    from mcjax.io import load as _load

    return _load(out_dir)


def load_traces(out_dir, planner=None, episodes=None, points=None, columns=None):
    """A study's per-step traces (``--traces``), one row per (point, planner, episode, k),
    filtered by planner / episodes / points (pushed down to pyarrow)."""
    from mcjax.io import load_traces as _load_traces

    return _load_traces(out_dir, planner, episodes, points, columns)


def load_sweep(path, episodes=None, overrides=None):
    """A sweep file, validated (every point's config built, its plugins resolved)."""
    from mcjax.sweep import load_sweep as _load_sweep

    return _load_sweep(path, episodes, overrides)


def manifest(out_dir) -> dict:
    """A run's manifest (provenance, status, counts); an OutputError if there is none."""
    from mcjax.io import OutputError, read_manifest

    m = read_manifest(out_dir)
    if m is None:
        raise OutputError(f"{str(out_dir)!r}: no manifest.json (not an mcjax output)")
    return m
