"""Starting Ray, the one way every Ray backend does it (training's ``agents.ray_vec``, the
evaluation harness's ``--backend ray``).

    started = start_ray(address, num_cpus=4)   # True: this call connected, so the caller shuts Ray down
    ...
    if started:
        ray.shutdown()

``address`` (or else the ``RAY_ADDRESS`` environment variable, as Ray reads it) names a
running cluster: ``HOST:PORT`` of its head (``ray start --head`` prints it; port 6379 when
left out), ``ray://HOST:PORT`` for Ray Client, or ``auto`` for the cluster this machine is
part of. Without one, a local instance with ``num_cpus`` CPUs, no dashboard and no worker
logs on the driver. A Ray that is already initialized in this process is used as it is.

``ray.init`` on an address where no Ray head answers retries for minutes, so the head is
first probed, each step within ``PROBE_TIMEOUT_S``: a TCP connect, then (for a ``HOST:PORT``
head) one gRPC call to its GCS (``GetClusterId``), so a port that accepts connections but is
not Ray's (a proxy, another server) is found too. An address that fails is a
:class:`RayUnavailable` (one line) at once, before any work starts. Ray is the optional
``ray`` extra (``pip install -e '.[ray]'``).
"""

from __future__ import annotations

import os
import socket

PROBE_TIMEOUT_S = 3.0
"""How long each step of the probe of a cluster address (TCP connect, GCS call) may take."""

GCS_PORT, CLIENT_PORT = 6379, 10001
"""Ray's default ports: the head's GCS (``HOST:PORT``) and Ray Client (``ray://HOST:PORT``)."""

ADVICE = "start the head with `ray start --head`, or check --ray-address and RAY_ADDRESS"
"""The end of every "does not answer" message."""


class RayUnavailable(RuntimeError):
    """Ray is not installed, or the cluster address does not answer (the message says which)."""


def cluster_address(address: str | None) -> str | None:
    """The cluster to connect to: ``address``, else ``RAY_ADDRESS``; None (or ``local``) for a local instance."""
    address = (address or os.environ.get("RAY_ADDRESS") or "").strip()
    return None if address in ("", "local") else address


def probe(address: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """Raise :class:`RayUnavailable` unless the head at ``address`` accepts a TCP connection and (not
    for ``ray://``) its GCS replies, each within ``timeout_s`` (``auto`` is left to Ray, which fails
    at once when there is no local cluster)."""
    if address == "auto":
        return
    client = address.startswith("ray://")
    hostport = address.removeprefix("ray://").split("/", 1)[0]
    host, sep, port = hostport.rpartition(":")
    if not sep or "]" in port:  # no port (an IPv6 literal's colons are inside its brackets)
        host, port = hostport, ""
    host = host.strip("[]")
    try:
        port_n = int(port) if port else CLIENT_PORT if client else GCS_PORT
    except ValueError:
        raise RayUnavailable(f"Ray address {address!r:.80}: {port!r:.20} is not a port number") from None
    try:
        with socket.create_connection((host, port_n), timeout=timeout_s):
            pass
    except OSError as e:
        why = "no answer" if isinstance(e, TimeoutError) else e.strerror or type(e).__name__
        raise RayUnavailable(f"Ray at {address!r:.80} does not answer ({why} within {timeout_s:g} s on "
                             f"{host}:{port_n}); {ADVICE}") from None
    if not client:
        _probe_gcs(address, f"{host}:{port_n}" if ":" not in host else f"[{host}]:{port_n}", timeout_s)


def _probe_gcs(address: str, target: str, timeout_s: float) -> None:
    """One ``GetClusterId`` call to the GCS at ``target``: any reply from Ray's GCS service (an
    authentication refusal included) passes; no reply, or a server without that service, does not."""
    try:
        import grpc
        from ray.core.generated import gcs_service_pb2, gcs_service_pb2_grpc

        request = gcs_service_pb2.GetClusterIdRequest()
    except (ImportError, AttributeError):  # a Ray without them: the TCP probe is all there is
        return
    with grpc.insecure_channel(target) as channel:
        stub = gcs_service_pb2_grpc.NodeInfoGcsServiceStub(channel)
        try:
            stub.GetClusterId(request, timeout=timeout_s)
            return
        except grpc.RpcError as e:
            code = e.code()
    if code in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED):
        return  # Ray's GCS, wanting the cluster's token (ray.init finds it)
    what = f"no reply within {timeout_s:g} s" if code == grpc.StatusCode.DEADLINE_EXCEEDED else f"gRPC {code.name}"
    raise RayUnavailable(f"Ray at {address!r:.80} does not answer: {target} accepts connections but no Ray GCS "
                         f"replies ({what}); {ADVICE}")


def start_ray(address: str | None, num_cpus: int) -> bool:
    """Connect to the cluster at ``address`` (or ``RAY_ADDRESS``), or start a local instance with
    ``num_cpus`` CPUs; True when this call did so (the caller then owns ``ray.shutdown()``), False
    when Ray was already initialized in this process."""
    try:
        import ray
    except ImportError:
        raise RayUnavailable("--backend ray needs Ray: pip install -e '.[ray]'") from None
    if ray.is_initialized():
        return False
    address = cluster_address(address)
    if address is None:
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
        return True
    probe(address)
    try:
        ray.init(address=address, log_to_driver=False)
    except (ConnectionError, TimeoutError, ValueError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise RayUnavailable(f"Ray at {address!r:.80}: {first}") from None
    return True
