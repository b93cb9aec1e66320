"""The ``mcjax`` command line (click: subcommands, typed options and help for free).

Every input error is one line ``mcjax: error: ...`` naming the field and the value, exit
code 2. Ctrl-C and SIGTERM stop a run cleanly at the next safe point (workers stopped, rows
written so far kept, ``--resume`` continues): exit codes 130 and 143; a second one exits at
once.
"""

from __future__ import annotations

import json
import os
import signal
import sys

if __name__ == "__main__":  # python -m mcjax.cli: as the console script (mcjax.entry)
    from mcjax.entry import early_interrupt

    signal.signal(signal.SIGINT, early_interrupt)
    signal.signal(signal.SIGTERM, early_interrupt)

import click  # noqa: E402

from mcjax.config import MAX_EPISODES, MAX_SEED, ConfigError, load_config, parse_override, to_toml
from mcjax.stop import Terminated, signal_handlers


def _overrides(sets: tuple[str, ...]) -> dict:
    out = {}
    for s in sets:
        k, v = parse_override(s)
        out[k] = v
    return out


def _resolve(cfg, planners: tuple[str, ...] = ()):
    """``cfg`` with its plugin tables checked against their declarations and completed
    (as a sweep does when it loads): the given planners', and any other registered
    planner's or metric's that the config names."""
    from mcjax.metrics import registered_metrics
    from mcjax.planners import planner_names
    from mcjax.plugins import resolve_plugins

    named = [p for p in planner_names() if p in cfg.plugins and p not in planners]
    metrics = [m for m in registered_metrics() if m in cfg.plugins]
    return resolve_plugins(cfg, (*planners, *named), metrics)


def _fail(msg: str) -> None:
    click.echo(f"mcjax: error: {msg}", err=True)
    sys.exit(2)


# the commands that load JAX and the solvers (the others only read files)
NEEDS_JAX = ("run", "estimate", "episode", "traffic", "bench")

def _os_error(e: OSError) -> str:
    """An OSError as one line: what failed, on which file, and the resource it names."""
    from mcjax.io import resource_named

    what = e.strerror or " ".join(str(e).split())[:200] or type(e).__name__
    where = f" ({e.filename})" if getattr(e, "filename", None) else ""
    res = resource_named(e)
    return f"{what}{where}" + (f": {res}" if res else "")


class _Group(click.Group):
    """Turns configuration and input errors into one clear line and exit code 2, and an
    interruption into one line and exit code 130 (Ctrl-C) or 143 (SIGTERM)."""

    def main(self, *args, **kwargs):
        """Click's own usage errors (a bad option value) as one line too."""
        with signal_handlers():
            try:
                return super().main(*args, standalone_mode=False, **kwargs)
            except click.exceptions.Exit as e:
                sys.exit(e.exit_code)
            except click.Abort:
                sys.exit(130)
            except click.ClickException as e:
                _fail(e.format_message().replace("\n", " "))

    def resolve_command(self, ctx, args):
        name, cmd, rest = super().resolve_command(ctx, args)
        if name in NEEDS_JAX:  # before JAX loads: a limit it cannot start under is one line
            from mcjax.executors import check_address_space

            check_address_space(f"mcjax {name}")
        return name, cmd, rest

    def invoke(self, ctx):
        from mcjax.executors import ExecutorError
        from mcjax.io import OutputError
        from mcjax.study import IncompleteRun

        try:
            return super().invoke(ctx)
        except IncompleteRun as e:  # not an input error: the run could not finish
            click.echo(f"mcjax: error: {e}", err=True)
            sys.exit(3)
        except (ConfigError, FileNotFoundError, OutputError, ExecutorError) as e:
            _fail(str(e))
        except MemoryError as e:  # pyarrow's and the solvers' (std::bad_alloc) too
            msg = " ".join(str(e).split())[:200]
            click.echo(f"mcjax: error: out of memory ({type(e).__name__}"
                       f"{': ' + msg if msg else ''}; the address-space limit, ulimit -v, or "
                       "the machine's memory); what was written so far is kept", err=True)
            sys.exit(3)
        except OSError as e:  # a resource of the system: one line naming it, never a traceback
            _fail(_os_error(e))
        except KeyboardInterrupt as e:
            term = isinstance(e, Terminated)
            cmd = ctx.invoked_subcommand or "run"
            click.echo(f"mcjax: {'terminated' if term else 'interrupted'}; rows written so far "
                       f"are kept (mcjax {cmd} --resume continues)", err=True)
            sys.stderr.flush()
            sys.stdout.flush()
            # skip interpreter finalisation: JAX/XLA threads may still be compiling, and
            # tearing them down mid-compile can crash the process
            os._exit(143 if term else 130)


@click.group(cls=_Group)
@click.version_option(package_name="mcjax")
def main() -> None:
    """Monte-Carlo evaluation of uncertainty-aware forced-merging planners."""


set_option = click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
                          help="Override a config value by dotted key (repeatable).")


@main.command("config")
@click.argument("path", required=False, type=click.Path(dir_okay=False))
@set_option
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of TOML.")
def config_cmd(path, sets, as_json):
    """Print the fully resolved configuration of PATH (a config or sweep file)."""
    cfg = _resolve(load_config(path, _overrides(sets)))
    if as_json:
        from mcjax.config import to_dict

        click.echo(json.dumps(to_dict(cfg), indent=2))
    else:
        click.echo(to_toml(cfg), nl=False)


@main.command("traffic")
@click.argument("path", required=False, type=click.Path(dir_okay=False))
@click.option("--episodes", type=click.IntRange(min=1), default=1000, show_default=True)
@set_option
def traffic_cmd(path, episodes, sets):
    """Run the traffic phase alone (sampling, bounds, occupancies) and summarise it."""
    import numpy as np

    from mcjax.traffic.phase import traffic_batch

    cfg = _resolve(load_config(path, _overrides(sets)))
    b = traffic_batch(cfg, np.arange(episodes))
    k = cfg.scenario.steps
    click.echo(f"traffic: {episodes} episodes x {k} steps, {cfg.scenario.n_svs} SVs, "
               f"seed {cfg.run.seed}")
    for s in range(cfg.scenario.n_svs):
        v_end = b.sv_v[:, -1, s]
        a = b.sv_a[:, :, s]
        bl, bh = b.acc_bounds[:, -1, s, 0], b.acc_bounds[:, -1, s, 1]
        click.echo(f"  SV{s}: final speed {v_end.mean():6.2f} ± {v_end.std():.2f} m/s, "
                   f"applied acc mean {a.mean():+.3f} m/s², final Û "
                   f"[{bl.mean():+.3f}, {bh.mean():+.3f}] m/s²")
    for pol, occ in b.occupancy.items():
        width = occ[:, :, :, -1, 1] - occ[:, :, :, -1, 0]
        click.echo(f"  occupancy {pol:>10}: mean width at the horizon end {width.mean():7.2f} m")


SUFFIXES = {"--trace-out": (".parquet", ".csv"), "--plot": (".png", ".pdf", ".svg")}


def _check_suffix(opt: str, path: str) -> None:
    from pathlib import Path

    if Path(path).suffix not in SUFFIXES[opt]:
        raise ConfigError(f"{opt} {path!r}: must end in {' or '.join(SUFFIXES[opt])}")


def _write_table(df, path: str) -> None:
    """Write a DataFrame as .parquet or .csv atomically (temp file + rename)."""
    from pathlib import Path

    from mcjax.io import atomic_write

    p = Path(path)
    if p.suffix == ".csv":
        atomic_write(p, lambda t: df.to_csv(t, index=False))
    else:
        atomic_write(p, lambda t: df.to_parquet(t, index=False))


@main.command("episode")
@click.option("--config", "config_path", type=click.Path(dir_okay=False),
              help="Config or sweep file (a sweep's base config is used).")
@click.option("--planner", default="proposed", show_default=True)
@click.option("--seed", type=click.IntRange(0, MAX_SEED), default=None,
              help="Master seed (run.seed).")
@click.option("--index", type=click.IntRange(0, MAX_EPISODES - 1), default=None,
              help="Episode index: its traffic is fold_in(PRNGKey(seed), index).  [default: 0]")
@click.option("--replay", type=click.Path(dir_okay=False), default=None,
              help="Drive the SVs by a recorded file (t, sv, x, v[, a]) instead.")
@click.option("--from", "from_dir", type=click.Path(file_okay=False), default=None,
              help="Replay an episode of a finished run (mcjax run's --out DIR) from its "
                   "recorded inputs, checked against its recorded row.")
@click.option("--point", type=click.IntRange(min=0), default=0, show_default=True,
              help="With --from: the sweep point.")
@click.option("--episode", "episode_no", type=click.IntRange(0, MAX_EPISODES - 1), default=None,
              help="With --from: the episode number.")
@set_option
@click.option("--trace-out", type=click.Path(dir_okay=False), default=None)
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False), default=None)
@click.option("--animate", "animate_path", type=click.Path(dir_okay=False), default=None,
              help="Write an animation (.gif, or .mp4 with imageio-ffmpeg); never replaces a "
                   "file.")
@click.option("--fps", type=float, default=None,
              help="Animation frames per second  [default: real time, 1/scenario.dt_s]")
@click.option("--dpi", type=click.IntRange(20, 400), default=100, show_default=True,
              help="Animation resolution (a frame is 10 x 3 inches).")
@click.option("--json", "as_json", is_flag=True, help="End with one JSON line of the metrics.")
def episode_cmd(config_path, planner, seed, index, replay, from_dir, point, episode_no, sets,
                trace_out, plot_path, animate_path, fps, dpi, as_json):
    """Run one closed-loop episode (or replay one of a run), print its metrics, optionally
    save its trace, picture and animation."""
    import math

    from mcjax.animate import (
        check_animation_target,
        check_fps,
        recorded_episode,
        replay_mismatches,
        run_with_plans,
    )
    from mcjax.episode import read_replay, run_episode
    from mcjax.io import OutputError, check_writable
    from mcjax.planners import get_spec
    from mcjax.traffic.phase import episode_slice, traffic_batch, traffic_from_record

    check_fps(fps)
    if fps is not None and not animate_path:
        raise ConfigError(f"--fps {fps:g}: needs --animate FILE")
    if from_dir is None and episode_no is not None:
        raise ConfigError(f"--episode {episode_no}: needs --from DIR (a finished run); a new "
                          "episode is chosen by --index")
    if from_dir is not None:
        given = [o for o, v in (("--config", config_path), ("--seed", seed), ("--index", index),
                                ("--replay", replay), ("--set", sets)) if v]
        if given or (index is not None):
            raise ConfigError(f"--from {from_dir!r}: replays the run's own inputs; "
                              f"{(given or ['--index'])[0]} cannot be combined with it")
        if episode_no is None:
            raise ConfigError(f"--from {from_dir!r}: needs --episode E")
    def planner_spec():
        try:
            return get_spec(planner)
        except KeyError as e:
            raise ConfigError(str(e.args[0])) from None

    if from_dir is None:  # a run's planner may come from the run's modules, imported below
        spec = planner_spec()
    for opt, path in (("--trace-out", trace_out), ("--plot", plot_path)):
        if path:  # before any work: an unwritable target fails now, not after the episode
            _check_suffix(opt, path)
            check_writable(path, opt)
    if animate_path:
        check_animation_target(animate_path)
    rec = None
    if from_dir is not None:
        rec = recorded_episode(from_dir, point, planner, episode_no)
        cfg, traffic, spec = rec.cfg, rec.traffic, planner_spec()
    else:
        ov = _overrides(sets)
        if seed is not None:
            ov["run.seed"] = seed
        cfg = _resolve(load_config(config_path, ov), (planner,))
    if replay:
        sv_x, sv_v, sv_a = read_replay(replay, cfg.scenario.dt_s)
        cfg = cfg.replace(**{"scenario.steps": int(sv_a.shape[0]),
                             "scenario.sv_x0_m": [float(v) for v in sv_x[0]],
                             "scenario.sv_v0_mps": [float(v) for v in sv_v[0]]})
        traffic = traffic_from_record(cfg, sv_x, sv_v, sv_a)
    elif rec is None:
        traffic = episode_slice(traffic_batch(cfg, [index or 0]), 0)
    plans = None
    want_trace = bool(trace_out or plot_path or animate_path)
    if plot_path or animate_path:
        res, plans = run_with_plans(cfg, planner, traffic, trace=True)
    else:
        res = run_episode(cfg, planner, traffic, trace=want_trace)
    m = res.metrics
    if rec is not None:
        bad = replay_mismatches(m, rec.row)
        if bad:
            more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
            raise OutputError(f"--from {from_dir!r} ({rec.label}): the replay of {planner} "
                              f"differs from the recorded row: {bad[0]}{more}; the run was "
                              f"computed by {rec.provenance}; nothing written")
    src = (f"replay {replay}" if replay else f"{rec.label}, replayed" if rec is not None
           else f"seed {cfg.run.seed}, episode {index or 0}")
    click.echo(f"{planner} ({cfg.variant} variant), {src}"
               f"{f' from {from_dir}' if from_dir else ''}:")
    for k, v in m.items():
        click.echo(f"  {k:18s} {v:.4g}" if isinstance(v, float) else f"  {k:18s} {v}")
    if rec is not None:
        n = sum(1 for k in m if "_ms_" not in k and k in rec.row)
        click.echo(f"replay matches the recorded row ({n} metrics, wall times aside)")
    if trace_out:
        _write_table(res.trace, trace_out)
    occ = traffic.occupancy[spec.occupancy] if spec.occupancy else None
    title = f"{planner}: {m['approach']}, success={m['success']}"
    if plot_path:
        from mcjax.plots import plot_episode, save_figure

        save_figure(plot_episode(res.trace, cfg, title, occ, plans=plans), plot_path)
    if animate_path:
        from mcjax.animate import animate_episode

        n = animate_episode(res.trace, cfg, animate_path, occupancy=occ, plans=plans,
                            title=f"{title} ({src})", fps=fps, dpi=dpi)
        click.echo(f"wrote {animate_path} ({n} frames)")
    if as_json:
        clean = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in m.items()}
        click.echo(json.dumps(clean))


@main.command("run")
@click.argument("sweep_path", type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False))
@click.option("--episodes", type=click.IntRange(min=1), default=None,
              help="Override the sweep's episodes per point (a quick look).")
@click.option("--executor", type=click.Choice(["serial", "process", "dask"]), default="process",
              show_default=True)
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Process workers (default: the number of cores).")
@click.option("--scheduler", default=None, help="Address of an existing Dask scheduler.")
@click.option("--dask-local", type=click.IntRange(min=1), default=None,
              help="Start a Dask LocalCluster with N workers.")
@click.option("--dask-batch", type=click.IntRange(min=1), default=4, show_default=True,
              help="Episodes per Dask task.")
@click.option("--resume", is_flag=True, help="Continue a killed run in --out.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out.")
@click.option("--format", "fmt", type=click.Choice(["parquet", "csv"]), default="parquet",
              show_default=True, help="csv also writes episodes.csv.")
@click.option("--traces", is_flag=True, help="Also write per-step traces (large).")
@click.option("--quiet", is_flag=True)
@set_option
def run_cmd(sweep_path, out_dir, episodes, executor, workers, scheduler, dask_local, dask_batch,
            resume, overwrite, fmt, traces, quiet, sets):
    """Run the study SWEEP_PATH into --out, then print its Table-III summary and draw it."""
    from mcjax.plots import summary_figure
    from mcjax.stats import render, table3
    from mcjax.study import run_study
    from mcjax.sweep import load_sweep

    if scheduler or dask_local:
        executor = "dask"
    sw = load_sweep(sweep_path, episodes, _overrides(sets))
    # the figure is drawn into the output before it completes, and recorded as mcjax's
    df = run_study(sw, out_dir, executor=executor, workers=workers, scheduler=scheduler,
                   dask_local=dask_local, dask_batch=dask_batch, resume=resume,
                   overwrite=overwrite, traces=traces, fmt=fmt, quiet=quiet,
                   figures={"summary.png": summary_figure})
    click.echo(render(table3(df), "markdown", "3"))
    click.echo(f"wrote {out_dir}/episodes/ ({len(df)} rows), manifest.json, summary.png")


@main.command("estimate")
@click.argument("sweep_path", type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False))
@click.option("--event", default=None,
              help='The failure event: a boolean expression over a row\'s columns, e.g. '
                   '\'failure_cause == "collision_sv"\' or \'min_d_sv0 < 0.5\'.')
@click.option("--score", default=None, metavar="COLUMN",
              help="The continuous score that guides the adaptation (default: the column "
                   "of an event 'COLUMN < X').")
@click.option("--threshold", type=float, default=None, help="The score's failure threshold.")
@click.option("--direction", type=click.Choice(["above", "below"]), default=None,
              help="Failure-like above or below the threshold (default: from the event).")
@click.option("--rel-error", type=float, default=None,
              help="Stop at this relative half-width of the 95 % interval [0.2].")
@click.option("--budget", type=int, default=None,
              help="Closed-loop episodes per point and planner, adaptation included [20000].")
@click.option("--per-level", type=int, default=None, help="Episodes per adaptation level [500].")
@click.option("--batch", type=int, default=None, help="Episodes per estimation batch [500].")
@click.option("--alpha", type=float, default=None,
              help="Defensive weight of the nominal law; weights <= 1/alpha [0.1].")
@click.option("--block-steps", type=int, default=None,
              help="Steps per time block of the proposal's shifts [10].")
@click.option("--method",
              type=click.Choice(["auto", "splitting", "design", "ice", "ce", "axes",
                                 "subset-is", "subset"]),
              default=None,
              help="auto: a plain pilot chooses plain MC (the event is not rare) or "
                   "splitting, and says why (plain MC from its plain episodes when "
                   "splitting's interval is not validated); splitting: adaptive "
                   "multilevel splitting along the episode's time (clones of the episodes "
                   "closest to failure, branched "
                   "off where they passed the level); importance sampling adapted by design "
                   "points of a local linear fit, improved or plain cross-entropy, "
                   "cross-entropy of a mixture of one-column shifts (axes), or subset "
                   "simulation's levels (subset-is); or subset simulation alone, no weights "
                   "(subset) [auto].")
@click.option("--population", type=int, default=None,
              help="splitting: the episodes of each replicate's population [100].")
@click.option("--kill", type=float, default=None,
              help="splitting: the least share of the population killed an iteration [0.1].")
@click.option("--replicates", type=int, default=None,
              help="splitting: independent replicates, which give the interval [8].")
@click.option("--time-scaled/--no-time-scaled", "time_scaled", default=None,
              help="splitting: scale the score by how much it still rises from each step on, "
                   "as a pilot of --population episodes shows; its intervals are marked not "
                   "validated [off].")
@click.option("--executor", type=click.Choice(["serial", "process", "dask"]), default="process",
              show_default=True)
@click.option("--workers", type=click.IntRange(min=1), default=None)
@click.option("--scheduler", default=None, help="Address of an existing Dask scheduler.")
@click.option("--dask-local", type=click.IntRange(min=1), default=None)
@click.option("--dask-batch", type=click.IntRange(min=1), default=4, show_default=True)
@click.option("--resume", is_flag=True, help="Continue a killed estimate in --out.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out.")
@click.option("--json", "as_json", is_flag=True,
              help="End with one JSON object per (point, planner).")
@click.option("--quiet", is_flag=True)
@click.option("--progress", is_flag=True,
              help="A progress bar on stderr (episodes against the budget, ETA) even when "
                   "stderr is no terminal (it is shown on a terminal anyway; --quiet: none).")
@set_option
def estimate_cmd(sweep_path, out_dir, event, score, threshold, direction, rel_error, budget,
                 per_level, batch, alpha, block_steps, method, population, kill, replicates,
                 time_scaled, executor, workers, scheduler, dask_local, dask_batch, resume,
                 overwrite, as_json, quiet, progress, sets):
    """Estimate a rare failure event's probability (splitting along the episode's time,
    importance sampling adapted by cross-entropy or design points, or subset simulation)
    for every point and planner of SWEEP_PATH, into --out."""
    import math

    from mcjax.estimation import options_from, run_estimate, summaries
    from mcjax.sweep import load_sweep

    if scheduler or dask_local:
        executor = "dask"
    sw = load_sweep(sweep_path, None, _overrides(sets))
    opts = options_from(sw.estimate, {
        "event": event, "score": score, "threshold": threshold, "direction": direction,
        "rel_error": rel_error, "budget": budget, "per_level": per_level, "batch": batch,
        "alpha": alpha, "block_steps": block_steps, "method": method,
        "population": population, "kill": kill, "replicates": replicates,
        "time_scaled": time_scaled})
    results = run_estimate(sw, out_dir, opts, executor=executor, workers=workers,
                           scheduler=scheduler, dask_local=dask_local, dask_batch=dask_batch,
                           resume=resume, overwrite=overwrite, quiet=quiet,
                           progress=progress or sys.stderr.isatty())

    from mcjax.estimation import report_lines
    from mcjax.io import load, read_manifest

    man, df = read_manifest(out_dir), load(out_dir)  # read and verified once
    for line in report_lines(man, df):
        click.echo(line)
    click.echo(f"wrote {out_dir}/episodes/, manifest.json, estimate.png")
    if as_json:
        for obj in summaries(results):
            clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                     for k, v in obj.items()}
            click.echo(json.dumps(clean))


@main.command("report")
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("--format", "fmt", type=click.Choice(["markdown", "latex", "csv"]),
              default="markdown", show_default=True)
@click.option("--table", type=click.Choice(["3", "4"]), default="3", show_default=True)
@click.option("--compare", nargs=2, default=None, metavar="A B",
              help="Paired differences A - B on the same episodes.")
def report_cmd(out_dir, fmt, table, compare):
    """Print a study's Table III (or IV) with confidence intervals."""
    from pathlib import Path

    from mcjax.io import KINDS, OutputError, leftovers, load, read_manifest, unreadable
    from mcjax.stats import paired, render, table3, table4

    try:  # everything is read (and verified) before anything is printed
        man = read_manifest(out_dir) or {}
        if man.get("kind", "run") not in KINDS:
            raise OutputError(f"{out_dir!r}: its manifest names the kind {man['kind']!r}, "
                              "which this mcjax does not know")
        df = load(out_dir)
        notes = leftovers(out_dir)
    except OSError as e:
        raise unreadable(Path(out_dir), e) from None
    for line in notes:
        click.echo(line)
    status = man.get("status", "unknown")
    if man.get("kind") == "estimate":  # weighted rows: their own report, never Table III
        from mcjax.estimation import report_lines

        if compare or table != "3":
            raise ConfigError(f"{out_dir!r}: an estimate's rows are importance-weighted; "
                              "--table and --compare are for plain runs (mcjax run)")
        if status != "complete":
            click.echo(f"note: this estimate is not complete (status {status})")
        for line in report_lines(man, df):
            click.echo(line)
        return
    if df.empty:
        raise ConfigError(f"{out_dir!r}: no episode rows yet (status {status}); `mcjax run "
                          f"SWEEP --out {out_dir} --resume` continues the run")
    if status != "complete":
        total = man.get("counts", {}).get("total", "?")
        infra = man.get("infrastructure_failures") or []
        click.echo(f"note: this run is not complete (status {status}, "
                   f"{len(df)} of {total} episodes); the table covers the rows so far"
                   + (f"; {len(infra)} episodes lost to infrastructure failures (e.g. "
                      f"{infra[0]}), not counted as planner failures" if infra else ""))
    if compare:
        known = sorted(set(df["planner"]))
        for p in compare:
            if p not in known:
                raise ConfigError(f"--compare {p!r}: no such planner in this run "
                                  f"(it has {', '.join(known)})")
        if compare[0] == compare[1]:
            raise ConfigError(f"--compare {compare[0]!r} {compare[1]!r}: two different planners")
        click.echo(render(paired(df, *compare), fmt, "paired"))
        return
    t = table3(df) if table == "3" else table4(df)
    click.echo(render(t, fmt, table))


@main.group("bench")
def bench() -> None:
    """Benchmarks: figures measured side by side in one run."""


@bench.command("traffic")
@click.option("--episodes", type=click.IntRange(min=1), default=10_000, show_default=True)
@click.option("--loop-episodes", type=click.IntRange(min=1), default=20, show_default=True)
@click.option("--devices", type=click.IntRange(min=1), default=1, show_default=True,
              help="Split the batch over N host CPU devices (one thread each).")
@click.option("--closed-loop", type=click.IntRange(min=0), default=0, show_default=True,
              help="Episodes per planner to measure float32 storage's effect on metrics.")
@click.option("--json", "as_json", is_flag=True, help="End with one JSON line of the figures.")
@set_option
def bench_traffic_cmd(episodes, loop_episodes, devices, closed_loop, as_json, sets):
    """Batched traffic phase (sampling + bounds + 3 occupancy policies) vs a numpy loop."""
    if devices > 1:
        if "jax" in sys.modules:
            _fail("--devices must be set before JAX is imported")
        import os

        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={devices}")
    from mcjax.bench import bench_traffic

    cfg = load_config(None, _overrides(sets))
    r = bench_traffic(cfg, episodes, loop_episodes, closed_loop=closed_loop)
    click.echo(f"traffic phase: B={r['episodes']} episodes x K={r['steps']} steps, "
               f"{r['svs']} SVs, N={r['horizon']}, {r['devices']} device(s)")
    for label, rate in r["episode_steps_per_s"].items():
        click.echo(f"  {label:26s} {rate:12,d} episode-steps/s  "
                   f"(compile {r['compile_s'][label]:.2f} s)")
    click.echo(f"  per-episode numpy loop     {r['looped_episode_steps_per_s']:12,d} "
               f"episode-steps/s ({r['loop_episodes']} episodes, all policies)")
    click.echo(f"  ratio, all policies        {r['speedup']:12,.1f} x")
    for p, d in r.get("float32_max_metric_diff", {}).items():
        click.echo(f"  float32 storage, {p:9s} max |metric difference| {d:.2e}")
    if as_json:
        click.echo(json.dumps(r))


@bench.command("step")
@click.option("--episodes", type=click.IntRange(min=1), default=2, show_default=True)
@click.option("--planner", "planners", multiple=True,
              default=("proposed", "dmpc", "rmpc", "ia-bmpc"), show_default=True)
@click.option("--json", "as_json", is_flag=True, help="End with one JSON line of the figures.")
@click.option("--compare", "compare", multiple=True, metavar="KEY=VALUE",
              help="Also run every planner but the proposed one with this override, in the "
                   "same run (repeatable: one extra row per override).")
@set_option
def bench_step_cmd(episodes, planners, as_json, compare, sets):
    """Median / p95 wall time per closed-loop step: decision, NMPC, total; iterations."""
    from mcjax.bench import bench_step

    cfg = load_config(None, _overrides(sets))
    import os

    r = bench_step(cfg, planners, episodes, compare=_overrides(compare))
    click.echo(f"per-step wall time [ms], {episodes} episodes per planner ({cfg.variant} variant)"
               + (" -- MCJAX_CODEGEN=0: every row interpreted"
                  if os.environ.get("MCJAX_CODEGEN") == "0" else ""))
    click.echo(f"  {'planner':28s} {'decision med/p95':>18s} {'NMPC med/p95':>16s} "
               f"{'total med/p95':>16s} {'iter med':>9s}")
    for label, v in r.items():
        if "error" in v:
            click.echo(f"  {label:28s} unavailable: {v['error']}")
            continue
        d, m, t = v["decision_ms"], v["nmpc_ms"], v["total_ms"]
        ratio = v.get("interpreted_vs_compiled")
        click.echo(f"  {label:28s} {d['median']:8.3f} / {d['p95']:7.3f} "
                   f"{m['median']:7.2f} / {m['p95']:6.2f} {t['median']:7.2f} / {t['p95']:6.2f} "
                   f"{v['iterations']['median']:9.0f}"
                   + (f"   interpreted/compiled {ratio:.2f}x" if ratio else "")
                   + (f"   vs proposed mean {v['vs_proposed']['mean']:.1f}x "
                      f"p95 {v['vs_proposed']['p95']:.1f}x" if "vs_proposed" in v else ""))
    if as_json:
        click.echo(json.dumps(r))


@bench.command("sweep")
@click.option("--episodes", type=click.IntRange(min=1), default=24, show_default=True)
@click.option("--steps", type=click.IntRange(min=1), default=None,
              help="Planner steps per episode (default: the scenario's 51; a smoke test).")
@click.option("--no-dask", is_flag=True)
@click.option("--json", "as_json", is_flag=True, help="End with one JSON line of the figures.")
def bench_sweep_cmd(episodes, steps, no_dask, as_json):
    """The same small sweep with 1 and 2 workers (and Dask with 2): episodes/s, speed-ups."""
    from mcjax.bench import bench_sweep

    r = bench_sweep(episodes, not no_dask, steps)
    for k, v in r.items():
        if isinstance(v, dict):
            click.echo(f"  {k:16s} {v['episodes_per_s']:8.2f} episodes/s ({v['wall_s']} s, "
                       f"{v['episodes']} episodes)")
    click.echo(f"  2 workers vs 1: {r['speedup_2_workers']:.2f}x")
    if "dask_vs_process_2" in r:
        click.echo(f"  dask(2) vs process(2): {r['dask_vs_process_2']:.2f}x with 4 episodes per "
                   f"task, {r['dask_2_batch_1_vs_process_2']:.2f}x with 1 (cluster start/stop "
                   f"{r['dask_cluster_start_stop_s']} s, included)")
    click.echo(f"  first episode from a new process (warm caches): {r['first_episode_s']} s")
    if as_json:
        click.echo(json.dumps(r))



@main.command("export")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--format", "fmt", type=click.Choice(["commonroad"]), required=True,
              help="CommonRoad scenarios and solutions (needs the extra mcjax[commonroad]).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="A new folder (or an empty one) for the files.")
@click.option("--point", "points", multiple=True, metavar="P[,P...]",
              help="Sweep points (repeatable or a list; default: all).")
@click.option("--planner", "planners", multiple=True, metavar="NAME[,NAME...]",
              help="Planners (repeatable or a list; default: all).")
@click.option("--episode", "episodes", multiple=True, metavar="E[,E...]",
              help="Episode numbers (repeatable or a list; default: every episode).")
@click.option("--quiet", is_flag=True)
def export_cmd(run_dir, fmt, out_dir, points, planners, episodes, quiet):
    """Export episodes of the finished run RUN_DIR (mcjax run's --out): one CommonRoad
    scenario (road, SVs, the EV's planning problem) and one solution (the EV's driven
    trajectory) per episode, from the run's traces or replayed from its recorded inputs."""
    from mcjax.commonroad.export import export_run, parse_selector

    pts = parse_selector("--point", points)
    pls = parse_selector("--planner", planners, kind=str)
    eps = parse_selector("--episode", episodes)

    def progress(i, n):
        if not quiet:
            click.echo(f"  episode {i}/{n}", err=True)

    done, skipped = export_run(run_dir, out_dir, points=pts, planners=pls, episodes=eps,
                               progress=progress)
    for s in skipped:
        click.echo(f"skipped {s}")
    src = sorted({d.source for d in done})
    click.echo(f"wrote {out_dir}/: {len(done)} scenarios and solutions (states from "
               f"{' and '.join(src)}), export.json")

if __name__ == "__main__":  # pragma: no cover
    main()
