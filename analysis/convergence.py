"""Fig. 9 (fig:SIM3_Change_Sample_Size): min d_sv{s} of every SV and max |a| (mean ± std) over
the initial information-set size |I_0|, log axis, success rate annotated; PNG and PDF.
`python analysis/convergence.py DIR [--out PREFIX]`."""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import mcjax  # noqa: E402
from mcjax.plots import save_figure  # noqa: E402
from mcjax.stats import metrics3  # noqa: E402

ap = argparse.ArgumentParser(description=__doc__)
ap.add_argument("out_dir")
ap.add_argument("--out", default=None,
                help="file prefix: writes PREFIX.png and PREFIX.pdf (default DIR/convergence); "
                     "a name ending in .svg/.png/.pdf writes that file only")
a = ap.parse_args()
df = mcjax.load(a.out_dir)
key = "estimation.initial_size"
if key not in df:
    raise SystemExit(f"{a.out_dir}: no '{key}' column (not a convergence sweep)")
g = df.groupby(key)
panels = [(m, f"min d(EV, SV{m.rsplit('sv', 1)[1]}) [m]" if m.startswith("min_d_sv")
           else "max |a| [m/s²]") for m in metrics3(df)]
fig, axes = plt.subplots(len(panels), 1, figsize=(7, 2.7 * len(panels)), sharex=True)
for ax, (m, label) in zip(axes, panels, strict=True):
    mean, std = g[m].mean(), g[m].std()
    ax.errorbar(mean.index, mean.values, yerr=std.values, marker="o", capsize=3)
    ax.set_xscale("log", base=2)
    ax.set_ylabel(label)
    ax.grid(alpha=0.3)
rate = g["success"].mean()
for x, r in rate.items():
    axes[0].annotate(f"{100 * r:.0f}%", (x, axes[0].get_ylim()[1]), fontsize=7, ha="center",
                     va="top")
axes[-1].set_xlabel("|I_0| (initial information-set size)")
fig.suptitle("proposed planner vs |I_0| (success rate annotated)", fontsize=10)
fig.tight_layout()
prefix = Path(a.out) if a.out else Path(a.out_dir) / "convergence"
files = [prefix] if prefix.suffix in (".svg", ".png", ".pdf") else [
    prefix.with_name(prefix.name + ext) for ext in (".png", ".pdf")]
for f in files:
    save_figure(fig, f)
print("wrote " + " and ".join(map(str, files)))
