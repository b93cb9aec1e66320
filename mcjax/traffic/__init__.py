"""The JAX traffic side: SV behaviour models, sampling, online bounds, reachability and the
vmapped, jitted traffic phase of a study.

- :mod:`mcjax.traffic.models`: SV behaviour models as pure step functions (registry);
- :mod:`mcjax.traffic.policies`: occupancy policies as values (no JAX; the one list);
- :mod:`mcjax.traffic.sampling`: the inverse-CDF sampler, random initial states;
- :mod:`mcjax.traffic.bounds`: online acceleration bounds (Eq. 6-7);
- :mod:`mcjax.traffic.reachability`: reachable sets and occupancies (Eq. 8-9);
- :mod:`mcjax.traffic.phase`: the only place that vmaps and jits over episodes.

Importing this package imports no JAX (the names below load :mod:`mcjax.traffic.phase` on
first use), so JAX-free code may import :mod:`mcjax.traffic.policies`. Pool workers never
import JAX: a task carries its traffic as numpy arrays. Process-wide JAX settings: see
:mod:`mcjax.traffic._jax` (float64 is scoped to mcjax's calls; the compilation cache is
opt-in).
"""

from typing import Any

__all__ = ["POLICIES", "EpisodeTraffic", "TrafficSpec", "PhaseParams", "ScenarioParams",
           "phase_params", "check_indices", "episode_slice", "traffic_batch",
           "traffic_for_episodes", "traffic_from_record"]


def __getattr__(name: str) -> Any:
    if name == "POLICIES":
        from mcjax.traffic.policies import POLICIES

        return POLICIES
    if name in __all__:
        from mcjax.traffic import phase

        return getattr(phase, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
