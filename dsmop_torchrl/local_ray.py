"""A local Ray instance that lives on the loopback interface only.

Ray advertises (and binds) its node on the first network interface's address; in single-node mode
it uses 127.0.0.1. The switch is ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, read when ray is imported,
but torchrl imports ray before a caller can set it, so :func:`loopback_only` also sets the flag Ray's
node-address lookup reads at call time. Call it just before ``ray.init`` of a local instance (never
before joining a cluster: the driver would advertise 127.0.0.1 to the other nodes).
"""
from __future__ import annotations

import os


def loopback_only() -> None:
    """Make the next local ``ray.init`` bind and advertise 127.0.0.1 (and send no usage stats)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    from ray._private import ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False
