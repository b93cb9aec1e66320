"""Figures of a study's episode rows (the ``mcjax run`` summary picture)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["summary_figure"]


def summary_figure(df: pd.DataFrame, path: str | Path) -> None:
    """Distributions of min d_sv{s} (every SV) and max |a| per planner, success rates in the
    title."""
    # a pyplot-free figure on its own Agg canvas: the program's backend is left alone
    from mcjax.plots import new_figure, save_figure
    from mcjax.stats import metrics3, with_outcome_columns

    df = with_outcome_columns(df)
    planners = list(dict.fromkeys(df["planner"]))
    metrics = [(m, f"min d(EV, SV{m.rsplit('sv', 1)[1]}) [m]" if m.startswith("min_d_sv")
                else "max |a| [m/s²]") for m in metrics3(df)]
    fig = new_figure(figsize=(4 * len(metrics), 3.6))
    axes = fig.subplots(1, len(metrics), squeeze=False)
    axes = axes[0]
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
