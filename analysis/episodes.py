"""Episode pictures from a study's traces (run with --traces):
`python analysis/episodes.py DIR --episode I [--planner P] [--point K] [--out FILE.png]`."""

import argparse
from pathlib import Path

import mcjax
from mcjax.config import from_dict
from mcjax.io import read_manifest
from mcjax.plots import plot_episode, save_figure

ap = argparse.ArgumentParser(description=__doc__)
ap.add_argument("out_dir")
ap.add_argument("--episode", type=int, required=True)
ap.add_argument("--planner", default=None, help="default: every planner with traces")
ap.add_argument("--point", type=int, default=0)
ap.add_argument("--out", default=None)
a = ap.parse_args()
root = Path(a.out_dir)
manifest = read_manifest(root)
if manifest is None:
    raise SystemExit(f"{root}: not an mcjax output directory")
cfg = from_dict(manifest["points"][a.point]["config"])
traces = mcjax.load_traces(root, planner=a.planner, episodes=[a.episode], points=[a.point])
if traces.empty:
    raise SystemExit(f"{root}: no trace of episode {a.episode} at point {a.point}"
                     f"{f' for {a.planner}' if a.planner else ''} (run with --traces)")
planners = sorted(set(traces["planner"]))
for planner in planners:
    tr = traces[traces["planner"] == planner].drop(columns=["point", "planner", "episode"])
    out = Path(a.out) if a.out and len(planners) == 1 else (
        root / f"episode_{planner}_{a.point}_{a.episode}.png")
    save_figure(plot_episode(tr.reset_index(drop=True), cfg, f"{planner}, episode {a.episode}"),
                out)
    print(f"wrote {out}")
