"""mcjax: Monte-Carlo evaluation of uncertainty-aware forced-merging planners.

``mcjax.load(DIR)`` reads a study's episode rows as a pandas DataFrame. Importing mcjax does
not import JAX (process-pool workers never need it).
"""

__version__ = "0.1.0"
__all__ = ["load"]


def load(out_dir):
    """A study's episode rows (one per point, planner, episode) as a DataFrame."""
    from mcjax.io import load as _load

    return _load(out_dir)
