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


#: seconds a Ray address has to accept a TCP connection before it counts as unreachable
CONNECT_TIMEOUT_S = 5.0


def ray_endpoint(address: str) -> tuple[str, int]:
    """``(host, port)`` of a Ray address: ``host:port``, ``ray://host:port`` (Ray Client; port 10001 if
    none), or ``auto`` (``RAY_ADDRESS``, else the cluster ``ray start`` started on this machine, as
    ``ray.init`` resolves it). ``ValueError`` naming the address when it has no such form, or when
    ``auto`` finds no cluster."""
    if not isinstance(address, str) or not address.strip():
        raise ValueError(f"a Ray address must be a non-empty string, got {address!r}")
    given = address
    if address == "auto":
        from ray._private.services import get_ray_address_from_environment

        try:
            address = get_ray_address_from_environment("auto", None)
        except ConnectionError:
            raise ValueError("address 'auto': no Ray cluster found (RAY_ADDRESS is unset and `ray start` has not "
                             "started one on this machine)") from None
    client = address.startswith("ray://")
    rest = address[len("ray://"):] if client else address
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = rest, "10001" if client else ""
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"Ray address {given!r} is not host:port, ray://host[:port] or auto")
    return host.strip("[]"), int(port)


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> tuple[str, int]:
    """Prove that a Ray address accepts a TCP connection within ``timeout_s``, before ``ray.init``
    waits minutes on it. Returns its ``(host, port)``; ``ConnectionError`` naming the address given
    (and what ``auto`` resolved to) otherwise, ``ValueError`` for an address of no known form."""
    import socket

    host, port = ray_endpoint(address)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as err:
        resolved = "" if address == f"{host}:{port}" else f" ({host}:{port})"
        raise ConnectionError(f"no Ray cluster answers at {address!r}{resolved} within {timeout_s:g} s: "
                              f"{err.strerror or err}") from None
    return host, port
