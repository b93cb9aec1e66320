"""mcjax: Monte-Carlo evaluation of uncertainty-aware forced-merging planners.

``mcjax.load(DIR)`` reads a study's episode rows as a pandas DataFrame,
``mcjax.load_traces(DIR, planner=..., episodes=...)`` its per-step traces. Importing mcjax does
not import JAX (process-pool workers never need it).
"""

__version__ = "0.1.0"
__all__ = ["load", "load_traces"]


def load(out_dir):
    """A study's episode rows (one per point, planner, episode) as a DataFrame."""
    from mcjax.io import load as _load

    return _load(out_dir)


def load_traces(out_dir, planner=None, episodes=None, points=None, columns=None):
    """A study's per-step traces (``--traces``), one row per (point, planner, episode, k),
    filtered by planner / episodes / points (pushed down to pyarrow)."""
    from mcjax.io import load_traces as _load_traces

    return _load_traces(out_dir, planner, episodes, points, columns)
