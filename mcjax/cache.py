"""On-disk caches of compiled code, under the user's cache folder (``$MCJAX_CACHE_DIR``,
else ``$XDG_CACHE_HOME/mcjax``, else ``~/.cache/mcjax``); ``MCJAX_CACHE_DIR=off`` disables
them.

JAX's persistent compilation cache lives in ``jax/``: it is keyed by a hash of the
computation and safe with concurrent processes (entries are written atomically). It is a
process-wide JAX setting that JAX offers no way to scope (it is initialised once per process
and then serves every later compilation, the user's own too), so mcjax never turns it on
behind a program's back: :func:`enable_jax_cache` is opt-in, for entry points. The mcjax
command line opts in for its own process (:func:`use_jax_cache_if_cli`, which the traffic
phase's entry points call: the traffic batch compiles in seconds and loads in
milliseconds); a program importing mcjax keeps JAX's settings as it set them.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["cache_dir", "enable_jax_cache", "is_cli_process", "use_jax_cache_if_cli"]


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
    """Point JAX's persistent compilation cache at mcjax's cache folder, every compilation
    cached. Process-wide (every later JAX compilation of the process uses it): call it from
    an entry point, never from library code. Idempotent; a no-op with
    ``MCJAX_CACHE_DIR=off``."""
    d = cache_dir("jax")
    if d is None:
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def is_cli_process() -> bool:
    """Whether this process is the mcjax command line (``mcjax ...`` or
    ``python -m mcjax.cli``), the one program whose JAX settings are mcjax's own."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    if spec is not None and spec.name == "mcjax.cli":
        return True
    entry = sys.modules.get("mcjax.entry")
    return entry is not None and getattr(main, "main", None) is getattr(entry, "main", None)


def use_jax_cache_if_cli() -> None:
    """:func:`enable_jax_cache` in the mcjax command line's process only (once)."""
    global _CLI_DONE
    if not _CLI_DONE and is_cli_process():
        enable_jax_cache()
    _CLI_DONE = True


_CLI_DONE = False
