"""The JAX traffic side: SV behaviour models, sampling, online bounds, reachability and the
vmapped, jitted traffic phase of a study.

- :mod:`mcjax.traffic.models`: SV behaviour models as pure step functions (registry);
- :mod:`mcjax.traffic.sampling`: the inverse-CDF sampler, random initial states;
- :mod:`mcjax.traffic.bounds`: online acceleration bounds (Eq. 6-7);
- :mod:`mcjax.traffic.reachability`: reachable sets and occupancies (Eq. 8-9);
- :mod:`mcjax.traffic.phase`: the only place that vmaps and jits over episodes.

Pool workers never import this package: a task carries its traffic as numpy arrays.
"""

from mcjax.traffic.phase import (
    POLICIES,
    EpisodeTraffic,
    TrafficSpec,
    check_indices,
    episode_slice,
    traffic_batch,
    traffic_for_episodes,
    traffic_from_record,
)

__all__ = ["POLICIES", "EpisodeTraffic", "TrafficSpec", "check_indices", "episode_slice",
           "traffic_batch", "traffic_for_episodes", "traffic_from_record"]
