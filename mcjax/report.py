"""Figures of a study's episode rows (the ``mcjax run`` summary picture)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["summary_figure"]


def summary_figure(df: pd.DataFrame, path: str | Path) -> None:
    """Distributions of min d_sv0, min d_sv1 and max |a| per planner, success rate in titles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mcjax.plots import save_figure

    planners = list(dict.fromkeys(df["planner"]))
    metrics = [("min_d_sv0", "min d(EV, SV0) [m]"), ("min_d_sv1", "min d(EV, SV1) [m]"),
               ("max_abs_acc", "max |a| [m/s²]")]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, (m, label) in zip(axes, metrics, strict=True):
        data = []
        for p in planners:
            x = df.loc[df["planner"] == p, m].to_numpy(float) if m in df else np.array([])
            data.append(x[np.isfinite(x)])
        ax.boxplot([d if d.size else [np.nan] for d in data], tick_labels=planners)
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    rates = ", ".join(f"{p}: {100 * df.loc[df['planner'] == p, 'success'].astype(bool).mean():.0f}%"
                      for p in planners)
    fig.suptitle(f"success rate — {rates}  ({len(df)} episodes)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
