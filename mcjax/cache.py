"""On-disk caches of compiled code, under the user's cache folder (``$MCJAX_CACHE_DIR``,
else ``$XDG_CACHE_HOME/mcjax``, else ``~/.cache/mcjax``); ``MCJAX_CACHE_DIR=off`` disables
them. JAX's persistent compilation cache lives in ``jax/``: it is keyed by a hash of the
computation and safe with concurrent processes (entries are written atomically)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir", "enable_jax_cache"]


def cache_dir(kind: str) -> Path | None:
    """The cache directory of ``kind`` (created), or None when caching is off or the folder
    cannot be created."""
    root = os.environ.get("MCJAX_CACHE_DIR")
    if root == "off":
        return None
    if not root:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
        root = os.path.join(base, "mcjax")
    d = Path(root) / kind
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return d


def enable_jax_cache() -> None:
    """Point JAX's persistent compilation cache at mcjax's cache folder (every compilation
    cached: the traffic phase compiles in seconds, loads in milliseconds)."""
    d = cache_dir("jax")
    if d is None:
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
