"""Extension points found without editing mcjax: installed packages advertise planners and
SV models through the entry-point groups ``mcjax.planners`` and ``mcjax.sv_models``; a sweep
names user metrics by ``module:function`` (:mod:`mcjax.metrics`).

An entry point of ``mcjax.planners`` loads to a :class:`mcjax.planners.PlannerSpec` (or a
list of them), one of ``mcjax.sv_models`` to a :class:`mcjax.traffic.models.SVModel`;
loading it registers it. Names are known without importing anything heavy (this module
imports neither JAX nor CasADi), so that configs can be validated anywhere.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib.metadata as md
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from mcjax.stop import users_interrupt

__all__ = ["entry_point_names", "load_entry_points", "sv_model_names", "note_sv_model",
           "BUILTIN_SV_MODELS", "Param", "validate_table", "table_defaults", "resolve_plugins",
           "plugin_keys", "plugin_provenance", "import_modules"]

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
        except BaseException as e:  # noqa: BLE001 - a third-party package may even exit
            if users_interrupt(e):
                raise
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


# ----------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class Param:
    """One declared parameter of a plugin: its default, what it is, and optional bounds.
    The type is the default's (float, int, bool, str, or a tuple of one of them) unless
    given. A plain default in a declaration means ``Param(default)``."""

    default: Any
    doc: str = ""
    type: Any = None
    min: float | None = None
    max: float | None = None

    def kind(self) -> Any:
        if self.type is not None:
            return self.type
        d = self.default
        if isinstance(d, (list, tuple)):
            inner = type(d[0]) if d else float
            return tuple[inner, ...]
        return type(d)


def _param(p: Any) -> Param:
    return p if isinstance(p, Param) else Param(p)


def table_defaults(decl: Mapping[str, Any]) -> dict[str, Any]:
    """The defaults of a declared parameter table (lists as tuples)."""
    out = {}
    for k, p in decl.items():
        d = _param(p).default
        out[k] = tuple(d) if isinstance(d, list) else d
    return out


def validate_table(prefix: str, decl: Mapping[str, Any], given: Mapping[str, Any],
                   what: str) -> dict[str, Any]:
    """``given`` checked against the declaration, with the defaults filled in; an unknown
    parameter or a wrong value is a one-line :class:`ConfigError` naming ``prefix.key``."""
    from mcjax.config import ConfigError, _coerce

    for k, v in given.items():
        if k not in decl:
            known = ", ".join(sorted(decl)) or "none"
            raise ConfigError(f"{prefix}.{k} = {v!r}: unknown parameter of {what} "
                              f"(its parameters: {known})")
    out = {}
    for k, p in decl.items():
        p = _param(p)
        v = given.get(k, p.default)
        key = f"{prefix}.{k}"
        kind = p.kind()
        v = _coerce(key, kind, list(v) if isinstance(v, tuple) else v)
        for x in v if isinstance(v, tuple) else (v,):
            if isinstance(x, (int, float)) and not isinstance(x, bool):
                if p.min is not None and x < p.min:
                    raise ConfigError(f"{key} = {v!r}: must be >= {p.min}")
                if p.max is not None and x > p.max:
                    raise ConfigError(f"{key} = {v!r}: must be <= {p.max}")
        out[k] = v
    return out


def plugin_keys(planners: Sequence[str] = (), metrics: Sequence[str] = (),
                models: Sequence[str] = ()) -> set[str]:
    """The dotted keys of the declared parameters of these plugins (sweepable like any
    config key)."""
    from mcjax.metrics import declared_params
    from mcjax.planners import get_spec
    from mcjax.traffic.models import sv_model

    keys = {f"{p}.{k}" for p in planners for k in get_spec(p).params}
    keys |= {f"{m}.{k}" for m in metrics for k in declared_params(m)}
    for name in models:
        with contextlib.suppress(KeyError):
            keys |= {f"traffic.model_params.{name}.{k}" for k in sv_model(name).table}
    return keys


def resolve_plugins(cfg, planners: Sequence[str] = (), metrics: Sequence[str] = ()):
    """Check ``cfg``'s plugin tables against what the plugins of this run declare and fill
    in their defaults; done once, in the main process, when a sweep or a command line is
    loaded (workers rebuild the resolved config without any registry). Also checks that
    every name in ``traffic.models`` is a known SV model."""
    from mcjax.config import ConfigError, Tables
    from mcjax.metrics import declared_params
    from mcjax.planners import get_spec
    from mcjax.traffic.models import model_names, sv_model

    given = {n: dict(t) for n, t in cfg.plugins.items()}
    resolved: dict[str, dict[str, Any]] = {}
    owners = [(p, f"planner {p!r}", get_spec(p).params) for p in planners]
    owners += [(m, f"metric {m!r}", declared_params(m)) for m in metrics]
    for name, what, decl in owners:
        table = given.pop(name, {})
        if decl:
            resolved[name] = validate_table(name, decl, table, what)
        elif table:
            k = next(iter(table))
            raise ConfigError(f"{name}.{k} = {table[k]!r}: {what} declares no parameters")
    for name, table in given.items():
        k = next(iter(table), "")
        owners_known = ", ".join(n for n, _, d in owners if d) or "none in this run"
        raise ConfigError(f"{name}.{k} = {table.get(k)!r}: unknown config key (no config "
                          f"section {name!r}, and no planner or metric of this run of that "
                          f"name has parameters: {owners_known})")
    models: dict[str, dict[str, Any]] = {}
    used = model_names(cfg)
    for name in dict.fromkeys([*used, *cfg.traffic.model_params]):
        try:
            model = sv_model(name)
        except KeyError:
            key = "traffic.models" if name in used else f"traffic.model_params.{name}"
            value = list(cfg.traffic.models) if name in used else dict(
                cfg.traffic.model_params[name])
            raise ConfigError(f"{key} = {value!r}: SV model {name!r} unknown (known: "
                              f"{', '.join(sv_model_names())})") from None
        table = dict(cfg.traffic.model_params.get(name, {}))
        if model.table:
            models[name] = validate_table(f"traffic.model_params.{name}", model.table, table,
                                          f"SV model {name!r}")
        elif table:
            k = next(iter(table))
            raise ConfigError(f"traffic.model_params.{name}.{k} = {table[k]!r}: SV model "
                              f"{name!r} declares no parameters")
    traffic = dataclasses.replace(cfg.traffic, model_params=Tables(models,
                                                                   "traffic.model_params"))
    return dataclasses.replace(cfg, plugins=Tables(resolved), traffic=traffic,
                               apply_preset=False)


# ----------------------------------------------------------------------------- provenance


def _code_of(module: str, obj: Any = None) -> dict[str, Any]:
    """The distribution, version and code hash of a plugin's module: the whole top-level
    package when it is one, else the module's own file; for code with no file (a notebook
    cell, standard input) the plugin's own source or bytecode."""
    import hashlib
    import sys
    from pathlib import Path

    top = module.split(".")[0]
    dist = version = None
    with contextlib.suppress(Exception):
        names = md.packages_distributions().get(top) or []
        if names:
            dist, version = names[0], md.version(names[0])
    pkg, mod = sys.modules.get(top), sys.modules.get(module)
    if pkg is not None and getattr(pkg, "__path__", None):
        root = Path(list(pkg.__path__)[0])
        files = sorted(f for f in root.rglob("*.py") if "__pycache__" not in f.parts)
    else:
        root = None
        src = getattr(mod, "__file__", None)
        files = [Path(src)] if src else []
    files = [f for f in files if f.is_file()]
    h = hashlib.sha256()
    for f in files:
        h.update(str(f.relative_to(root) if root else f.name).encode())
        h.update(f.read_bytes())
    if not files and obj is not None:
        import inspect

        try:
            h.update(inspect.getsource(obj).encode())
        except (OSError, TypeError):
            code = getattr(obj, "__code__", None) or getattr(
                getattr(obj, "__init__", None), "__code__", None)
            if code is None:
                return {"module": module, "distribution": dist, "version": version,
                        "sha256": "unknown"}
            h.update(code.co_code + repr(code.co_consts).encode())
        files = [obj]
    return {"module": module, "distribution": dist, "version": version,
            "sha256": h.hexdigest() if files else "unknown"}


def plugin_provenance(planners: Sequence[str] = (), metrics: Sequence[str] = (),
                      models: Sequence[str] = (), modules: Sequence[str] = ()
                      ) -> dict[str, dict[str, Any]]:
    """For each plugin a run uses that is not part of mcjax: its module, distribution,
    version and code hash (recorded in the manifest; a resume refuses a change)."""
    from mcjax.metrics import _REGISTRY
    from mcjax.planners import get_spec
    from mcjax.traffic.models import sv_model

    found = [(f"planner {p}", get_spec(p).build) for p in planners]
    found += [(f"metric {m}", _REGISTRY[m]) for m in metrics if m in _REGISTRY]
    for name in models:
        with contextlib.suppress(KeyError):
            found.append((f"SV model {name}", sv_model(name).accel))
    out = {f"module {m}": _code_of(m) for m in modules}
    for label, obj in found:
        mod = getattr(obj, "__module__", None) or "?"
        if mod.split(".")[0] != "mcjax":  # mcjax's own: its code fingerprint
            out[label] = _code_of(mod, obj)
    return out


def import_modules(modules: Sequence[str], paths: Sequence[str] = ()) -> None:
    """Import a sweep's ``modules`` (they register SV models, metrics or planners), with
    ``paths`` (the sweep file's folder) on the import path; a failure is one line."""
    import importlib
    import sys

    from mcjax.config import ConfigError

    for p in paths:
        if p not in sys.path:
            sys.path.append(p)
    for m in modules:
        try:
            importlib.import_module(m)
        except BaseException as e:  # noqa: BLE001 - the user's module may raise anything
            if users_interrupt(e):  # the user's Ctrl-C goes on; SystemExit etc. are its own
                raise
            msg = " ".join(str(e).split())[:300]
            raise ConfigError(f"modules = {m!r}: cannot import ({type(e).__name__}: {msg})"
                              ) from None
