"""Starting or joining Ray: the one execution engine of every stage."""
from __future__ import annotations

import logging
import os
import socket
import sys

from .errors import ClusterUnreachable
from .requires import need

log = logging.getLogger(__name__)

DEFAULT_CONNECT_TIMEOUT = 30.0  # seconds; --connect-timeout / $CURATE_CONNECT_TIMEOUT


def resolve_connect_timeout(value: float | None = None) -> float:
    if value:
        return float(value)
    env = os.environ.get("CURATE_CONNECT_TIMEOUT")
    try:
        return float(env) if env else DEFAULT_CONNECT_TIMEOUT
    except ValueError:
        return DEFAULT_CONNECT_TIMEOUT


def _host_port(address: str) -> tuple[str, int] | None:
    """``host:port`` / ``ray://host:port`` → (host, port); None for 'auto' and other forms."""
    a = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = a.rpartition(":")
    if not sep or not port.isdigit():
        return None
    return host.strip("[]") or "127.0.0.1", int(port)


def check_reachable(address: str, timeout: float) -> None:
    """A TCP connect to the cluster's GCS port within ``timeout`` s, else ClusterUnreachable
    (Ray itself keeps retrying an unreachable address for minutes)."""
    hp = _host_port(address)
    if hp is None:
        return
    try:
        with socket.create_connection(hp, timeout=timeout):
            pass
    except OSError as exc:
        why = "no answer" if isinstance(exc, (socket.timeout, TimeoutError)) else (exc.strerror or str(exc))
        raise ClusterUnreachable("cannot reach the Ray cluster", address,
                                 f"{why} within {timeout:g} s (--connect-timeout / $CURATE_CONNECT_TIMEOUT)") from exc


def init_ray(address: str | None = None, num_cpus: int | None = None, connect_timeout: float | None = None) -> bool:
    """Join the cluster at ``address`` (or ``$RAY_ADDRESS``), else start Ray in-process.

    A local start binds 127.0.0.1 only: a laptop or CI box must not expose Ray on the
    network. Calling it again in the same process is a no-op, so tests start Ray once.
    Joining gives up after ``connect_timeout`` seconds. True when this call initialised Ray.
    """
    need("ray")
    # read by Ray when it is imported: a local start binds all interfaces unless this is set first
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS")
    common = dict(logging_level=logging.WARNING, log_to_driver=True, configure_logging=True)
    if address:
        t = resolve_connect_timeout(connect_timeout)
        check_reachable(address, t)
        # a port that answers but is no Ray GCS: bound Ray's own retries too
        for k in ("RAY_gcs_rpc_server_connect_timeout_s", "RAY_gcs_rpc_server_reconnect_timeout_s"):
            os.environ.setdefault(k, str(max(1, int(t))))
        log.info("joining Ray cluster at %s", address)
        try:
            ray.init(address=address, **common)
        except ConnectionError as exc:
            raise ClusterUnreachable("cannot join the Ray cluster", address, str(exc).splitlines()[0]) from exc
    else:
        # "local": a new instance even when this machine runs another Ray (a `ray start` head,
        # another user's job) that a bare ray.init() would otherwise try to join
        ray.init(address="local", num_cpus=num_cpus or os.cpu_count() or 1, include_dashboard=False,
                 _node_ip_address="127.0.0.1", **common)
    return True


def shutdown_ray() -> None:
    """``ray.shutdown()`` if Ray is up in this process (a local start stops its processes)."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()


def ray_is_up() -> bool:
    ray = sys.modules.get("ray")
    return bool(ray is not None and ray.is_initialized())


def cluster_resources() -> dict[str, float]:
    import ray

    return dict(ray.cluster_resources())
