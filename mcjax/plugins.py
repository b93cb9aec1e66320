"""Extension points found without editing mcjax: installed packages advertise planners and
SV models through the entry-point groups ``mcjax.planners`` and ``mcjax.sv_models``; a sweep
names user metrics by ``module:function`` (:mod:`mcjax.metrics`).

An entry point of ``mcjax.planners`` loads to a :class:`mcjax.planners.PlannerSpec` (or a
list of them), one of ``mcjax.sv_models`` to a :class:`mcjax.traffic.models.SVModel`;
loading it registers it. Names are known without importing anything heavy (this module
imports neither JAX nor CasADi), so that configs can be validated anywhere.
"""

from __future__ import annotations

import functools
import importlib.metadata as md
import logging

__all__ = ["entry_point_names", "load_entry_points", "sv_model_names", "note_sv_model",
           "BUILTIN_SV_MODELS"]

log = logging.getLogger("mcjax")

BUILTIN_SV_MODELS = ("highd_leader", "highd_follower", "idm")
_RUNTIME_SV_MODELS: set[str] = set()
_LOADED: set[str] = set()


@functools.cache
def _entry_points(group: str) -> tuple[md.EntryPoint, ...]:
    return tuple(md.entry_points(group=group))


def entry_point_names(group: str) -> tuple[str, ...]:
    return tuple(ep.name for ep in _entry_points(group))


def load_entry_points(group: str) -> None:
    """Load (and so register) every entry point of ``group``, once per process. A broken
    plugin is reported and skipped, never a crash of mcjax."""
    if group in _LOADED:
        return
    _LOADED.add(group)
    for ep in _entry_points(group):
        try:
            obj = ep.load()
        except Exception as e:  # noqa: BLE001 - a third-party package
            log.warning("entry point %s = %s (group %s) failed to load: %s: %s", ep.name,
                        ep.value, group, type(e).__name__, e)
            continue
        _register(group, obj)


def _register(group: str, obj) -> None:
    items = obj() if callable(obj) and not hasattr(obj, "name") else obj
    for item in items if isinstance(items, (list, tuple)) else [items]:
        if group == "mcjax.planners":
            from mcjax.planners import register_planner

            register_planner(item)
        else:
            from mcjax.traffic.models import register_sv_model

            register_sv_model(item)


def note_sv_model(name: str) -> None:
    """An SV model registered at run time (by :func:`mcjax.traffic.models.register_sv_model`)."""
    _RUNTIME_SV_MODELS.add(name)


def sv_model_names() -> tuple[str, ...]:
    """Every SV model name a config may use: built in, registered, or advertised by an
    installed package."""
    return tuple(dict.fromkeys([*BUILTIN_SV_MODELS, *sorted(_RUNTIME_SV_MODELS),
                                *entry_point_names("mcjax.sv_models")]))
