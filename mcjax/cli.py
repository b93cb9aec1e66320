"""The ``mcjax`` command line (click: subcommands, typed options and help for free)."""

from __future__ import annotations

import json
import sys

import click

from mcjax.config import ConfigError, load_config, parse_override, to_toml


def _overrides(sets: tuple[str, ...]) -> dict:
    out = {}
    for s in sets:
        k, v = parse_override(s)
        out[k] = v
    return out


def _fail(msg: str) -> None:
    click.echo(f"mcjax: error: {msg}", err=True)
    sys.exit(2)


class _Group(click.Group):
    """Turns configuration and input errors into one clear line and exit code 2."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except (ConfigError, FileNotFoundError) as e:
            _fail(str(e))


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
    cfg = load_config(path, _overrides(sets))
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

    from mcjax.montecarlo import traffic_batch

    cfg = load_config(path, _overrides(sets))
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


@main.group("bench")
def bench() -> None:
    """Benchmarks: figures measured side by side in one run."""


@bench.command("traffic")
@click.option("--episodes", type=click.IntRange(min=1), default=10_000, show_default=True)
@click.option("--loop-episodes", type=click.IntRange(min=1), default=20, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="End with one JSON line of the figures.")
@set_option
def bench_traffic_cmd(episodes, loop_episodes, as_json, sets):
    """Batched traffic phase (sampling + bounds + 3 occupancy policies) vs a numpy loop."""
    from mcjax.bench import bench_traffic

    cfg = load_config(None, _overrides(sets))
    r = bench_traffic(cfg, episodes, loop_episodes)
    click.echo(f"traffic phase: B={r['episodes']} episodes x K={r['steps']} steps, "
               f"{r['svs']} SVs, N={r['horizon']}, {r['policies']} policies, "
               f"{r['devices']} device(s)")
    click.echo(f"  compile            {r['compile_s']:10.2f} s")
    click.echo(f"  batched (jax)      {r['batched_episode_steps_per_s']:12,d} episode-steps/s "
               f"({r['batch_s']:.3f} s per batch)")
    click.echo(f"  per-episode loop   {r['looped_episode_steps_per_s']:12,d} episode-steps/s "
               f"({r['loop_episodes']} episodes)")
    click.echo(f"  ratio              {r['speedup']:12,.1f} x")
    if as_json:
        click.echo(json.dumps(r))


if __name__ == "__main__":  # pragma: no cover
    main()
