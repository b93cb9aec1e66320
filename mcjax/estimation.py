"""``mcjax estimate``: the probability of a rare failure event with closed-loop episodes
(docs/design.md §6).

For each sweep point and planner:

1. **Adaptation**: cross-entropy (improved CE by default, :mod:`mcjax.rare.ce`) fits a
   defensive mean-shift mixture of the episode's standard inputs z (u = Phi(z), the SVs'
   per-step samples, :func:`mcjax.traffic.phase.input_layout`) so that the *score* (a row's
   column with a threshold, e.g. ``min_d_sv0 <= 0.5``) is reached often; the shifts live in
   a time-block basis per SV (``block_steps``).
2. **Estimation**: a fresh batch from the frozen proposal, the same draws for every planner
   of the point (common random numbers: the proposal mixes every planner's shifts), each
   episode weighted by w = p(z)/q(z) <= 1/alpha; the *event* (any boolean expression of the
   row, :mod:`mcjax.rare.event`) gives the estimate p_hat = mean(w 1_event), its 95 %
   interval and diagnostics (:func:`mcjax.rare.estimate.run_until`: until the relative
   half-width or the budget is reached).

Every closed-loop episode, adaptation included, runs on the study's executors (serial,
process pool, Dask) and is a row of ``episodes/`` with its ``stage`` ("adapt" or
"estimate"), ``level`` (the adaptation level, or the estimation batch), ``log_weight``
(log p/q of its inputs under the proposal they were drawn from) and ``z_sha`` (a digest of
its inputs). Every draw is a deterministic function of the seed and the rows before it, so
``--resume`` replays the adaptation from the stored rows (checking each row's inputs by
digest) and computes only the episodes that have no row yet. The manifest (``kind =
"estimate"``) records the options, every level's proposal and the estimates.
"""

from __future__ import annotations

import ast
import contextlib
import functools
import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mcjax.config import ConfigError, config_hash, to_dict
from mcjax.contracts import Task, TaskResult, WorkerSetup
from mcjax.io import OutputDir, OutputError, worker_fingerprint
from mcjax.planners import get_spec
from mcjax.study import (
    IncompleteRun,
    UserCodeError,
    _check_resume,
    _now,
    failed_run,
    input_hashes,
    policies_of,
    row_meta,
    run_manifest,
    task_traffic,
)
from mcjax.sweep import Sweep

__all__ = ["EstimateOptions", "options_from", "run_estimate", "EstimateError",
           "ESTIMATE_BASE", "summaries", "estimate_rows", "plain_mc_episodes"]

# estimation episodes are numbered ESTIMATE_BASE + draw: the same draw has the same number
# (and inputs) for every planner of a point, adaptation episodes count from 0 per planner
ESTIMATE_BASE = 1_000_000_000
# the adaptations of importance sampling: design points of a local linear fit
# (mcjax.rare.design), improved and plain cross-entropy (mcjax.rare.ce), cross-entropy of the
# axis mixture (mcjax.rare.axes), subset simulation's levels (subset-is); and subset
# simulation (mcjax.rare.subset), which needs no proposal and no weights
# and adaptive multilevel splitting along the episode's time (mcjax.rare.splitting)
METHODS = ("auto", "splitting", "design", "ice", "ce", "axes", "subset-is", "subset")
# subset simulation's level probability: per_level / 10 chains of 10 states per level
SUBSET_P0 = 0.1
# subset simulation's diagnostics: below this MCMC acceptance the chains barely move and the
# c.o.v. formula understates the error; below this many distinct failure episodes the last
# level's fraction rests on too few independent failures
SUBSET_MIN_ACCEPT = 0.1
SUBSET_MIN_FAILURES = 20
# from this many independent replicates on, subset simulation's interval is their spread
# (Student's t); below, Au & Beck's per-run c.o.v., which understates the error
SUBSET_MIN_REPLICATES = 4
# what the known-answer ladder (docs/rare_events.md §1) shows subset simulation's interval
# at: 4 replicates of 250 episodes a level, p down to 1e-5 (below, its coverage fell short);
# an interval outside it carries a "coverage not validated" warning (docs/design.md §6.6)
SUBSET_VALIDATED_PER_LEVEL = 250
SUBSET_VALIDATED_P = 1e-5
NOT_VALIDATED = "coverage not validated: "
_Z95 = 1.959963984540054
# the start of the warning that the score was undefined in every episode
UNDEFINED_SCORE = "the score "


class EstimateError(ConfigError):
    """A bad ``mcjax estimate`` option (one line naming it)."""


@dataclass(frozen=True, kw_only=True)
class EstimateOptions:
    """The options of an estimate (``mcjax estimate`` flags, or the sweep's ``[estimate]``).

    event: the failure event, a boolean expression over a row's columns;
    score, threshold, direction: the continuous score that guides the adaptation (a column;
        "below": failure-like when score <= threshold, "above": >=); inferred from an event
        that is one comparison of a column with a number;
    rel_error: stop at this relative half-width of the 95 % interval;
    budget: closed-loop episodes per (point, planner), adaptation included;
    per_level: episodes per adaptation level; batch: episodes per estimation batch;
    alpha: defensive weight of the nominal law (every weight <= 1/alpha);
    block_steps: steps per time block of the shift basis; method: "auto" (the default: a
        plain pilot of ``batch`` episodes decides between plain MC and splitting,
        :func:`auto_choice`; the choice and its reason are in the result), "splitting"
        (adaptive multilevel splitting along the episode's time), "design" (design points
        of a local linear fit: few levels where a closed-loop score depends weakly on many
        inputs), "ice" (improved CE), "ce" (plain CE), "axes" (CE of a mixture with one
        component per basis column and sign: failures where any one of several inputs is
        extreme), "subset-is" (subset simulation's levels, then a mean
        shift to their failures), or "subset"
        (subset simulation: no proposal and no weights, levels of ``per_level`` episodes by
        MCMC in the inputs, independent replicates until ``rel_error`` or the budget; robust
        where the failure domain is no shifted half-space, docs/design.md §6.6);
    max_levels: adaptation levels at most (and at most half the budget's episodes); with
        "subset", its levels at most (each a factor 10 in probability);
    population, kill, replicates, time_scaled: with "splitting" (adaptive multilevel
        splitting along the episode's time, docs/design.md §6.7): its population N, the
        least share of it each iteration kills, the independent replicates that share the
        budget and give the interval, and whether the score is first scaled by how much it
        still rises from each step on (a pilot of N episodes shows it).
    """

    event: str
    score: str | None = None
    threshold: float | None = None
    direction: str | None = None
    rel_error: float = 0.2
    budget: int = 20_000
    per_level: int = 500
    batch: int = 500
    alpha: float = 0.1
    block_steps: int = 10
    method: str = "auto"
    max_levels: int = 10
    population: int = 100
    kill: float = 0.1
    replicates: int = 8
    time_scaled: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


_TYPES = {"event": str, "score": str, "threshold": float, "direction": str, "rel_error": float,
          "budget": int, "per_level": int, "batch": int, "alpha": float, "block_steps": int,
          "method": str, "max_levels": int, "population": int, "kill": float,
          "replicates": int, "time_scaled": bool}


def _bad(key: str, value: Any, why: str) -> EstimateError:
    return EstimateError(f"estimate.{key} = {value!r}: {why}")


def options_from(table: dict[str, Any], given: dict[str, Any]) -> EstimateOptions:
    """Options from the sweep's ``[estimate]`` table with the command line's ``given`` (None:
    not given) on top; every value checked, one line naming the bad one."""
    known = {f.name for f in fields(EstimateOptions)}
    for k in table:
        if k not in known:
            raise EstimateError(f"estimate.{k}: unknown option (known: {', '.join(sorted(known))})")
    vals = {**table, **{k: v for k, v in given.items() if v is not None}}
    if "event" not in vals:
        raise EstimateError("--event: required (on the command line or as estimate.event in "
                            "the sweep), e.g. --event 'failure_cause == \"collision_sv\"'")
    for k, v in vals.items():
        t = _TYPES[k]
        if t is float and isinstance(v, int) and not isinstance(v, bool):
            vals[k] = v = float(v)
        if t is bool:
            if not isinstance(v, bool):
                raise _bad(k, v, "must be true or false")
            continue
        if not isinstance(v, t) or isinstance(v, bool):
            kind = {float: "a number", int: "an integer"}.get(t, "a string")
            raise _bad(k, v, f"must be {kind}")
    o = EstimateOptions(**vals)
    if o.threshold is not None and not math.isfinite(o.threshold):
        raise _bad("threshold", o.threshold, "must be finite")
    if o.direction is not None and o.direction not in ("above", "below"):
        raise _bad("direction", o.direction, "must be 'above' or 'below'")
    if not 0.0 < o.rel_error < 1.0:
        raise _bad("rel_error", o.rel_error, "must be in (0, 1)")
    if not 0.0 < o.alpha < 1.0:
        raise _bad("alpha", o.alpha, "must be in (0, 1)")
    if o.per_level < 50:
        raise _bad("per_level", o.per_level, "must be >= 50 (10 % of it are the elite)")
    if o.method in ("subset", "subset-is") and o.per_level % round(1 / SUBSET_P0):
        raise _bad("per_level", o.per_level, f"must be a multiple of 10 with method "
                   f"{o.method} (per_level / 10 chains of 10 states)")
    if o.batch < 50:
        raise _bad("batch", o.batch, "must be >= 50")
    if o.method == "auto" and o.budget < o.batch:
        raise _bad("budget", o.budget, f"must be >= batch = {o.batch} with method auto (its "
                   "plain pilot)")
    if o.method not in ("auto", "splitting") and o.budget < o.per_level + o.batch:
        raise _bad("budget", o.budget, f"must be >= per_level + batch = {o.per_level + o.batch}")
    least = 2 * o.per_level - round(o.per_level * SUBSET_P0) + o.batch
    if o.method == "subset-is" and o.budget < least:
        raise _bad("budget", o.budget, f"must be >= {least} with method {o.method} (one "
                   "batch, and subset simulation's first level and one MCMC level)")
    if o.block_steps < 1:
        raise _bad("block_steps", o.block_steps, "must be >= 1")
    if o.method not in METHODS:
        raise _bad("method", o.method, f"must be one of {', '.join(METHODS)}")
    if o.max_levels < 1:
        raise _bad("max_levels", o.max_levels, "must be >= 1")
    if o.population < 2:
        raise _bad("population", o.population, "must be >= 2")
    if not 0.0 < o.kill < 1.0 or not 1 <= round(o.kill * o.population) <= o.population - 1:
        raise _bad("kill", o.kill, f"must be in (0, 1) and kill between 1 and population - 1 "
                   f"of population = {o.population}")
    if o.replicates < 1:
        raise _bad("replicates", o.replicates, "must be >= 1")
    first = o.population * (o.replicates + o.time_scaled)
    if o.method == "splitting" and o.budget < first:
        raise _bad("budget", o.budget, f"must be >= {first} with method splitting (every "
                   "replicate's first draws" + (", and the pilot's" if o.time_scaled else "")
                   + ")")
    return o


def _kind(v: Any) -> str:
    """An expression kind (mcjax.rare.event) of a row value."""
    from mcjax.rare.event import ANY, BOOL, NUM, STR

    if isinstance(v, (bool, np.bool_)):
        return BOOL
    if isinstance(v, (int, float, np.integer, np.floating)):
        return NUM
    return STR if isinstance(v, str) else ANY


@functools.cache
def _builtin_kinds() -> dict[str, str]:
    """The kind of every built-in metric's column, from the built-ins run on the synthetic
    episode of one SV and one step that also gives their column names (mcjax.metrics), so
    the kinds cannot drift from the code: {column or per-SV stem: kind}."""
    from mcjax.config import Config
    from mcjax.metrics import _REGISTRY, BUILTIN, EpisodeLog

    cfg = Config()
    sc = cfg.scenario
    log = EpisodeLog(sc.dt_s, np.tile(np.asarray(sc.ev_init, float), (2, 1)),
                     np.full((2, 1), sc.sv_x0_m[0]), np.full((2, 1), sc.sv_v0_mps[0]),
                     np.full((2, 1), sc.lane_center_m(1)))
    out: dict[str, str] = {}
    for name in BUILTIN:
        value = _REGISTRY[name](log, cfg)
        if isinstance(value, dict):
            out.update({k: _kind(v) for k, v in value.items()})
        elif np.ndim(value) == 1:
            out[name] = _kind(np.asarray(value)[0].item())
        else:
            out[name] = _kind(value)
    return out


def _columns(sweep: Sweep, n_svs: int) -> dict[str, str]:
    """The columns an episode's row has (keys, bookkeeping, swept parameters, metrics), each
    with its kind for the expression checker (mcjax.rare.event): a user metric's is "any"."""
    from mcjax.metrics import BOOKKEEPING_COLUMNS, KEY_COLUMNS, builtin_columns
    from mcjax.rare.event import ANY, BOOL, NUM, STR

    known = {"point": NUM, "planner": STR, "episode": NUM, "failed": BOOL, "error": STR,
             "init_draws": NUM}
    kinds = {c: known.get(c, ANY) for c in (*KEY_COLUMNS, *BOOKKEEPING_COLUMNS)}
    built = _builtin_kinds()
    for c in builtin_columns(n_svs):
        kinds[c] = built.get(c, built.get(c.rsplit("_sv", 1)[0], ANY))
    for pt in sweep.points():
        for k, v in pt.params.items():
            kinds[k] = _kind(v) if kinds.get(k, _kind(v)) == _kind(v) else ANY
    for m in sweep.metric_names:
        kinds[m] = ANY
        kinds.update({f"{m}_sv{s}": ANY for s in range(n_svs)})
    return kinds


def _score(opts: EstimateOptions, event, columns: list[str]):
    from mcjax.rare.event import parse_score, score_of

    inferred = score_of(event)
    if opts.score is None and inferred is None:
        raise EstimateError(f"--score: required, the event {opts.event!r} is not one "
                            "comparison of an expression with a number (give --score EXPR "
                            "--threshold X, e.g. --score 'min(min_d_sv0, min_d_sv1)')")
    text = opts.score or inferred.text
    same = inferred is not None and (opts.score is None or
                                     parse_score(opts.score, columns, 0, "above").text ==
                                     inferred.text)
    thr = opts.threshold if opts.threshold is not None else (inferred.threshold if same else None)
    if thr is None:
        raise EstimateError(f"--threshold: required with --score {text!r}")
    direction = opts.direction or (inferred.direction if same else None)
    if direction is None:
        raise EstimateError(f"--direction: say whether {text} is failure-like above or below "
                            f"{thr} (--direction above|below)")
    return parse_score(text, columns, thr, direction)


def _digest(z: np.ndarray) -> list[str]:
    return [hashlib.sha256(np.ascontiguousarray(r, "<f8").tobytes()).hexdigest()[:16] for r in z]


def _key(seed: int, *path: int):
    import jax

    k = jax.random.PRNGKey(seed)
    for p in path:
        k = jax.random.fold_in(k, p)
    return k


class _Run:
    """What every evaluation of one estimate run shares: the executor, the output, the
    rows already there (a resume), the buffer of new rows."""

    def __init__(self, sweep, out: OutputDir, ex, existing: pd.DataFrame, meta, quiet: bool,
                 progress: _Progress | None = None):
        self.sweep, self.out, self.ex, self.meta, self.quiet = sweep, out, ex, meta, quiet
        self.progress = progress or _Progress(0, False)
        self.mine = worker_fingerprint()
        self.existing: dict[tuple, dict] = {}
        if len(existing):
            for r in existing.to_dict("records"):
                self.existing[(int(r["point"]), str(r["planner"]), int(r["episode"]))] = r
        self.requested: set[tuple] = set()
        self.wrote = bool(len(existing))
        self.new_rows = 0
        self.reused = 0
        self.started = time.monotonic()


    def say(self, line: str, detail: bool = False) -> None:
        """A line on stderr (none with quiet; a per-level ``detail`` line gives way to the
        progress bar, which shows the same)."""
        if not self.quiet and not (detail and self.progress.bar is not None):
            self.progress.write(line)


class _Progress:
    """The progress bar of an estimate on stderr (tqdm): episodes done (computed or read
    from the rows) against the budgets of every point and planner, with an ETA; a
    (point, planner) that ends below its budget takes the rest off the total."""

    def __init__(self, total: int, enabled: bool):
        self.bar = None
        if enabled:
            import sys

            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="episode", file=sys.stderr, dynamic_ncols=True,
                            smoothing=0.05, desc="estimate")

    def update(self, n: int) -> None:
        if self.bar is not None and n:
            self.bar.update(n)

    def shrink(self, n: int) -> None:
        if self.bar is not None and n > 0:
            self.bar.total = max(self.bar.n, self.bar.total - n)
            self.bar.refresh()

    def write(self, line: str) -> None:
        if self.bar is not None:
            import sys

            self.bar.write(line, file=sys.stderr)
        else:
            import click

            click.echo(line, err=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class _ClosedLoop:
    """The ``evaluate(z, log_w)`` callback of one (point, planner, stage): closed-loop
    episodes of the given inputs on the run's executor, their rows written, their scores
    (adaptation) or event indicators (estimation) returned."""

    takes_log_weight = True

    def __init__(self, run: _Run, point, planner: str, stage: str, score, event, dist,
                 first_episode: int):
        self.run, self.pt, self.planner, self.stage = run, point, planner, stage
        self.score, self.event, self.dist = score, event, dist
        self.next_episode = first_episode
        self.calls = 0
        self.evaluated = 0
        self.cfg_key = config_hash(point.config)
        self.cfg_data = to_dict(point.config)
        self.policy = get_spec(planner).occupancy
        self.level: int | None = None  # the row's level, if not the call's number
        self.defined = 0  # episodes whose score was defined (not NaN)
        # splitting along time: the tasks also return the metrics of every prefix, and the
        # call returns each episode's running margin f[n, K] (:func:`running_margin`);
        # ``extra``: per episode of the next call, the columns its row gets (genealogy)
        self.running = stage == "splitting"
        self.steps = point.config.scenario.steps
        self.extra: list[dict] | None = None

    def __call__(self, z: np.ndarray, log_w: np.ndarray | None) -> np.ndarray:
        from mcjax.stop import check_stop
        from mcjax.traffic.phase import traffic_for_inputs

        run, n = self.run, len(z)
        level = self.calls if self.level is None else self.level
        extra = self.extra if self.extra is not None else [{}] * n
        self.extra = None
        self.calls += 1
        eps = range(self.next_episode, self.next_episode + n)
        self.next_episode += n
        self.evaluated += n
        shas = _digest(z)
        # an episode of subset simulation's levels has no importance weight: NaN, never 1
        lw = np.full(n, np.nan) if log_w is None else np.asarray(log_w, np.float64)
        rows: list[dict | None] = [None] * n
        todo = []
        for i, e in enumerate(eps):
            key = (self.pt.index, self.planner, e)
            run.requested.add(key)
            old = run.existing.get(key)
            if old is None:
                todo.append(i)
            elif old.get("z_sha") != shas[i] or old.get("stage") != self.stage or any(
                    old.get(k) != v for k, v in extra[i].items()):
                raise OutputError(
                    f"--resume {run.out.label}: {self.planner} episode {e} (point "
                    f"{self.pt.index}) was computed from other inputs than this run draws "
                    "(the rows and the options or code disagree); use a new --out or "
                    "--overwrite")
            else:
                rows[i] = old
                run.reused += 1
        run.progress.update(n - len(todo))
        infra: list[str] = []
        if todo:
            meta = {"stage": self.stage, "level": level}
            zt = z[todo]
            sv = self.run.sweep
            metrics = tuple(dict.fromkeys([*_builtin(), *sv.metric_names]))
            params = self.pt.params

            def tasks():
                for rows_j, batch in traffic_for_inputs(self.pt.config, zt, [self.policy or
                                                                              "estimated"],
                                                        dist=self.dist, lean=True):
                    check_stop()
                    for j, r in enumerate(rows_j):
                        i = todo[int(r)]
                        yield Task(point=self.pt.index, planner=self.planner, episode=eps[i],
                                   cfg_key=self.cfg_key, cfg=self.cfg_data,
                                   traffic=task_traffic(batch, j, self.policy),
                                   metrics=metrics, user_metrics=sv.metrics, modules=sv.modules,
                                   import_paths=sv.import_paths,
                                   running=self._prefix_metrics(metrics))

            index = {eps[i]: i for i in todo}
            fresh: list[dict] = []

            def on_result(res: TaskResult) -> None:
                check_stop()
                where = f"{res.planner} episode {res.episode} (point {res.point})"
                if res.fatal is not None:
                    raise UserCodeError(f"{res.fatal} ({where})")
                why = res.infra
                if why is None and res.worker != run.mine:
                    why = "a worker running other mcjax code or dependency versions"
                if why is not None:
                    infra.append(f"{where}: {why}")
                    return
                i = index[res.episode]
                row = {**params, **res.row, **meta, "log_weight": float(lw[i]),
                       "z_sha": shas[i]}
                if self.running:
                    row.update(extra[i])
                    row["split_score"] = running_margin(self.score, self.event, row,
                                                        res.running, self.steps).tolist()
                rows[i] = row
                fresh.append(row)
                run.progress.update(1)

            try:
                run.ex.run(tasks(), on_result)
            finally:
                if fresh:
                    run.out.write_rows(fresh, run.meta)
                    run.wrote = True
                    run.new_rows += len(fresh)
        if infra:
            raise IncompleteRun(
                f"--out {run.out.label}: {len(infra)} of {n} episodes of {self.planner}'s "
                f"{self.stage} level {level} have no row ({infra[0]}); they are not counted as "
                "planner failures; `mcjax estimate ... --resume` computes them")
        df = pd.DataFrame(rows)
        run.say(f"  point {self.pt.index} {self.planner} {self.stage} {level}: {n} "
                f"episodes ({len(todo)} run, {n - len(todo)} from the rows)", detail=True)
        if self.stage == "estimate":
            return self.event.evaluate(df).astype(np.float64)
        if self.running:
            s = np.stack([np.asarray(v, np.float64) for v in df["split_score"]])
            self.defined += int(np.isfinite(s[:, -1]).sum())
            return s
        self.defined += int(np.isfinite(self.score.values(df)).sum())
        if self.stage == "subset":
            return subset_margin(self.score, self.event, df)
        thr = self.score.oriented_threshold
        return _defined(self.score.values(df), thr - 1.0, cap=thr - 1.0)

    def _prefix_metrics(self, metrics: tuple[str, ...]) -> tuple[str, ...] | None:
        """With splitting, the metrics whose columns the score and the event read, computed
        on every prefix; None otherwise."""
        if not self.running:
            return None
        from mcjax.metrics import metrics_of_columns

        cols = self.event.names() | {n.id for n in ast.walk(self.score.tree)
                                     if isinstance(n, ast.Name)}
        return metrics_of_columns(sorted(cols), metrics)

    def undefined_warning(self) -> list[str]:
        """One line when the score was undefined (NaN) in every episode this callback ran:
        it then guided nothing (each counted as the least critical, below the threshold)."""
        if self.defined or not self.evaluated:
            return []
        return [f"{UNDEFINED_SCORE}{self.score.text} is undefined (NaN) in every episode "
                f"({self.evaluated} of the {self.stage} stage), so nothing guided the "
                "adaptation: give a --score (with --threshold) defined in every episode, or "
                "more scenario.steps if it needs the SVs beside the EV"]


def _defined(s: np.ndarray, fallback: float, cap: float = math.inf) -> np.ndarray:
    """Scores with the undefined ones (NaN, e.g. a gap to an SV never beside the EV) set to
    the least critical value of the batch, at most ``cap``: below its smallest finite score
    by its range plus 1; ``fallback`` when none is finite. Callers pass a ``cap`` and a
    ``fallback`` below the threshold: an undefined score never counts as past it."""
    bad = ~np.isfinite(s)
    if not bad.any():
        return s
    fin = s[~bad]
    low = (fin.min() - (fin.max() - fin.min()) - 1.0) if len(fin) else fallback
    return np.where(bad, min(low, cap), s)


def subset_margin(score, event, df: pd.DataFrame) -> np.ndarray:
    """Subset simulation's level function of rows: the oriented score, made consistent with
    the event, so that ``margin >= threshold`` is exactly the event. Event rows sit at or
    above the threshold, other rows strictly below it; an undefined score (NaN) counts as
    the least critical value seen. The levels below the threshold follow the score, the
    last level counts the event itself."""
    thr = score.oriented_threshold
    s = _defined(score.values(df), thr - 1.0, cap=thr - 1.0)
    ev = np.asarray(event.evaluate(df), bool)
    return np.where(ev, np.maximum(s, thr), np.minimum(s, np.nextafter(thr, -np.inf)))


class _SubsetLevels:
    """Subset simulation's ``evaluate``: the closed-loop callback with each row's level set
    (0: the plain draws, then one level per ``1/p0 - 1`` MCMC steps of all chains), counting
    the failure episodes it ran (an accepted state is the episode that produced it, so
    every evaluated candidate is one episode)."""

    takes_log_weight = False

    def __init__(self, ev: _ClosedLoop, threshold: float):
        self.ev, self.ns, self.thr = ev, round(1 / SUBSET_P0), threshold
        self.calls = 0
        self.failures = 0

    def __call__(self, z: np.ndarray) -> np.ndarray:
        c = self.calls
        self.calls += 1
        self.ev.level = 0 if c == 0 else 1 + (c - 1) // (self.ns - 1)
        m = self.ev(z, None)
        self.failures += int(np.sum(m >= self.thr))
        return m


def adaptation_levels(opts: EstimateOptions) -> int:
    """The adaptation's level cap of an importance-sampling estimate: at most half the
    budget adapts (the estimate needs fresh episodes), and at least one estimation batch
    is left, so that adaptation and estimation together never pass the budget (it is a hard
    cap); ``options_from`` checked that one level and one batch fit."""
    room = min(opts.budget // 2, opts.budget - opts.batch)
    if opts.method == "subset-is":  # MCMC levels of per_level * (1 - p0) episodes each
        return max(1, min(opts.max_levels, _mcmc_levels(room, opts.per_level)))
    return max(1, min(opts.max_levels, room // opts.per_level))


def estimation_budget(opts: EstimateOptions, adapted: int) -> int:
    """The episodes the estimation of one planner may use: the budget less the ``adapted``
    episodes its adaptation spent (at least one batch: :func:`adaptation_levels`)."""
    return opts.budget - adapted


def _mcmc_levels(episodes: int, n: int) -> int:
    """Subset simulation's MCMC levels that fit in ``episodes``: n plain draws, then n (1 -
    p0) a level."""
    return (episodes - n) // (n - round(n * SUBSET_P0))


def _vs_plain_mc(p: float, rel: float, episodes: int) -> dict[str, float | None]:
    """A result's plain-MC comparison: the episodes plain MC would need for the same
    relative half-width, and how many times the episodes used (None when unbounded)."""
    mc = plain_mc_episodes(p, rel)
    if not math.isfinite(mc):
        return {"plain_mc_episodes": None, "episode_ratio_vs_mc": None}
    return {"plain_mc_episodes": mc, "episode_ratio_vs_mc": mc / episodes}


def subset_key(seed: int, point: int, replicate: int):
    """The key of a subset-simulation replicate: the same for every planner of a point, so
    they start from the same plain draws and MCMC noise (common random numbers)."""
    return _key(seed, point, 2_000_003, replicate)


def _budget_ended(reached: bool, cap: int, max_levels: int) -> bool:
    """A subset replicate ended below the threshold by a level cap the budget set (below the
    configured max_levels), not by max_levels itself."""
    return not reached and cap < max_levels


def combine_subset(runs: list[dict], failures: int, episodes: int) -> dict[str, Any]:
    """The estimate of independent subset-simulation replicates (``SubsetResult.to_dict``
    each): their mean p, a log-normal 95 % interval, and the keys of an importance-sampling
    estimate (ESS: the last levels' failures over their chain factors 1 + g; no weights, so
    no largest share and no k-hat).

    A replicate the budget ended below the threshold (``budget_cut``: its level cap came from
    the budget left, fixed before it ran) stays in the mean: its p, the product of its level
    probabilities and the event's share of its last population, estimates P(F) as well as
    any replicate's, only with more noise, which the replicates' spread carries. Its "stopped
    below the threshold" warning is therefore no reason to distrust the estimate; it is a
    note (``budget_ended`` lists such replicates). Leaving it out instead would drop a
    replicate for its outcome and bias p upwards.

    The interval's c.o.v.: with at least SUBSET_MIN_REPLICATES replicates, their spread
    sd(p_r) / (sqrt(R) p) with Student's t quantile (R - 1 degrees of freedom), which holds
    whatever the chains' and levels' correlation; with fewer, Au & Beck's sqrt(sum cov_r^2)
    / R, which takes chains and levels as independent and so understates the error (a
    warning says so)."""
    from scipy.stats import t as student

    from mcjax.rare.subset import STOPPED_BELOW

    ended = [i for i, x in enumerate(runs) if x.get("budget_cut")]
    r = len(runs)
    ps = np.array([_f(x["p"]) for x in runs])
    covs = np.array([_f(x["cov"]) for x in runs])
    p = float(ps.mean()) if r else 0.0
    warns: list[str] = []
    if r == 0:
        cov, q = math.inf, _Z95
        warns.append("no subset-simulation replicate fits in the budget: no estimate (raise "
                     "the budget)")
    elif r >= SUBSET_MIN_REPLICATES:
        cov = float(ps.std(ddof=1) / (math.sqrt(r) * p)) if p > 0 else math.inf
        q = float(student.ppf(0.975, r - 1))
    else:
        cov = float(np.sqrt(np.sum(covs ** 2)) / r) if np.all(np.isfinite(covs)) else math.inf
        q = _Z95
        dear = max(int(x.get("n_evaluated", 0)) for x in runs)
        warns.append(f"{NOT_VALIDATED}{r} replicate{'s' if r > 1 else ''} (< "
                     f"{SUBSET_MIN_REPLICATES}): the interval is Au & Beck's, which takes "
                     "chains and levels as independent and understates the error "
                     f"(docs/rare_events.md §1); raise --budget to about "
                     f"{SUBSET_MIN_REPLICATES * dear} for {SUBSET_MIN_REPLICATES} replicates")
    if p > 0 and math.isfinite(cov):
        sl = math.sqrt(math.log1p(cov * cov))
        lo, hi = min(p * math.exp(-q * sl), 1.0), min(p * math.exp(q * sl), 1.0)
    else:  # a probability's interval never leaves [0, 1]
        lo, hi = 0.0, 1.0
    var = (cov * p) ** 2
    gain = p * (1 - p) / (var * episodes) if var > 0 and episodes else math.nan
    ess = 0.0
    for x in runs:
        last = x["levels"][-1]
        ess += _f(x["n_per_level"]) * _f(last["p_level"]) / (1.0 + _f(last["chain_factor"]))
    for i, x in enumerate(runs):
        pre = f"replicate {i}: " if r > 1 else ""
        warns += [pre + w for w in x["warnings"]
                  if not (i in ended and w.startswith(STOPPED_BELOW))]
        for lv in x["levels"][1:]:
            a = _f(lv["accept"])
            if math.isfinite(a) and a < SUBSET_MIN_ACCEPT:
                warns.append(f"{pre}level {lv['level']}: MCMC acceptance {a:.2f} < "
                             f"{SUBSET_MIN_ACCEPT}: the chains barely move, the interval "
                             "understates the error")
    if failures < SUBSET_MIN_FAILURES:
        warns.append(f"only {failures} failure episodes (< {SUBSET_MIN_FAILURES}): the last "
                     "level's fraction rests on too few; raise --budget")
    warns += _subset_unvalidated(runs, p)
    rel = (hi - lo) / (2 * p) if p > 0 and math.isfinite(cov) else math.inf
    return {"p": p, "lo": lo, "hi": hi, "rel_half_width": rel, "cov": cov, "n": episodes,
            "n_spent": episodes, "failures": failures, "ess": ess, "max_share": None,
            "k_hat": None, "gain": gain, "replicates": r, "budget_ended": ended,
            "warnings": warns}


def _subset_unvalidated(runs: list[dict], p: float) -> list[str]:
    """One line for each way a subset-simulation interval leaves what the known-answer
    ladder has shown (docs/design.md §6.6): more replicates than the ladder's (their count
    chosen by stopping on their own spread), fewer episodes a level, or a p below the
    ladder's rarest case at which coverage held."""
    r = len(runs)
    out = []
    if r > SUBSET_MIN_REPLICATES:
        out.append(f"{NOT_VALIDATED}{r} replicates, their count chosen by stopping on their "
                   f"own spread (the ladder runs {SUBSET_MIN_REPLICATES}); compare with "
                   "another --method")
    small = min((int(x["n_per_level"]) for x in runs), default=SUBSET_VALIDATED_PER_LEVEL)
    if small < SUBSET_VALIDATED_PER_LEVEL:
        out.append(f"{NOT_VALIDATED}{small} episodes a level (the ladder shows "
                   f"{SUBSET_VALIDATED_PER_LEVEL}; fewer bias p upwards); raise --per-level to "
                   f"{SUBSET_VALIDATED_PER_LEVEL}")
    if r and 0 < p < SUBSET_VALIDATED_P:
        out.append(f"{NOT_VALIDATED}p = {p:.3g} is below {SUBSET_VALIDATED_P:g}, the rarest "
                   "case at which the ladder's coverage held (rarer, it measured a bias); "
                   "compare with another --method")
    return out


def subset_next_levels(left: int, runs: list[dict], n: int, max_levels: int) -> int:
    """The level cap of the next subset-simulation replicate with ``left`` episodes of the
    budget (0: none starts): the MCMC levels that fit (n plain draws, then n (1 - p0) a
    level), and none unless the budget holds the dearest replicate so far, so a replicate
    is never cut short only because it came later."""
    levels = min(max_levels, _mcmc_levels(left, n))
    if levels < 1 or (runs and left < max(int(x["n_evaluated"]) for x in runs)):
        return 0
    return levels


def subset_done(replicates: int, rel_half_width: float, rel_error: float) -> bool:
    """Subset simulation's replicates stop at SUBSET_MIN_REPLICATES or more (the interval
    is then their spread's) once the relative half-width is at most ``rel_error``."""
    return replicates >= SUBSET_MIN_REPLICATES and rel_half_width <= rel_error


def _subset_one(run: _Run, pt, planner: str, score, event, dist, d: int,
                opts: EstimateOptions, seed: int) -> dict:
    """Subset simulation of one (point, planner): replicates until the relative half-width
    reaches ``rel_error`` or the next one would pass the budget."""
    from mcjax.rare.subset import SubsetConfig, subset_simulation

    n = opts.per_level
    ev = _ClosedLoop(run, pt, planner, "subset", score, event, dist, 0)
    counter = _SubsetLevels(ev, score.oriented_threshold)
    runs: list[dict] = []
    e: dict[str, Any] = {}
    for rep in range(10_000):
        levels = subset_next_levels(opts.budget - ev.evaluated, runs, n, opts.max_levels)
        if levels < 1:
            break
        means: list[list[float]] = []
        counter.calls = 0  # the rows' levels count from 0 in every replicate

        def on_level(lev, z, _m, means=means):
            means.append([round(float(v), 5) for v in np.mean(z, axis=0)])

        res = subset_simulation(subset_key(seed, pt.index, rep), counter, d,
                                score.oriented_threshold,
                                SubsetConfig(n_per_level=n, p0=SUBSET_P0, max_levels=levels),
                                on_level=on_level)
        runs.append({**res.to_dict(), "n_per_level": n, "max_levels": levels,
                     "level_means": means,
                     "budget_cut": _budget_ended(res.reached, levels, opts.max_levels)})
        e = combine_subset(runs, counter.failures, ev.evaluated)
        run.say(f"  point {pt.index} {planner} subset replicate {rep}: p = {res.p:.3g} "
                f"in {len(res.levels)} levels; combined ±{100 * e['rel_half_width']:.0f} %",
                detail=True)
        if subset_done(len(runs), e["rel_half_width"], opts.rel_error):
            break
    run.progress.shrink(opts.budget - ev.evaluated)
    return {"point": pt.index, "params": pt.params, "planner": planner, "method": "subset",
            "reached": bool(e) and subset_done(len(runs), e["rel_half_width"], opts.rel_error),
            "event": opts.event, "score": score.to_dict(), "estimate": e, "subset": runs,
            "proposal": None, "episodes": ev.evaluated, "adaptation_episodes": 0,
            "adaptation_levels": max(len(x["levels"]) for x in runs) if runs else 0,
            "ce_warnings": ev.undefined_warning(),
            **_vs_plain_mc(e["p"], e["rel_half_width"], ev.evaluated)}


def running_margin(score, event, row: dict, prefixes: list[dict] | None, steps: int
                   ) -> np.ndarray:
    """An episode's running margin f[K] for splitting along time (docs/design.md §6.7):
    entry k the oriented score of the episode up to state k + 1 (the metrics of that prefix,
    :func:`mcjax.metrics.prefix_metrics`, in the row's other columns), kept below the
    threshold; the last entry the whole row's, at or above the threshold exactly when the
    row is in the event (as :func:`subset_margin`). So max_k margin >= threshold is the
    event, and entry k depends on the inputs of steps 0..k only. A failed episode (no
    prefixes) has NaN before its last entry (never past any level)."""
    thr = score.oriented_threshold
    out = np.full(steps, np.nan)
    if prefixes:
        df = pd.DataFrame([{**row, **m} for m in prefixes[:steps - 1]])
        if len(df):
            out[:len(df)] = below_threshold(score.values(df), thr)
    whole = pd.DataFrame([row])
    s = float(score.values(whole)[0])
    ev = bool(event.evaluate(whole)[0])
    out[-1] = (thr if math.isnan(s) else max(s, thr)) if ev else below_threshold(s, thr)
    return out


def below_threshold(x, thr: float):
    """x kept below thr, order kept: x itself up to thr - delta, then thr - delta / (1 +
    (x - thr + delta) / delta), strictly increasing and below thr for every finite x
    (delta = 1e-3 max(1, |thr|)). A score past its threshold before the event is decided
    (e.g. an anticipated gap below the margin) still ranks the episodes among themselves,
    and only the event reaches the threshold."""
    delta = 1e-3 * max(1.0, abs(thr))
    x = np.asarray(x, np.float64)
    x0 = thr - delta
    over = np.maximum(x - x0, 0.0)
    return np.where(x > x0, thr - delta / (1.0 + over / delta), x)


def split_to_flat(z3: np.ndarray, sv_inputs: int) -> np.ndarray:
    """An episode's inputs as splitting sees them, z3 f[n, K, d_k] (row k: the SVs' inputs
    of step k, then, in row 0 only, the initial-state inputs; the rest of the later rows is
    unused), as the traffic phase reads them, z f[n, d] (:func:`flat_to_split`)."""
    n, k, _ = z3.shape
    return np.concatenate([z3[:, :, :sv_inputs].reshape(n, k * sv_inputs),
                           z3[:, 0, sv_inputs:]], axis=1)


def split_shape(lay) -> tuple[int, int, int]:
    """(K, d_k, SV inputs a step) of an input layout: d_k = SVs + the initial inputs."""
    sv = lay.n_svs
    return lay.steps, sv + (lay.d - lay.steps * sv), sv


def splitting_options(opts: EstimateOptions, seed: int, point: int, abort: bool = False,
                      short: bool | None = None):
    """The AMS options of an estimate: N = population, k = kill, R = replicates, the budget,
    and a stream of its own per (seed, point): every planner gets the same first draws.
    abort: stop as soon as the interval can no longer be validated (``--method auto``);
    short: also stop when a replicate is projected short of its budget (``abort_short``; by
    default as ``abort``, what auto does: a replay passes what the run recorded)."""
    from mcjax.rare.splitting import SplittingOptions

    s = int(np.random.SeedSequence([seed, point, 7_919]).generate_state(1)[0])
    return SplittingOptions(n=opts.population, k=opts.kill, replicates=opts.replicates,
                            budget=opts.budget, seed=s, time_scaled=opts.time_scaled,
                            abort_invalid=abort, abort_short=abort if short is None else short)


def _splitting_one(run: _Run, pt, planner: str, score, event, dist, lay,
                   opts: EstimateOptions, seed: int, abort: bool = False) -> dict:
    """Adaptive multilevel splitting along the episode's time for one (point, planner)
    (mcjax.rare.splitting): closed-loop episodes in batches (the first draws of every
    replicate, then every clone of one iteration), each clone's prefix replayed from its
    recorded inputs. A clone's running margin must equal its parent's up to its branch
    step (the planner and the score do not look ahead and are deterministic); a mismatch is
    counted and marks the interval not validated."""
    from mcjax.rare.splitting import splitting

    steps, dk, sv = split_shape(lay)
    ev = _ClosedLoop(run, pt, planner, "splitting", score, event, dist, 0)
    margins: dict[tuple[int, int], np.ndarray] = {}
    pending: list[dict] = []
    checked = [0, 0]  # clones checked, clones whose prefix differs from the parent's

    def on_batch(info: dict) -> None:
        pending.clear()
        ev.level = int(info["iteration"][0])
        ev.extra = [{"split_replicate": int(r), "split_episode": int(e),
                     "split_parent": int(p), "split_branch_step": int(b), "split_root": int(o)}
                    for r, e, p, b, o in zip(info["replicate"], info["episode"],
                                             info["parent"], info["branch"], info["root"],
                                             strict=True)]
        pending.extend(ev.extra)

    def scores(z3: np.ndarray) -> np.ndarray:
        info = list(pending)
        m = ev(split_to_flat(z3, sv), None)
        for x, mi in zip(info, m, strict=True):
            r, p, b = x["split_replicate"], x["split_parent"], x["split_branch_step"]
            if p >= 0:
                par = margins[(r, p)][:b + 1]
                checked[0] += 1
                checked[1] += not np.array_equal(par, mi[:b + 1], equal_nan=True)
            margins[(r, x["split_episode"])] = mi
        return m

    so = splitting_options(opts, seed, pt.index, abort)
    res = splitting(scores, (steps, dk), score.oriented_threshold, so, on_batch=on_batch)
    if not abort:  # auto spends what splitting left on plain MC
        run.progress.shrink(opts.budget - ev.evaluated)
    out = splitting_record(res, pt, planner, opts, score, checked, ev.undefined_warning(),
                           (steps, dk, sv))
    out["splitting"]["options"].update(abort_invalid=so.abort_invalid,
                                       abort_short=so.abort_short)
    return out


def replay_splitting(manifest: dict, df: pd.DataFrame, r: dict):
    """The splitting estimate ``r`` of the manifest recomputed from the stored rows: the
    same replicates run again with each episode's recorded running margin in place of the
    episode (found by the digest of its inputs; its last entry recomputed from the row and
    the event), so a row that is missing, foreign or changed cannot hide. Returns the
    SplittingResult."""
    from mcjax.rare.event import parse_event, parse_score
    from mcjax.rare.splitting import splitting

    est = manifest.get("estimate") or {}
    sc = est.get("score") or {}
    opts = opts_of(manifest)
    # the budget splitting ran with: --method auto gives it what its pilot left
    so = (r.get("splitting") or {}).get("options") or {}
    if so.get("budget") is not None:
        opts = replace(opts, budget=int(so["budget"]))
    g = df[(df["point"] == r["point"]) & (df["planner"] == r["planner"])]
    g = g[g["stage"] == "splitting"] if "stage" in g else g.iloc[0:0]
    event = parse_event(opts.event, g.columns)
    score = parse_score(sc["score"], g.columns, float(sc["threshold"]), sc["direction"])
    steps, dk, sv = (r.get("splitting") or {}).get("shape", (0, 0, 0))
    where = {sha: i for i, sha in enumerate(g["z_sha"])} if len(g) else {}
    marg = np.stack([np.asarray(v, np.float64) for v in g["split_score"]]) if len(g) \
        else np.zeros((0, steps))
    if len(g):  # the last entry from the row itself
        thr = score.oriented_threshold
        s_row, ev = score.values(g), np.asarray(event.evaluate(g), bool)
        marg[:, :-1] = np.minimum(marg[:, :-1], np.nextafter(thr, -np.inf))
        marg[:, -1] = np.where(ev, np.where(np.isnan(s_row), thr, np.maximum(s_row, thr)),
                               below_threshold(s_row, thr))

    def scores(z3: np.ndarray) -> np.ndarray:
        idx = [where.get(h) for h in _digest(split_to_flat(z3, sv))]
        if any(i is None for i in idx):
            raise OutputError(f"{r['planner']} (point {r['point']}): an episode of the "
                              "recorded splitting run has no row (the rows were changed "
                              "after the run)")
        return marg[np.asarray(idx, int)]

    return splitting(scores, (int(steps), int(dk)), score.oriented_threshold,
                     splitting_options(opts, int(manifest["master_seed"]), int(r["point"]),
                                       bool(so.get("abort_invalid", False)),
                                       bool(so.get("abort_short", False))))


def prefix_check(df: pd.DataFrame, r: dict) -> tuple[int, int]:
    """(clones, clones whose stored running margin differs from their parent's up to their
    branch step) among the splitting rows of ``r``'s (point, planner)."""
    g = df[(df["point"] == r["point"]) & (df["planner"] == r["planner"])]
    g = g[g["stage"] == "splitting"] if "stage" in g else g.iloc[0:0]
    if not len(g):
        return 0, 0
    at = {(int(a), int(b)): np.asarray(v, np.float64) for a, b, v in
          zip(g["split_replicate"], g["split_episode"], g["split_score"], strict=True)}
    n = bad = 0
    for a, p, b, v in zip(g["split_replicate"], g["split_parent"], g["split_branch_step"],
                          g["split_score"], strict=True):
        if int(p) < 0:
            continue
        n += 1
        par = at.get((int(a), int(p)))
        bad += par is None or not np.array_equal(par[:int(b) + 1],
                                                 np.asarray(v, np.float64)[:int(b) + 1],
                                                 equal_nan=True)
    return n, bad


class _Pt:
    """The point of a manifest's result (index and parameters), as a record needs it."""

    def __init__(self, r: dict):
        self.index, self.params = r["point"], r.get("params", {})


def opts_of(manifest: dict) -> EstimateOptions:
    """The options an estimate output was run with."""
    o = (manifest.get("estimate") or {}).get("options") or {}
    return options_from({k: v for k, v in o.items() if v is not None}, {})


def splitting_record(res, pt, planner: str, opts: EstimateOptions, score, checked,
                     undefined: list[str], shape=(0, 0, 0)) -> dict:
    """The manifest's result of one splitting estimate (``res``: a SplittingResult)."""
    warns = list(res.warnings)
    validated = res.validated
    if checked[1]:
        validated = False
        warns.insert(0, f"the running score of {checked[1]} of {checked[0]} clones differs "
                     "from its parent's before the branch step: the planner or the score "
                     "depends on later inputs or is not deterministic, so the clones are not "
                     "draws given their past; use a score of the episode so far and a "
                     "deterministic planner")
    if not validated and not any(w.startswith(NOT_VALIDATED) for w in warns):
        warns.append(f"{NOT_VALIDATED}the interval is not the rule the known-answer ladder "
                     "validates (docs/design.md §6.7)")
    reps = res.replicates
    e = {"p": res.p, "lo": res.lo, "hi": res.hi, "rel_half_width": res.rel_half_width,
         "n": res.episodes, "n_spent": res.episodes, "failures": res.events,
         "ess": None, "max_share": None, "k_hat": None,
         "gain": None, "validated": validated, "warnings": warns,
         "budget_ended": list(res.diagnostics["budget_ended"])}
    out = {"point": pt.index, "params": pt.params, "planner": planner, "method": "splitting",
           "reached": bool(res.reached and res.rel_half_width <= opts.rel_error),
           "event": opts.event, "score": score.to_dict() if score is not None else None,
           "estimate": e,
           "splitting": {"replicates": [x.to_dict() for x in reps],
                         "diagnostics": res.diagnostics, "clones_checked": checked[0],
                         "clones_prefix_differs": checked[1], "shape": list(shape),
                         "options": {"n": opts.population, "k": opts.kill,
                                     "replicates": opts.replicates,
                                     "budget": opts.budget}},
           "proposal": None, "episodes": res.episodes, "adaptation_episodes": 0,
           "adaptation_levels": max((x.iterations for x in reps), default=0),
           "ce_warnings": undefined,
           **_vs_plain_mc(res.p, res.rel_half_width, res.episodes)}
    if res.p > 0 and _finite(res.rel_half_width) and res.rel_half_width > 0:
        e["gain"] = plain_mc_episodes(res.p, res.rel_half_width) / max(res.episodes, 1)
    return out


# --method auto picks splitting only where even a score as poor as the ladder's worst (the
# level itself, which ignores the time left: 7x less gain than the ideal score at 1e-5)
# would still beat plain MC: its ideal variance must be this many times below plain MC's
AUTO_MARGIN = 10.0


def auto_choice(events: int, n: int, opts: EstimateOptions) -> tuple[str, str]:
    """``--method auto``'s choice after a plain pilot of n episodes with ``events`` events.

    At the pilot's p, plain MC's relative variance over the budget B is (1 - p) / (p B);
    splitting's, with the ideal score, about L (1 + k L / kappa) / B, L = ln(1 / p), k =
    kill, kappa = -ln(1 - k) (relative variance L / N a replicate of L / kappa iterations
    of k N clones each after its N first draws, docs/design.md §6.7). Splitting when the
    pilot saw no event (the event is rare), or when plain MC's variance is at least
    AUTO_MARGIN times splitting's ideal one, and in both cases only if the rest of the
    budget holds every replicate's first draws and its ideal iterations down to the pilot's
    p (Clopper-Pearson's upper end without an event); plain MC otherwise, so that an
    estimate is never less precise than plain MC from the same episodes. Returns (method,
    the reason in one line)."""
    kappa = -math.log1p(-opts.kill)
    # the least splitting needs: every replicate's N first draws and, at the ideal rate of
    # one factor (1 - k) an iteration, the ln(1 / p) / kappa iterations of k N clones down to
    # the pilot's p (without an event, Clopper-Pearson's upper end: p is smaller still)
    p_room = events / n if events else 1.0 - 0.025 ** (1.0 / n)
    iters = math.ceil(math.log(1 / p_room) / kappa) if p_room < 1 else 0
    clones = max(1, round(opts.kill * opts.population))  # k N, as SplittingOptions rounds
    need = opts.replicates * (opts.population + iters * clones) \
        + opts.population * opts.time_scaled
    room = opts.budget - n >= need
    short = (f"the rest of the budget ({opts.budget - n}) cannot hold splitting's least "
             f"{need} episodes ({opts.replicates} replicates of {opts.population} first "
             f"draws and {iters} iterations down to p = {p_room:.3g})")
    from mcjax.rare.splitting import MIN_REPLICATES

    if opts.replicates < MIN_REPLICATES:
        return "plain", (f"auto: plain MC, the pilot saw {events} event{'s' * (events != 1)} "
                         f"in {n} episodes, and splitting with {opts.replicates} replicates "
                         f"(< {MIN_REPLICATES}) could not give a validated interval")
    if not events:
        if room:
            return "splitting", (f"auto: splitting, the pilot saw no event in {n} episodes "
                                 "(the event is rare)")
        return "plain", f"auto: plain MC, the pilot saw no event in {n} episodes, but {short}"
    p = events / n
    big = math.log(1 / p) if p < 1 else 0.0
    ratio = ((1 - p) / p) / (big * (1 + opts.kill * big / kappa)) if big > 0 else 0.0
    if ratio >= AUTO_MARGIN and room:
        return "splitting", (f"auto: splitting, the pilot saw {events} events in {n} episodes "
                             f"(p about {p:.3g}): plain MC's variance would be {ratio:.0f}x "
                             "splitting's at its best")
    return "plain", (f"auto: plain MC, the pilot saw {events} events in {n} episodes (p about "
                     f"{p:.3g}): splitting could at best be {ratio:.1f}x more precise, less "
                     f"than the {AUTO_MARGIN:g}x it needs" if room or ratio < AUTO_MARGIN else
                     f"auto: plain MC, the pilot saw {events} events in {n} episodes, but "
                     f"{short}")


def _auto_one(run: _Run, pt, planner: str, score, event, dist, lay,
              opts: EstimateOptions, seed: int) -> dict:
    """``--method auto`` for one (point, planner): a plain pilot of ``batch`` episodes (the
    first estimation draws, the same for every planner) decides (:func:`auto_choice`).
    Plain MC continues with fresh batches up to the size the pilot projects for
    ``rel_error`` (at most the budget) and estimates from every one of them, the pilot's
    included, so it is exactly plain MC from the episodes it used; splitting gets the rest
    of the budget (the pilot's episodes counted in the episodes used)."""
    from mcjax.rare import MixtureProposal, summarise

    nominal = MixtureProposal.nominal(lay.d)
    key = _key(seed, pt.index, 1_000_003)
    ev = _ClosedLoop(run, pt, planner, "estimate", score, event, dist, ESTIMATE_BASE)
    b = opts.batch
    lws, fails = [], []

    def draw() -> None:
        z, lw = nominal.sample(_jax_fold(key, len(lws)), b)
        lws.append(np.asarray(lw))
        fails.append(ev(np.asarray(z), np.asarray(lw)))

    draw()
    method, reason = auto_choice(int(np.sum(fails[0])), b, opts)
    if method == "splitting":
        rest = replace(opts, budget=opts.budget - b)
        r = _splitting_one(run, pt, planner, score, event, dist, lay, rest, seed, abort=True)
        r = {**r, "auto_reason": reason, "episodes": r["episodes"] + b,
             **_vs_plain_mc(r["estimate"]["p"], r["estimate"]["rel_half_width"],
                            r["episodes"] + b)}
        if r["estimate"]["validated"]:
            run.progress.shrink(opts.budget - r["episodes"])
            return r
        # splitting stopped as soon as its interval could no longer be validated: the rest
        # of the budget, in whole batches, goes to fresh plain draws (its size fixed by the
        # budget and what splitting spent, never by the running estimate)
        more = (opts.budget - r["episodes"]) // b
        for _ in range(more):
            draw()
        run.progress.shrink(opts.budget - r["episodes"] - more * b)
        d = r["splitting"]["diagnostics"]
        extra = [int(np.sum(f)) for f in fails[1:]]
        return auto_fallback(r, int(np.sum(fails[0])), b, int(d["plain_events"]),
                             int(d["plain_draws"]), opts, nominal.to_dict(),
                             sum(extra), more * b)
    # the size is fixed by the pilot (1.2 times what its p projects, at most the budget),
    # never by the running estimate, whose stopping would bias the interval
    p = float(np.mean(fails[0]))
    need = plain_mc_episodes(p, opts.rel_error)  # inf without a pilot event: the budget
    want = math.ceil(1.2 * need / b) * b if math.isfinite(need) else opts.budget
    while len(lws) * b < min(opts.budget // b * b, max(b, want)):
        draw()
    est = summarise(np.concatenate(lws), np.concatenate(fails), 0.5, max_weight=1.0)
    e = est.to_dict()
    run.progress.shrink(opts.budget - est.n)
    return {"point": pt.index, "params": pt.params, "planner": planner, "method": "plain",
            "auto_reason": reason,
            "reached": bool(est.rel_half_width <= opts.rel_error),
            "event": opts.event, "score": score.to_dict(), "estimate": e,
            "proposal": nominal.to_dict(), "episodes": est.n, "adaptation_episodes": 0,
            "adaptation_levels": 0, "ce_warnings": [],
            **_vs_plain_mc(est.p, est.rel_half_width, est.n)}


def auto_fallback(split: dict, pilot_events: int, pilot_n: int, plain_events: int,
                  plain_n: int, opts: EstimateOptions, nominal: dict, after_events: int = 0,
                  after_n: int = 0) -> dict:
    """``--method auto``'s answer when the splitting it chose is not validated: plain MC
    (Clopper-Pearson) from the plain episodes among those it ran, the pilot's, splitting's
    first draws and the fresh plain draws after it (all draws of the inputs' own law), so
    that auto is never less precise than plain MC from them. The splitting result is kept,
    as ``splitting_attempt``, with the reason it was set aside; ``episodes`` counts every
    episode run."""
    k = pilot_events + plain_events + after_events
    n = pilot_n + plain_n + after_n
    est = plain_estimate(k, n)
    e = est.to_dict()
    why = next((w for w in split["estimate"]["warnings"] if not w.startswith(NOT_VALIDATED)),
               split["estimate"]["warnings"][0] if split["estimate"]["warnings"] else "")
    total = split["episodes"] + after_n
    reason = (f"{split['auto_reason']}; its interval was not validated ({why}), so the answer "
              f"is plain MC from the {n} plain episodes among the {total} run (the pilot's "
              f"{pilot_n}, splitting's {plain_n} first draws and {after_n} plain draws after "
              "it)")
    return {**{k2: split[k2] for k2 in ("point", "params", "planner", "event", "score")},
            "method": "plain", "auto_reason": reason, "fallback": "splitting",
            "reached": bool(est.rel_half_width <= opts.rel_error), "estimate": e,
            "proposal": nominal, "episodes": total, "adaptation_episodes": 0,
            "adaptation_levels": 0, "ce_warnings": [],
            "splitting": split["splitting"],
            "splitting_attempt": {key: split["estimate"][key] for key in
                                  ("p", "lo", "hi", "rel_half_width", "warnings")},
            "pilot": {"episodes": pilot_n, "events": pilot_events},
            "plain_after": {"episodes": after_n, "events": after_events},
            **_vs_plain_mc(est.p, est.rel_half_width, total)}


def _jax_fold(key, i: int):
    import jax

    return jax.random.fold_in(key, i)


def subset_from_rows(manifest: dict, df: pd.DataFrame, r: dict) -> dict[str, Any]:
    """Recompute a subset-simulation result ``r`` (of the manifest) from the stored rows:
    every replicate is replayed with the rows' margins in place of the episodes (the draws
    are a function of the seed and the margins before them), so a changed or missing row
    changes the answer or stops the replay (OutputError naming it)."""
    return replay_subset(manifest, df, r)[0]


def replay_subset(manifest: dict, df: pd.DataFrame, r: dict):
    """The replay of :func:`subset_from_rows`, with what it sees: ``(result, rows, z, runs)``,
    the rows of ``r``'s (point, planner) in the order replayed, the standard inputs z f[n, d]
    of each (recovered, not stored: rows keep only their digest), and each replicate's
    ``SubsetResult.to_dict`` with a ``rows`` slice into them."""
    from mcjax.rare.event import parse_event, parse_score
    from mcjax.rare.subset import SubsetConfig, subset_simulation

    est = manifest.get("estimate") or {}
    sc = est.get("score") or {}
    g = df[(df["point"] == r["point"]) & (df["planner"] == r["planner"])]
    g = g[g["stage"] == "subset"] if "stage" in g else g.iloc[0:0]
    event = parse_event(est["options"]["event"], g.columns)
    score = parse_score(sc["score"], g.columns, float(sc["threshold"]), sc["direction"])
    marg = subset_margin(score, event, g) if len(g) else np.zeros(0)
    where = {sha: i for i, sha in enumerate(g["z_sha"])} if len(g) else {}
    thr = score.oriented_threshold
    seen = {"episodes": 0, "failures": 0}
    order: list[int] = []
    zs: list[np.ndarray] = []

    def evaluate(z):
        idx = [where.get(h) for h in _digest(z)]
        if any(i is None for i in idx):
            raise OutputError(f"{r['planner']} (point {r['point']}): a subset-simulation "
                              "episode of the recorded run has no row")
        m = marg[np.asarray(idx, int)]
        seen["episodes"] += len(m)
        seen["failures"] += int(np.sum(m >= thr))
        order.extend(idx)
        zs.append(np.array(z))
        return m

    runs = []
    for rep, x in enumerate(r.get("subset") or []):
        d = len(x["level_means"][0])
        start = len(order)
        res = subset_simulation(subset_key(int(manifest["master_seed"]), int(r["point"]), rep),
                                evaluate, d, thr,
                                SubsetConfig(n_per_level=int(x["n_per_level"]), p0=SUBSET_P0,
                                             max_levels=int(x["max_levels"])))
        # as recorded (a manifest from before the flag has none), and only if the replay
        # agrees that the budget ended it below the threshold
        cut = bool(x.get("budget_cut")) and _budget_ended(
            res.reached, int(x["max_levels"]), int(est["options"]["max_levels"]))
        runs.append({**res.to_dict(), "n_per_level": int(x["n_per_level"]),
                     "budget_cut": cut, "rows": slice(start, len(order))})
    z = np.concatenate(zs) if zs else np.zeros((0, 0))
    out = combine_subset([{k: v for k, v in x.items() if k != "rows"} for x in runs],
                         seen["failures"], seen["episodes"])
    return out, g.iloc[order], z, runs


def _builtin() -> tuple[str, ...]:
    from mcjax.metrics import BUILTIN

    return BUILTIN


def plain_mc_episodes(p: float, rel: float) -> float:
    """Plain MC episodes for a relative half-width ``rel`` of the 95 % interval at p."""
    if not (0 < p < 1 and rel > 0):
        return math.inf
    return _Z95 ** 2 * (1 - p) / (p * rel ** 2)


def warnings_of(r: dict, estimate_warnings) -> list[str]:
    """Every warning of a result, the estimate's and the adaptation's, a cause that explains
    the others first (the score undefined in every episode)."""
    every = [*estimate_warnings, *r.get("ce_warnings", [])]
    return sorted(every, key=lambda w: not w.startswith(UNDEFINED_SCORE))


def summaries(results: list[dict]) -> list[dict[str, Any]]:
    """The JSON objects of ``--json`` (one per point and planner)."""
    out = []
    for r in results:
        e = r["estimate"]
        out.append({
            "point": r["point"], "params": r["params"], "planner": r["planner"],
            "event": r["event"], "p_hat": e["p"], "ci_low": e["lo"], "ci_high": e["hi"],
            "rel_half_width": e["rel_half_width"], "episodes": r["episodes"],
            "adaptation_episodes": r["adaptation_episodes"],
            "estimation_episodes": e["n_spent"], "failures": e["failures"], "ess": e["ess"],
            "max_share": e["max_share"], "k_hat": e["k_hat"], "gain_vs_mc": e["gain"],
            "plain_mc_episodes": r["plain_mc_episodes"],
            "episode_ratio_vs_mc": r["episode_ratio_vs_mc"],
            "method": r.get("method", "design"),
            "method_reason": r.get("auto_reason"),
            "rel_error": e["rel_half_width"] if e["p"] and _finite(e["rel_half_width"])
            else None,
            "reached": bool(r.get("reached", False)),
            "trusted": not e["warnings"] and not r["ce_warnings"],
            "warnings": warnings_of(r, e["warnings"]),
        })
    return out


def estimate_rows(df: pd.DataFrame) -> pd.DataFrame:
    """The rows of an estimate output that the estimates use (``stage == "estimate"``)."""
    return df[df["stage"] == "estimate"] if "stage" in df else df.iloc[0:0]


# ------------------------------------------------------------------ the methods


@dataclass
class PointRun:
    """What a method gets for one sweep point: the episodes' store (``evaluator``: the
    closed loop of a planner and stage, which numbers, digests, writes and resumes the rows;
    a method calls it and never sees them), the event and its score, the point's input
    layout, and ``record`` for each (point, planner) result it finishes."""

    run: _Run
    pt: Any
    score: Any
    event: Any
    dist: Any
    lay: Any
    planners: tuple[str, ...]
    seed: int
    manifest: dict
    results: list

    def evaluator(self, planner: str, stage: str, first_episode: int) -> _ClosedLoop:
        return _ClosedLoop(self.run, self.pt, planner, stage, self.score, self.event,
                           self.dist, first_episode)

    def record(self, result: dict) -> None:
        """One finished result: into the manifest (written at once) and one line."""
        self.results.append(result)
        self.run.out.write_manifest(self.manifest)
        self.run.say(_line(result))


@dataclass(frozen=True)
class Method:
    """An estimation method: frozen options and ``run(point)``, which records one result
    per planner of the point, every result of the same shape (the manifest's
    ``estimate.results``: p, its interval and relative half-width, the episodes used, the
    events seen, the method, its diagnostics and warnings, and whether it reached its
    target or the budget ended it). A new method is a subclass and a line of
    :data:`METHOD_TYPES`."""

    options: EstimateOptions

    def run(self, point: PointRun) -> None:  # pragma: no cover - the interface
        raise NotImplementedError


@dataclass(frozen=True)
class Auto(Method):
    """A plain pilot decides between plain MC and splitting (:func:`auto_choice`)."""

    def run(self, point: PointRun) -> None:
        for planner in point.planners:
            point.record(_auto_one(point.run, point.pt, planner, point.score, point.event,
                                   point.dist, point.lay, self.options, point.seed))


@dataclass(frozen=True)
class Splitting(Method):
    """Adaptive multilevel splitting along the episode's time (docs/design.md §6.7)."""

    def run(self, point: PointRun) -> None:
        for planner in point.planners:
            point.record(_splitting_one(point.run, point.pt, planner, point.score,
                                        point.event, point.dist, point.lay, self.options,
                                        point.seed))


@dataclass(frozen=True)
class Subset(Method):
    """Subset simulation, no weights, independent replicates (docs/design.md §6.6)."""

    def run(self, point: PointRun) -> None:
        for planner in point.planners:
            point.record(_subset_one(point.run, point.pt, planner, point.score, point.event,
                                     point.dist, point.lay.d, self.options, point.seed))


@dataclass(frozen=True)
class ImportanceSampling(Method):
    """A proposal adapted per planner (design points, improved or plain CE, the axis
    mixture, or subset simulation's levels), the planners' proposals mixed into one (common
    random numbers), then fresh weighted batches per planner until ``rel_error`` or the
    budget (docs/design.md §6.3-6.4)."""

    def run(self, point: PointRun) -> None:
        from mcjax.rare import (
            CEConfig,
            Limits,
            MixtureProposal,
            cross_entropy,
            run_until,
            time_block_basis,
        )
        from mcjax.rare.axes import axis_mixture
        from mcjax.rare.design import design_point
        from mcjax.rare.proposal import combine
        from mcjax.rare.subset import subset_proposal

        opts, pt, score, run = self.options, point.pt, point.score, point.run
        ce_cfg = CEConfig(n_per_level=opts.per_level, alpha=opts.alpha,
                          method=opts.method if opts.method in ("ce", "ice") else "ce",
                          max_levels=adaptation_levels(opts))
        basis = time_block_basis(point.lay.sv_index(), opts.block_steps, point.lay.d)
        adapted = {}
        for j, planner in enumerate(point.planners):
            ev = point.evaluator(planner, "adapt", 0)
            adapt = {"design": design_point, "subset-is": subset_proposal,
                     "axes": axis_mixture}.get(opts.method, cross_entropy)
            # subset simulation's levels: rows at their level, not at their call
            guide = _SubsetLevels(ev, score.oriented_threshold) \
                if opts.method == "subset-is" else ev
            ce = adapt(_key(point.seed, pt.index, j), guide, basis,
                       score.oriented_threshold, ce_cfg)
            if ev.undefined_warning():
                ce = replace(ce, warnings=(*ev.undefined_warning(), *ce.warnings),
                             reached=tuple(False for _ in ce.reached))
            adapted[planner] = (ce, ev.evaluated)
            point.manifest["estimate"]["adaptation"].append(
                {"point": pt.index, "planner": planner, **ce.to_dict()})
            run.out.write_manifest(point.manifest)
            run.say(f"point {pt.index} {planner}: adapted in {len(ce.history)} levels, "
                    f"{ev.evaluated} episodes" + "".join(f"; {w}" for w in ce.warnings))
        props = [adapted[p][0].proposal for p in point.planners]
        final = props[0] if len(props) == 1 else combine(
            props, [1.0 / len(props)] * len(props), opts.alpha)
        if not final.thetas:
            final = MixtureProposal.nominal(basis)
        for planner in point.planners:
            ce, used = adapted[planner]
            ev = point.evaluator(planner, "estimate", ESTIMATE_BASE)
            left = estimation_budget(opts, used)
            est = run_until(_key(point.seed, pt.index, 1_000_003), final, ev, 0.5,
                            rel_error=opts.rel_error, budget=left, batch=opts.batch)
            total = used + ev.evaluated
            run.progress.shrink(opts.budget - total)
            point.record({
                "point": pt.index, "params": pt.params, "planner": planner,
                "method": opts.method,
                # run_until's target: the relative half-width with enough events seen
                "reached": bool(est.rel_half_width <= opts.rel_error
                                and est.failures >= Limits().min_failures),
                "event": opts.event, "score": score.to_dict(), "estimate": est.to_dict(),
                "proposal": final.to_dict(), "episodes": total,
                "adaptation_episodes": used, "adaptation_levels": len(ce.history),
                "ce_warnings": list(ce.warnings),
                **_vs_plain_mc(est.p, est.rel_half_width, total)})


# --method -> its type; the importance-sampling adaptations share one
METHOD_TYPES: dict[str, type[Method]] = {
    "auto": Auto, "splitting": Splitting, "subset": Subset,
    **dict.fromkeys(("design", "ice", "ce", "axes", "subset-is"), ImportanceSampling)}
assert set(METHOD_TYPES) == set(METHODS)


def method_of(opts: EstimateOptions) -> Method:
    """The method object of an estimate's options."""
    return METHOD_TYPES[opts.method](opts)


def run_estimate(sweep: Sweep, out_dir: str | Path, opts: EstimateOptions, *,
                 executor: str = "process", workers: int | None = None,
                 scheduler: str | None = None, dask_local: int | None = None,
                 dask_batch: int = 4, resume: bool = False, overwrite: bool = False,
                 quiet: bool = False, progress: bool = False) -> list[dict[str, Any]]:
    """Estimate P(event) for every point and planner of ``sweep`` into ``out_dir``; returns
    the result records (the manifest's ``estimate.results``). ``progress``: a progress bar
    on stderr (episodes against the budgets, an ETA; none with ``quiet``)."""
    from mcjax.distribution import load_distribution
    from mcjax.executors import make_executor
    from mcjax.rare.event import parse_event
    from mcjax.traffic.phase import TrafficSpec, input_layout

    # step 1: check everything, touch nothing
    points = sweep.points()
    columns = _columns(sweep, max(p.config.scenario.n_svs for p in points))
    event = parse_event(opts.event, columns)
    score = _score(opts, event, columns)
    inputs = input_hashes(sweep, points)
    options = {"traces": False, "format": "parquet"}
    out = OutputDir(out_dir, resume=resume, overwrite=overwrite, kind="estimate")
    previous = out.check()
    if previous is not None:
        if previous.get("kind") != "estimate":
            raise OutputError(f"--resume {out.label}: holds a plain run (mcjax run), not an "
                              "estimate")
        was = previous.get("estimate", {}).get("options")
        if was != json.loads(json.dumps(opts.to_dict())):
            raise OutputError(f"--resume {out.label}: the estimate options differ from the "
                              f"ones it was started with ({was}); resume with the same options "
                              "(or --overwrite)")
    _check_resume(previous, sweep, inputs, options, out.label)
    first = points[0]
    setup = WorkerSetup(
        planners=tuple((config_hash(first.config), to_dict(first.config), p,
                        first.config.scenario.n_svs) for p in sweep.planners),
        modules=sweep.modules, import_paths=sweep.import_paths, user_metrics=sweep.metrics)
    out.open()
    ex = None
    manifest: dict = {}
    run: _Run | None = None
    try:
        # a resume sets a corrupt part aside (quarantine/) and recomputes its episodes: their
        # inputs are a function of the seed and the rows before them
        existing = out.read_episodes(quarantine=True) if resume else pd.DataFrame()
        ex = make_executor(executor, workers, scheduler, dask_local, setup, dask_batch)
        results: list[dict] = []
        manifest = run_manifest(
            sweep, points, executor, ex.workers, inputs, options, previous, resume,
            kind="estimate",
            estimate={"options": opts.to_dict(), "score": score.to_dict(), "results": results,
                      "adaptation": []})
        out.write_manifest(manifest)
        meta = row_meta(manifest)
        bar = _Progress(opts.budget * len(points) * len(sweep.planners), progress and not quiet)
        run = _Run(sweep, out, ex, existing, meta, quiet, bar)
        t0 = time.perf_counter()
        method = method_of(opts)
        for pt in points:
            cfg = pt.config
            lay = input_layout(TrafficSpec.from_config(cfg, policies_of(sweep.planners)))
            method.run(PointRun(run, pt, score, event, load_distribution(cfg.distribution),
                                lay, sweep.planners, sweep.seed, manifest, results))
        wall = time.perf_counter() - t0
        df = out.compact(meta, run.requested)
        missing = run.requested - set(zip(df["point"].astype(int), df["planner"].astype(str),
                                          df["episode"].astype(int), strict=True))
        if missing:
            raise IncompleteRun(f"--out {out.label}: {len(missing)} requested episodes have no "
                                "row; `mcjax estimate ... --resume` computes them")
        # the figure is drawn into the output before it completes, so that the manifest
        # records its digest and a user's file in its place is never written over
        from mcjax.io import FIGURES
        from mcjax.plots import estimate_figure

        fig = out.work / FIGURES["estimate"]
        try:
            estimate_figure({**manifest, "status": "complete"}, df, fig)
        except OSError as e:  # the plotting library's write names no file: this one
            e.filename = e.filename or str(fig)
            raise
        manifest.update({"status": "complete", "finished": _now(), "wall_s": round(wall, 2),
                         "counts": {"rows": int(len(df)), "new": run.new_rows,
                                    "reused": run.reused}})
        out.write_manifest(manifest)
        out.finish()
        return results
    except BaseException as e:
        if ex is not None:
            with contextlib.suppress(Exception):
                ex.close(kill=True)
            ex = None
        if isinstance(e, IncompleteRun) and manifest:
            with contextlib.suppress(OSError, OutputError):
                manifest.update({"status": "incomplete", "stopped": _now(),
                                 "error": str(e)[:300]})
                out.write_manifest(manifest)
        err = failed_run(e, out, run.wrote if run is not None else False, manifest, "estimate")
        if err is not e:
            raise err from None
        raise
    finally:
        if run is not None:
            run.progress.close()
        if ex is not None:
            ex.close()
        out.close()


def _finite(x) -> bool:
    return x is not None and math.isfinite(float(x))


def _f(x) -> float:
    """A manifest number (NaN is stored as null)."""
    return math.nan if x is None else float(x)


def _line(r: dict) -> str:
    e = {k: (_f(v) if k in ("p", "lo", "hi", "rel_half_width") else v)
         for k, v in r["estimate"].items()}
    warn = warnings_of(r, e["warnings"])
    mc = r["plain_mc_episodes"]
    return (f"point {r['point']} {r['planner']}: p = {e['p']:.3g} [{e['lo']:.3g}, {e['hi']:.3g}]"
            f" (±{100 * e['rel_half_width']:.0f} %), {e['failures']} failures in "
            f"{r['episodes']} episodes" + (f", plain MC would need {mc:.3g}" if mc else "")
            + (f"; the budget ended replicate {', '.join(map(str, e['budget_ended']))} "
               "below the threshold (its p counts, from its last level)"
               if e.get("budget_ended") else "")
            + (f"; not trusted: {warn[0]}" if warn else ""))


def report_lines(manifest: dict, df: pd.DataFrame) -> list[str]:
    """The markdown report of an estimate output: p_hat per planner and point next to what
    plain MC would need, recomputed from the stored estimation rows (their log-weights and
    the event), so a row changed after the run cannot hide."""
    from mcjax.rare.estimate import summarise
    from mcjax.rare.event import parse_event
    from mcjax.rare.proposal import MixtureProposal

    est = manifest.get("estimate") or {}
    opts = est.get("options") or {}
    rows = estimate_rows(df)
    lines = [f"event: {opts.get('event')}", "",
             "| point | planner | p_hat (95% CI) | ± rel | failures | episodes | ESS | "
             "max share | k_hat | plain MC would need | trusted |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    if not rows.empty:
        event = parse_event(opts.get("event", ""), rows.columns)
    for r in est.get("results", []):
        if r.get("fallback") == "splitting":
            s = fallback_from_rows(manifest, df, r)
            lines.append(_report_row(r, s.p, s.lo, s.hi, s.rel_half_width, s.failures,
                                     r["episodes"], s.ess, "– (no weights) | –",
                                     warnings_of(r, s.warnings)))
            continue
        if r.get("method") == "splitting":
            x = replay_splitting(manifest, df, r)
            rec = splitting_record(x, _Pt(r), r["planner"], opts_of(manifest), None,
                                   prefix_check(df, r), r.get("ce_warnings", []))
            lines.append(_report_row(r, x.p, x.lo, x.hi, x.rel_half_width, x.events,
                                     x.episodes, math.nan, "– (no weights) | –",
                                     warnings_of(rec, rec["estimate"]["warnings"])))
            continue
        if r.get("method") == "subset":
            s = subset_from_rows(manifest, df, r)
            lines.append(_report_row(r, s["p"], s["lo"], s["hi"], s["rel_half_width"],
                                     s["failures"], s["n"], s["ess"], "– (no weights) | –",
                                     warnings_of(r, s["warnings"])))
            continue
        g = rows[(rows["point"] == r["point"]) & (rows["planner"] == r["planner"])]
        if len(g) < 2:
            continue
        g = g.sort_values("episode")
        fail = event.evaluate(g).astype(float)
        # the estimate is the second (fresh) stage of the stored batches, as it was computed
        n = int(r["estimate"]["n"])
        g, fail = g.iloc[-n:], fail[-n:]
        s = summarise(g["log_weight"].to_numpy(float), fail, 0.5,
                      max_weight=MixtureProposal.from_dict(r["proposal"]).max_weight)
        lines.append(_report_row(r, s.p, s.lo, s.hi, s.rel_half_width, s.failures,
                                 r["episodes"], s.ess, f"{s.max_share:.3f} | {s.k_hat:.2f}",
                                 warnings_of(r, s.warnings)))
    return lines


def fallback_from_rows(manifest: dict, df: pd.DataFrame, r: dict):
    """The plain-MC answer of ``--method auto`` that set its splitting aside
    (:func:`auto_fallback`), recomputed from the stored rows: the events of the pilot and of
    the plain draws after splitting from their rows, splitting's first draws' from the replay
    of its replicates (which reads every one of its rows back). Returns the Estimate."""
    from mcjax.rare.event import parse_event

    opts = (manifest.get("estimate") or {}).get("options") or {}
    g = estimate_rows(df)
    g = g[(g["point"] == r["point"]) & (g["planner"] == r["planner"])]
    want = int((r.get("pilot") or {}).get("episodes", -1)) + int(
        (r.get("plain_after") or {}).get("episodes", 0))
    if len(g) != want:
        raise OutputError(f"{r['planner']} (point {r['point']}): auto's plain draws have "
                          f"{len(g)} rows, the run recorded {want}")
    k = int(parse_event(opts.get("event", ""), g.columns).evaluate(g).sum()) if len(g) else 0
    x = replay_splitting(manifest, df, r)
    k += int(x.diagnostics["plain_events"])
    return plain_estimate(k, want + int(x.diagnostics["plain_draws"]))


def plain_estimate(k: int, n: int):
    """The Estimate of plain MC with k events in n episodes (every weight 1: Clopper and
    Pearson's interval), as :func:`mcjax.rare.summarise` gives it."""
    from mcjax.rare import summarise

    fail = np.zeros(n)
    fail[:k] = 1.0
    return summarise(np.zeros(n), fail, 0.5, max_weight=1.0)


def _report_row(r: dict, p: float, lo: float, hi: float, rel: float, failures: int,
                episodes: int, ess: float, weights: str, warn: list[str]) -> str:
    """One row of :func:`report_lines`; ``weights``: its max-share and k-hat cells."""
    mc = plain_mc_episodes(p, rel)
    return (f"| {r['point']} | {r['planner']} | {p:.3g} [{lo:.3g}, {hi:.3g}] | "
            f"{100 * rel:.0f} % | {failures} | {episodes} | "
            f"{f'{ess:.0f}' if math.isfinite(ess) else '–'} | {weights} | {mc:.3g} | "
            f"{'yes' if not warn else 'no: ' + warn[0]} |")
