"""``mcjax export DIR --format commonroad --out FOLDER``: episodes of a finished run as
CommonRoad scenarios and solutions (docs/design.md §4.9).

Each selected episode's states come from the run's per-step traces where it has them
(``mcjax run --traces``: ``steps/``), or else from replaying the episode from its recorded
inputs the way ``mcjax episode --from`` does (:func:`mcjax.animate.recorded_episode`),
checked against the row the run recorded. Per episode, ``p{P}_{planner}_e{E}.xml`` (scenario
and planning problem) and ``p{P}_{planner}_e{E}_solution.xml`` (the EV's trajectory), plus
one ``export.json`` listing them with their provenance and sha256.

Output safety: every selector is checked and every episode's states are gathered before a
file is written; the files are written into a hidden folder beside FOLDER (each under a
temporary name, then renamed), read back with commonroad-io's reader and compared with the
states, and the folder is renamed to FOLDER only when all are complete. FOLDER must not
exist or be an empty folder; on any error nothing is left.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from mcjax.config import Config, ConfigError

__all__ = ["export_run", "parse_selector", "ExportedEpisode"]

INDEX = "export.json"


@dataclass(frozen=True)
class ExportedEpisode:
    point: int
    planner: str
    episode: int
    source: str  # "trace" or "replay"
    scenario: str  # file names inside the output folder
    solution: str


def parse_selector(option: str, values: Iterable[str], kind=int) -> list | None:
    """A repeatable option whose values may also be comma-separated lists (``--episode 1,2
    --episode 5``); None when not given. A value that is not a ``kind`` is a one-line
    error naming the option and the value."""
    out = []
    for v in values:
        for part in str(v).split(","):
            part = part.strip()
            if not part:
                raise ConfigError(f"{option} {v!r}: an empty entry in the list")
            if kind is int:
                try:
                    n = int(part)
                except ValueError:
                    raise ConfigError(f"{option} {part!r}: must be a whole number") from None
                if n < 0:
                    raise ConfigError(f"{option} {n}: must be >= 0")
                part = n
            if part not in out:
                out.append(part)
    return out or None


def _check_out(out: Path) -> None:
    if os.path.lexists(out):
        if not out.is_dir() or out.is_symlink():
            raise ConfigError(f"--out {str(out)!r}: exists and is not a folder; export writes "
                              "a new folder")
        if any(out.iterdir()):
            raise ConfigError(f"--out {str(out)!r}: exists and is not empty; export writes a "
                              "new folder (choose another name)")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise ConfigError(f"--out {str(out)!r}: its folder {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {str(out)!r}: its folder {str(parent)!r} is not writable")


def _point_config(manifest: dict, point: dict, planner: str, label: str) -> Config:
    """A point's config as the manifest records it, checked against its recorded hash."""
    from mcjax.config import config_hash, from_dict
    from mcjax.io import OutputError
    from mcjax.plugins import resolve_plugins

    cfg = from_dict(point["config"])
    if config_hash(cfg) != point.get("config_hash"):
        raise OutputError(f"{label!r}: point {point['point']}'s config does not match its "
                          "recorded hash (the manifest was edited, or this mcjax reads configs "
                          "differently)")
    return resolve_plugins(cfg, (planner,))


def _select(manifest: dict, rows, label: str, points, planners, episodes):
    """The (point, planner, episode) keys to export, every selector checked first."""
    sweep = manifest["sweep"]
    known_planners = list(sweep.get("planners", []))
    known_points = sorted(int(p["point"]) for p in manifest.get("points", []))
    n_ep = int(sweep.get("episodes", 0))
    for p in planners or ():
        if p not in known_planners:
            raise ConfigError(f"--planner {p!r}: not a planner of the run {label!r} (its "
                              f"planners: {', '.join(known_planners)})")
    for p in points or ():
        if p not in known_points:
            raise ConfigError(f"--point {p}: not a point of the run {label!r} (points "
                              f"0..{len(known_points) - 1})")
    for e in episodes or ():
        if not 0 <= e < n_ep:
            raise ConfigError(f"--episode {e}: the run {label!r} has episodes 0..{n_ep - 1}")
    explicit = episodes is not None
    keys, skipped = [], []
    for pt in points or known_points:
        for pl in planners or known_planners:
            for ep in episodes or range(n_ep):
                sel = rows[(rows["point"] == pt) & (rows["planner"] == pl)
                           & (rows["episode"] == ep)]
                if sel.empty or bool(sel.iloc[0].get("failed", False)):
                    why = "no row yet" if sel.empty else "did not run to its end"
                    if explicit:
                        raise ConfigError(f"--episode {ep}: {pl} episode {ep} (point {pt}) of "
                                          f"{label!r}: {why}; nothing to export")
                    skipped.append(f"{pl} episode {ep} (point {pt}): {why}")
                    continue
                keys.append((pt, pl, ep))
    if not keys:
        raise ConfigError(f"{label!r}: no episode to export"
                          + (f" ({skipped[0]})" if skipped else ""))
    return keys, skipped


def _gather(root: Path, manifest: dict, keys, label: str):
    """Each key's (cfg, EpisodeStates, source): from the traces, else replayed."""
    from mcjax.commonroad.scenario import EpisodeStates

    points = {int(p["point"]): p for p in manifest.get("points", [])}
    traces = {}
    if (root / "steps").is_dir():
        from mcjax.io import load_traces

        tr = load_traces(root, planner=sorted({k[1] for k in keys}),
                         episodes=sorted({k[2] for k in keys}),
                         points=sorted({k[0] for k in keys}))
        for key, g in tr.groupby(["point", "planner", "episode"], sort=False):
            traces[(int(key[0]), str(key[1]), int(key[2]))] = g.sort_values("k").reset_index(
                drop=True)
    out = {}
    for key in keys:
        pt, pl, ep = key
        if key in traces:
            cfg = _point_config(manifest, points[pt], pl, label)
            out[key] = (cfg, EpisodeStates.from_trace(traces[key], cfg), "trace")
        else:
            cfg, states = _replay(root, pt, pl, ep)
            out[key] = (cfg, states, "replay")
    return out


def _replay(root: Path, point: int, planner: str, episode: int):
    """An episode of the run replayed from its recorded inputs (as ``mcjax episode --from``),
    its metrics checked against the recorded row."""
    from mcjax.animate import recorded_episode, replay_mismatches
    from mcjax.commonroad.scenario import EpisodeStates
    from mcjax.episode import run_episode
    from mcjax.io import OutputError

    rec = recorded_episode(root, point, planner, episode)
    res = run_episode(rec.cfg, planner, rec.traffic, trace=True)
    bad = replay_mismatches(res.metrics, rec.row)
    if bad:
        raise OutputError(f"{str(root)!r} ({rec.label}): the replay of {planner} differs from "
                          f"the recorded row: {bad[0]}; the run was computed by "
                          f"{rec.provenance}; nothing written")
    return rec.cfg, EpisodeStates.from_trace(res.trace, rec.cfg)


def export_run(root: str | Path, out: str | Path, *, points: Sequence[int] | None = None,
               planners: Sequence[str] | None = None, episodes: Sequence[int] | None = None,
               progress=None) -> tuple[list[ExportedEpisode], list[str]]:
    """Export the selected episodes of the run in ``root`` (default: every episode of every
    point and planner) into the new folder ``out``. Returns the exported episodes and the
    episodes skipped (a default selection leaves out rows that did not run to their end).
    ``progress(i, n)`` is called after each episode is gathered."""
    from mcjax.commonroad import require
    from mcjax.commonroad.scenario import (
        Provenance,
        read_episode,
        state_mismatches,
        write_episode,
    )
    from mcjax.io import OutputError, file_sha256, load, read_run_manifest

    root, out = Path(root), Path(out)
    label = str(root)
    manifest = read_run_manifest(root, repr(label), "export reads")
    _check_out(out)
    rows = load(root)
    keys, skipped = _select(manifest, rows, label, points, planners, episodes)
    require()  # after the selectors' checks: those need no extra
    from mcjax.plugins import import_modules

    import_modules(tuple(manifest["sweep"].get("modules") or ()))
    gathered = _gather(root, manifest, keys, label)
    stage = out.resolve().parent / f".{out.name}.export-{secrets.token_hex(4)}"
    stage.mkdir()
    done: list[ExportedEpisode] = []
    by_point = {int(p["point"]): p for p in manifest.get("points", [])}
    try:
        index = []
        for i, key in enumerate(keys):
            pt, pl, ep = key
            cfg, states, source = gathered[key]
            prov = Provenance(str(manifest.get("mcjax", "?")),
                              str(by_point[pt].get("config_hash", "?")), int(cfg.run.seed),
                              pt, pl, ep, str(manifest["sweep"].get("name", "")),
                              str(manifest.get("git_commit") or "")[:12])
            stem = f"p{pt}_{pl}_e{ep}"
            scen, sol = write_episode(stage, stem, states, cfg, prov)
            bad = state_mismatches(*read_episode(scen, sol), states, cfg)
            if bad:
                raise OutputError(f"--out {str(out)!r}: {scen.name} read back differs from "
                                  f"the episode: {bad[0]}; nothing written")
            done.append(ExportedEpisode(pt, pl, ep, source, scen.name, sol.name))
            index.append({"point": pt, "planner": pl, "episode": ep, "states_from": source,
                          "scenario": scen.name, "scenario_sha256": file_sha256(scen),
                          "solution": sol.name, "solution_sha256": file_sha256(sol),
                          "source": prov.source})
            if progress is not None:
                progress(i + 1, len(keys))
        body = {"run": str(root.resolve()), "mcjax": manifest.get("mcjax"),
                "git_commit": manifest.get("git_commit"), "vehicle_model": "KS",
                "vehicle_type": "FORD_ESCORT", "episodes": index, "skipped": skipped}
        tmp = stage / f".{INDEX}.tmp"
        tmp.write_text(json.dumps(body, indent=1))
        os.replace(tmp, stage / INDEX)
        os.chmod(stage, 0o777 & ~_umask())
        os.rename(stage, out)  # an empty folder of that name is replaced, atomically
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)  # our own hidden folder, named above
        raise
    return done, skipped


def _umask() -> int:
    from mcjax.io import _UMASK

    return _UMASK
