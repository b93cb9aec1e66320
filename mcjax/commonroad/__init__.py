"""CommonRoad interchange (the optional extra ``mcjax[commonroad]``; docs/design.md §4.9).

- :mod:`mcjax.commonroad.scenario`: one episode as a CommonRoad scenario (the road's lanelets,
  the SVs as dynamic obstacles, the EV's planning problem) and the EV's driven trajectory as
  a CommonRoad solution; read back with commonroad-io's reader.
- :mod:`mcjax.commonroad.export`: ``mcjax export DIR --format commonroad --out FOLDER``.
- :mod:`mcjax.commonroad.crime`: the metric ``mcjax.commonroad.crime:criticality``
  (commonroad-crime's TTC, THW, headway and time-to-brake, and the drivability checker's
  collision verdict) for a sweep's ``metrics = [...]``.

Importing this package needs nothing beyond mcjax; :func:`require` is called where the
CommonRoad libraries are first needed and fails in one line saying how to install them.
"""

from __future__ import annotations

from mcjax.config import ConfigError

__all__ = ["require", "INSTALL_HINT", "MissingExtra"]

INSTALL_HINT = ("pip install 'mcjax[commonroad]' (in an environment of its own: "
                "`make venv-commonroad`, see the README)")


class MissingExtra(ConfigError):
    """A CommonRoad library of the extra is not installed."""


LIBRARIES = {"commonroad": "commonroad-io", "commonroad_dc": "commonroad-drivability-checker",
             "commonroad_crime": "commonroad-crime"}


def require(what: str = "--format commonroad", modules: tuple[str, ...] = ("commonroad",)
            ) -> None:
    """Import the extra's ``modules``, or raise :class:`MissingExtra` naming the missing
    library and how to install it."""
    for mod in modules:
        dist = LIBRARIES[mod]
        try:
            __import__(mod)
        except ImportError:
            raise MissingExtra(f"{what}: needs {dist}, which is not installed; "
                               f"{INSTALL_HINT}") from None
