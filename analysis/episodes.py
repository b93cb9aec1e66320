"""Episode pictures from a study's traces (run with --traces):
`python analysis/episodes.py DIR --episode I [--planner P] [--point K] [--out FILE.png]`."""

import argparse
import json
from pathlib import Path

from mcjax.config import from_dict
from mcjax.io import load_traces
from mcjax.plots import plot_episode, save_figure

ap = argparse.ArgumentParser(description=__doc__)
ap.add_argument("out_dir")
ap.add_argument("--episode", type=int, required=True)
ap.add_argument("--planner", default=None, help="default: every planner with traces")
ap.add_argument("--point", type=int, default=0)
ap.add_argument("--out", default=None)
a = ap.parse_args()
root = Path(a.out_dir)
manifest = json.loads((root / "manifest.json").read_text())
cfg = from_dict(manifest["points"][a.point]["config"])
planners = [a.planner] if a.planner else sorted(
    p.name.split("=", 1)[1] for p in (root / "steps").glob("planner=*"))
if not planners:
    raise SystemExit(f"{root}: no traces (run the study with --traces)")
for planner in planners:
    traces = load_traces(root, planner, a.point)
    if a.episode not in traces:
        raise SystemExit(f"{root}: no trace of {planner} episode {a.episode}")
    out = Path(a.out) if a.out and len(planners) == 1 else (
        root / f"episode_{planner}_{a.point}_{a.episode}.png")
    save_figure(plot_episode(traces[a.episode], cfg, f"{planner}, episode {a.episode}"), out)
    print(f"wrote {out}")
