"""Studies as TOML files: a base config, planners, episodes, a master seed and swept
parameters (``grid``: cartesian product; ``zip``: paired lists) over dotted keys.

```toml
name = "my-study"
planners = ["proposed", "dmpc"]
episodes = 50
seed = 0                    # the master seed, i.e. base run.seed
metrics = ["mypkg.metrics:lateral_jerk"]   # extra metric columns (module:function)
[base]                      # any config field
variant = "paper"
[grid]                      # every combination
"decision.d_min_m" = [0.25, 0.5, 1.0]
[zip]                       # lists of equal length, varied together
"traffic.lead_acc_window_mps2" = [[0.9, 1.05], [0.5, 0.7]]
```

``seed`` is the base config's ``run.seed``; a grid or zip over ``run.seed`` gives each point
its own seed (replications with other traffic). Every point's config is built (and
validated) before any work starts. A grid value listed twice, or a zip combination listed
twice, is refused (it would run the same point twice); so is an empty sweep file.

``metrics`` imports and runs the named code in every process (it is as trusted as the sweep
file). The sweep file's folder is appended to ``sys.path`` (:attr:`Sweep.import_paths`), so a
metric module beside it is found without PYTHONPATH. A user metric's name must not already
be a column of the rows (a key, bookkeeping, swept-parameter or built-in metric column, see
:func:`mcjax.metrics.column_clash`), nor another user metric's.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcjax.config import (
    MAX_EPISODES,
    Config,
    ConfigError,
    apply_overrides,
    config_keys,
    from_dict,
    read_toml,
)
from mcjax.planners import planner_names
from mcjax.plugins import import_modules, plugin_keys, resolve_plugins, sv_model_names

__all__ = ["Sweep", "SweepPoint", "load_sweep", "input_files"]

_KEYS = {"name", "description", "planners", "episodes", "seed", "base", "grid", "zip",
         "metrics", "modules", "estimate"}


@dataclass(frozen=True)
class SweepPoint:
    index: int
    params: dict[str, Any]  # dotted key -> value of this point
    config: Config


@dataclass(frozen=True)
class Sweep:
    name: str
    planners: tuple[str, ...]
    episodes: int
    seed: int
    base: dict[str, Any] = field(default_factory=dict)
    grid: dict[str, list] = field(default_factory=dict)
    zip: dict[str, list] = field(default_factory=dict)
    description: str = ""
    metrics: tuple[str, ...] = ()  # user metrics, module:function
    # folders appended to sys.path before the metrics are imported, here and in every
    # worker: the sweep file's (empty for a sweep not read from a file). Not in to_dict: where
    # a sweep file lies does not shape the results, its metric modules' contents do, and a
    # resume compares those by content hash (mcjax.study.input_hashes); a sweep moved to
    # another folder resumes its run
    import_paths: tuple[str, ...] = ()
    # modules imported in every process before anything else (they register SV models,
    # metrics or planners defined beside the sweep)
    modules: tuple[str, ...] = ()
    # the registry names of ``metrics`` (resolved when the sweep loads)
    metric_names: tuple[str, ...] = ()
    # the ``[estimate]`` table: defaults of ``mcjax estimate`` (checked by mcjax.estimation)
    estimate: dict[str, Any] = field(default_factory=dict)

    def points(self) -> list[SweepPoint]:
        """All sweep points (grid x zip), each with its validated config."""
        g_keys = list(self.grid)
        z_keys = list(self.zip)
        z_len = len(next(iter(self.zip.values()))) if z_keys else 1
        out = []
        for combo in itertools.product(*(self.grid[k] for k in g_keys)):
            for zi in range(z_len):
                params = dict(zip(g_keys, combo, strict=True))
                params.update({k: self.zip[k][zi] for k in z_keys})
                data = apply_overrides(self.base, params)
                cfg = resolve_plugins(from_dict(data), self.planners, self.metric_names)
                out.append(SweepPoint(len(out), _hashable(params), cfg))
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description,
                "planners": list(self.planners), "episodes": self.episodes, "seed": self.seed,
                "base": self.base, "grid": self.grid, "zip": self.zip,
                "metrics": list(self.metrics), "modules": list(self.modules),
                **({"estimate": self.estimate} if self.estimate else {})}


def _hashable(params: dict[str, Any]) -> dict[str, Any]:
    return {k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in params.items()}


def _repeated(values: list) -> tuple[int, int] | None:
    """The positions (i, j), i < j, of the first value equal to an earlier one, or None.
    Compared with ``==`` (list values are unhashable; the lists are short)."""
    for j, v in enumerate(values):
        for i in range(j):
            if values[i] == v:
                return i, j
    return None


def from_data(raw: dict[str, Any], source: str = "sweep",
              import_paths: tuple[str, ...] = ()) -> Sweep:
    """A validated sweep from the data of a sweep file (``source`` names it; the default
    name is its stem). ``import_paths``: folders to import user metrics from."""
    for k in raw:
        if k not in _KEYS:
            raise ConfigError(f"{k} = {raw[k]!r}: unknown sweep key (known: {sorted(_KEYS)})")
    modules = raw.get("modules", [])
    if not isinstance(modules, list) or not all(isinstance(m, str) and m for m in modules):
        raise ConfigError(f"modules = {modules!r}: must be a list of module names")
    import_modules(modules, import_paths)  # they may register planners, models, metrics
    planners = raw.get("planners", ["proposed", "dmpc", "rmpc"])
    if not isinstance(planners, list) or not planners:
        raise ConfigError(f"planners = {planners!r}: must be a non-empty list")
    known = planner_names()
    for p in planners:
        if not isinstance(p, str) or p not in known:
            raise ConfigError(f"planners = {p!r}: unknown planner (known: {', '.join(known)})")
    dup = sorted({p for p in planners if planners.count(p) > 1})
    if dup:
        raise ConfigError(f"planners = {planners!r}: {dup[0]!r} is listed twice")
    episodes = raw.get("episodes", 10)
    if (not isinstance(episodes, int) or isinstance(episodes, bool)
            or not 1 <= episodes <= MAX_EPISODES):
        raise ConfigError(f"episodes = {episodes!r}: must be an integer in 1..{MAX_EPISODES}")
    base = raw.get("base", {})
    if not isinstance(base, dict):
        raise ConfigError(f"base = {base!r}: must be a table")
    # ``seed`` is sugar for base run.seed; both given and different is a contradiction
    base_seed = base.get("run", {}).get("seed") if isinstance(base.get("run"), dict) else None
    base_seed = base.get("run.seed", base_seed)
    seed = raw.get("seed", base_seed if base_seed is not None else 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"seed = {seed!r}: must be an integer >= 0")
    if base_seed is not None and base_seed != seed:
        raise ConfigError(f"seed = {seed!r}: contradicts base run.seed = {base_seed!r} (give one)")
    base = apply_overrides(base, {"run.seed": seed})
    metrics = raw.get("metrics", [])
    if not isinstance(metrics, list) or not all(isinstance(m, str) for m in metrics):
        raise ConfigError(f"metrics = {metrics!r}: must be a list of 'module:function' strings")
    for table in ("grid", "zip"):
        t = raw.get(table, {})
        if not isinstance(t, dict):
            raise ConfigError(f"{table} = {t!r}: must be a table of dotted keys")
        for k, v in t.items():
            if not isinstance(v, list) or not v:
                raise ConfigError(f"{table}.{k} = {v!r}: must be a non-empty list of values")
            rep = _repeated(v) if table == "grid" else None
            if rep:
                raise ConfigError(f"grid.{k} = {v!r}: {v[rep[1]]!r} is listed twice (the same "
                                  "sweep point would run twice; remove one)")
    z = raw.get("zip", {})
    lens = {len(v) for v in z.values()}
    if len(lens) > 1:
        raise ConfigError(f"zip = {z!r}: all lists must have the same length")
    # a value repeated within one zip list is another combination; the same combination
    # twice is the same point twice
    combos = [dict(zip(z, c, strict=True)) for c in zip(*z.values(), strict=True)]
    rep = _repeated(combos)
    if rep:
        raise ConfigError(f"zip = {combos[rep[1]]!r}: this combination is listed twice (at "
                          f"positions {rep[0]} and {rep[1]}; the same sweep point would run "
                          "twice; remove one)")
    both = sorted(set(raw.get("grid", {})) & set(z))
    if both:
        raise ConfigError(f"{both[0]} = {z[both[0]]!r}: swept in both grid and zip (choose one)")
    est = raw.get("estimate", {})
    if not isinstance(est, dict):
        raise ConfigError(f"estimate = {est!r}: must be a table (the options of mcjax estimate)")
    sw = Sweep(name=str(raw.get("name", Path(source).stem)), planners=tuple(planners),
               episodes=episodes, seed=seed, base=base, grid=raw.get("grid", {}), zip=z,
               description=str(raw.get("description", "")), metrics=tuple(metrics),
               import_paths=tuple(import_paths), modules=tuple(modules), estimate=est)
    from mcjax.distribution import load_distribution, read_values
    from mcjax.metrics import add_import_paths, column_clash, resolve_metric

    add_import_paths(sw.import_paths)
    swept = {*sw.grid, *sw.zip}
    names: dict[str, str] = {}
    for m in sw.metrics:  # importable now, not in the middle of the run
        name = resolve_metric(m)
        if name in names:  # one registry entry, so one of the two would silently vanish
            raise ConfigError(f"metrics = {m!r}: " + (
                "is listed twice" if names[name] == m else
                f"registers the name {name!r}, as {names[name]!r} does (rename one)"))
        why = ("is a swept parameter's column" if name in swept else column_clash(name))
        if why:  # its column would replace that one in every row
            raise ConfigError(f"metrics = {m!r}: its name {name!r} {why} (rename the metric)")
        names[name] = m
    sw = dataclasses.replace(sw, metric_names=tuple(names))
    known = _config_keys() | plugin_keys(sw.planners, sw.metric_names, sv_model_names())
    for key in (*sw.grid, *sw.zip):  # a bare sweep key must be a config field
        if key not in known:
            raise ConfigError(f"{key}: unknown config key in grid/zip (nor a declared "
                              "parameter of a planner, metric or SV model of this sweep)")
    points = sw.points()  # validates every point now, before any work starts
    _probe_metrics(sw, points[0].config, swept)
    seen: set = set()
    for pt in points:
        if pt.config.distribution not in seen:  # and every distribution file it names
            load_distribution(pt.config.distribution)
            seen.add(pt.config.distribution)
        for key, path in input_files(pt.config).items():  # and every sample of a draw
            if (key, path) not in seen and key.startswith("scenario.random"):
                read_values(path, key)
                seen.add((key, path))
    return sw


def _probe_metrics(sw: Sweep, cfg: Config, swept: set[str]) -> None:
    """A user metric's returned columns (:func:`mcjax.metrics.probe_columns`) refused now if
    one is already taken (a key, bookkeeping, weight, swept-parameter or built-in column, or
    another user metric's): not after the episodes ran."""
    from mcjax.metrics import column_clash, probe_columns

    owner: dict[str, str] = {}
    for spec, name in zip(sw.metrics, sw.metric_names, strict=True):
        for col in probe_columns(name, cfg) or ():
            why = ("is a swept parameter's column" if col in swept else
                   f"is also a column of metric {owner[col]!r}" if col in owner else
                   column_clash(col))
            if why:
                raise ConfigError(f"metrics = {spec!r}: returns a column {col[:80]!r} that {why} "
                                  "(rename the column)")
            owner[col] = name


def input_files(cfg: Config) -> dict[str, str]:
    """Every file a point's config reads, by dotted key (distribution, empirical draws)."""
    out = {"distribution": cfg.distribution.path} if cfg.distribution.path else {}
    r = cfg.scenario.random
    for name in ("ev_x_m", "ev_v_mps", "sv_x_m", "sv_v_mps"):
        d = getattr(r, name)
        if d.dist == "empirical":
            out[f"scenario.random.{name}"] = d.path
    return out


def _config_keys() -> set[str]:
    return set(config_keys())


def load_sweep(path: str | Path, episodes: int | None = None,
               overrides: dict[str, Any] | None = None) -> Sweep:
    """Read and validate a sweep file; ``episodes`` and dotted ``overrides`` of the base
    config (e.g. from ``--set``) apply on top."""
    raw = read_toml(path)
    if not raw:  # a truncated or wrong file must not run the full default study
        raise ConfigError(f"sweep file {str(path)!r}: empty; name at least planners and "
                          'episodes (e.g. planners = ["proposed"] and episodes = 10)')
    if episodes is not None:
        raw["episodes"] = episodes
    if overrides:
        raw["base"] = apply_overrides(raw.get("base", {}), overrides)
        if "run.seed" in overrides:  # --set run.seed wins over the file's seed
            raw["seed"] = overrides["run.seed"]
    return from_data(raw, str(path), (str(Path(path).resolve().parent),))
