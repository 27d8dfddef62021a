"""How a :class:`~pac.bus.ZenohBus` opens its session: :class:`BusConfig` (frozen, validated,
written into a ``zenoh.Config``) and the helpers that build one: a peer of a mesh on one
endpoint, a client of a run's hub (docs/protocol.md lists the zenoh keys it writes)."""

from __future__ import annotations

import json
import random
import re
import socket
from collections.abc import Callable, Sequence
from typing import Annotated, Any, ClassVar, Final, Literal

import zenoh
from msgspec import Meta

from pac.core import checks, structs


class BusConfigError(ValueError):
    """A :class:`BusConfig` field is invalid; the message names the field and the value."""


#: how long one attempt of a client's open waits for its router (the run's hub) [ms]; an
#: observer retries (:func:`pac.bus.open_when_answered`), so it attaches within this long
#: of the hub coming up
CLIENT_OPEN_WAIT_MS: Final = 500
_ENDPOINT_RE: Final = re.compile(r"[a-z][a-z0-9-]*/\S+")


#: A zenoh endpoint, ``proto/address``.
Endpoint = Annotated[str, Meta(pattern=r"^[a-z][a-z0-9-]*/\S+$",
                               extra={"rule": "must be a 'proto/address' endpoint"})]
Millis = Annotated[int, Meta(ge=1)]
#: A zenoh config key and its json5 value.
Override = Annotated[tuple[structs.Text, structs.Text], Meta(
    extra={"rule": "must be a (path, json5) pair of non-empty strings"})]


class BusConfig(structs.Config, frozen=True):
    """How to open a zenoh session. Defaults: a peer on explicit endpoints, multicast
    scouting off, tuned to notice a dead link and to reconnect within about 2 s. Every field's
    type and range is checked on construction (:class:`pac.core.structs.Config`), naming it:
    ``'BusConfig.lease_ms' = 0: must be an integer >= 1`` (a :class:`BusConfigError`).

    Attributes
    ----------
    mode : ``"peer"`` (default), ``"client"`` or ``"router"``.
    listen : endpoints to listen on, e.g. ``("tcp/127.0.0.1:7447",)``; set explicitly (an
        empty tuple listens nowhere; zenoh's own default would listen on every interface).
    connect : endpoints to connect to; retried in the background until they answer.
    multicast_scouting : UDP multicast discovery (``scouting/multicast/enabled``), off.
    gossip_scouting : peers learn each other's locators from their neighbours and connect
        directly (``scouting/gossip/enabled``); needed for a peer mesh over one hub endpoint
        (a launch manifest's). Off in ``pac run``'s loop, whose links are all explicit
        (docs/architecture.md §9: workers dial the plant, the replicas and the hub, nothing
        else).
        Of two listening peers only the one with the greater zid dials (``autoconnect_strategy``
        ``greater-zid``), so that they never open two links to each other at once; a session
        that listens nowhere (an observer) dials every peer it learns of.
    lease_ms : link lease (``transport/link/tx/lease``); a silent link is closed after it and
        the peer's liveliness tokens vanish. zenoh's default is 10000.
    keep_alive : keep-alive messages per lease (``transport/link/tx/keep_alive``).
    retry_init_ms, retry_max_ms, retry_factor : back-off between connection attempts
        (``connect/retry``); zenoh's default is 1000/4000/2.
    open_timeout_ms : bound on one link handshake (``transport/unicast/open_timeout`` and
        ``accept_timeout``), so an attempt into a partition gives up quickly; default 10000.
    base_file : a zenoh json5 config file loaded first (the fields above are applied on top).
    overrides : ``(path, json5 value)`` pairs inserted last, e.g. TLS or access control:
        ``(("transport/link/tls/root_ca_certificate", '"ca.pem"'),)``.
    linger_guard : on (default), the session's :class:`~pac.bus.ZenohBus` starts the process's
        linger guard (pac/bus/linger.py): a daemon thread that turns ``SO_LINGER`` off on every
        TCP socket of the process twice a second. zenoh 1.10 gives each TCP link a 10 s linger
        that it does not let one configure; dropping the link of a silently dead peer then
        blocks zenoh's receive threads for up to 10 s, and the whole process hears nothing (a
        partitioned host stalls the loop: docs/multihost.md). The guard is process-wide: once
        any bus started it, it covers every session of the process; off only means this bus
        does not start it. Not a zenoh config key: :meth:`insertions` does not carry it.
    """

    mode: Literal["peer", "client", "router"] = "peer"
    listen: tuple[Endpoint, ...] = ()
    connect: tuple[Endpoint, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    lease_ms: Millis = 2000
    keep_alive: Millis = 4
    retry_init_ms: Millis = 100
    retry_max_ms: Millis = 1000
    retry_factor: Annotated[float, Meta(ge=1.0, le=structs.FLOAT_MAX)] = 2.0
    open_timeout_ms: Millis = 2000
    base_file: str | None = None
    overrides: tuple[Override, ...] = ()
    linger_guard: bool = True

    error: ClassVar[Callable[[str], Exception]] = BusConfigError

    def _check(self) -> None:
        if self.retry_max_ms < self.retry_init_ms:
            raise checks.invalid("retry_max_ms", self.retry_max_ms,
                                 f"must be >= retry_init_ms = {self.retry_init_ms}")

    def insertions(self) -> list[tuple[str, str]]:
        """The ``(path, json5)`` pairs :meth:`to_zenoh` inserts, in order."""
        out = [
            ("mode", json.dumps(self.mode)),
            ("listen/endpoints", json.dumps(list(self.listen))),
            ("connect/endpoints", json.dumps(list(self.connect))),
            ("scouting/multicast/enabled", json.dumps(self.multicast_scouting)),
            ("scouting/gossip/enabled", json.dumps(self.gossip_scouting)),
            # only the peer with the greater zid dials one it learns of by gossip: when both
            # dialled at once, under load each side could keep a different link of the two
            # and drop what arrived on the other (a worker alive but silent for good). A
            # session that listens nowhere cannot be dialled, so it always dials itself.
            ("scouting/gossip/autoconnect_strategy",
             json.dumps({"to_peer": "greater-zid" if self.listen else "always",
                         "to_router": "always"})),
            ("connect/retry", json.dumps({"period_init_ms": self.retry_init_ms,
                                          "period_max_ms": self.retry_max_ms,
                                          "period_increase_factor": self.retry_factor})),
            ("transport/link/tx/lease", str(self.lease_ms)),
            ("transport/link/tx/keep_alive", str(self.keep_alive)),
            ("transport/unicast/open_timeout", str(self.open_timeout_ms)),
            ("transport/unicast/accept_timeout", str(self.open_timeout_ms)),
        ]
        if not self.gossip_scouting:
            # a session's open waits scouting/delay (zenoh: 500 ms) for peers it would learn
            # by scouting; with gossip off there are none, and its links are its endpoints
            out.append(("scouting/delay", "0"))
        if self.mode != "client":
            # retry configured peers forever in the background; open() does not fail when a
            # peer is not up yet
            out += [("connect/timeout_ms", "-1"), ("connect/exit_on_failure", "false")]
        else:
            # a client needs its router at open: one attempt waits for the hub that long
            out += [("connect/timeout_ms", str(CLIENT_OPEN_WAIT_MS))]
        return out + list(self.overrides)

    def to_zenoh(self) -> zenoh.Config:
        """The zenoh.Config; raises :class:`BusConfigError` naming a rejected path."""
        try:
            cfg = (zenoh.Config.from_file(self.base_file) if self.base_file
                   else zenoh.Config())
        except zenoh.ZError as exc:
            raise BusConfigError(f"BusConfig.base_file: {exc}; got {self.base_file!r}") from None
        for path, value in self.insertions():
            try:
                cfg.insert_json5(path, value)
            except zenoh.ZError as exc:
                raise BusConfigError(f"zenoh config {path}: {exc}; got {value!r}") from None
        return cfg


#: where :func:`free_tcp_ports` draws from: below the kernel's ephemeral range, which outgoing
#: connections and ``:0`` listeners take ports from (a port drawn from that range can be taken
#: by any connection of the machine between the draw and the listener's bind)
LISTEN_PORTS: Final = range(20000, 32768)
_EPHEMERAL_RANGE: Final = "/proc/sys/net/ipv4/ip_local_port_range"
_handed_out: set[int] = set()
_draw = random.Random()  # its own state: drawing a port never touches the random module's


def _ephemeral_low() -> int:
    try:
        with open(_EPHEMERAL_RANGE) as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago, outside the ephemeral range (see
    :func:`free_tcp_ports`)."""
    return free_tcp_ports(1, host)[0]


def free_tcp_ports(n: int, host: str = "127.0.0.1") -> tuple[int, ...]:
    """``n`` distinct TCP ports that were free a moment ago (all bound at once, then let go),
    drawn at random from :data:`LISTEN_PORTS` below the kernel's ephemeral range and never
    the same twice in one process: a listener started a few seconds later finds its port
    still free unless another process chose the same one (one chance in thousands), where a
    port of the ephemeral range may meanwhile be any connection's local port."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    ports = range(LISTEN_PORTS.start, min(LISTEN_PORTS.stop, _ephemeral_low()))
    socks: list[socket.socket] = []
    try:
        for port in _draw.sample(ports, len(ports)):
            if len(socks) == n:
                break
            if port in _handed_out:
                continue
            s = socket.socket(family, socket.SOCK_STREAM)
            try:
                s.bind((host, port))
            except OSError:
                s.close()
                continue
            socks.append(s)
        while len(socks) < n:  # the range is exhausted: the kernel's choice
            s = socket.socket(family, socket.SOCK_STREAM)
            s.bind((host, 0))
            socks.append(s)
        chosen = tuple(int(s.getsockname()[1]) for s in socks)
        _handed_out.update(chosen)
        return chosen
    finally:
        for s in socks:
            s.close()


def peer_config(endpoint: str, *, listen: bool, **fields: Any) -> BusConfig:
    """A peer that listens on ``endpoint`` (the mesh's hub), or connects to it.

    A connecting peer also listens on an ephemeral port of the same host and protocol so that
    other peers, told about it by gossip, can connect to it directly.
    """
    if not _ENDPOINT_RE.fullmatch(endpoint) or ":" not in endpoint:
        raise BusConfigError(f"endpoint: expected 'proto/host:port', got {endpoint!r}")
    if listen:
        return BusConfig(listen=(endpoint,), **fields)
    ephemeral = endpoint.rsplit(":", 1)[0] + ":0"
    connect = (endpoint, *fields.pop("connect", ()))
    return BusConfig(listen=(ephemeral,), connect=connect, **fields)


def client_config(endpoint: str, **fields: Any) -> BusConfig:
    """A client of the router (or peer) on ``endpoint``: what an observer or an outside worker
    opens to see every key of a run through its one endpoint (docs/protocol.md §10). A peer
    attached to a router alone would not: a router does not forward between two peers."""
    if not _ENDPOINT_RE.fullmatch(endpoint) or ":" not in endpoint:
        raise BusConfigError(f"endpoint: expected 'proto/host:port', got {endpoint!r}")
    return BusConfig(mode="client", connect=(endpoint, *fields.pop("connect", ())), **fields)


def loopback_config(port: int, *, listen: bool = True, connect: Sequence[int] = (),
                    **fields: Any) -> BusConfig:
    """A peer on 127.0.0.1: listening on ``port`` (and connecting to ``connect`` ports), or,
    with ``listen=False``, connecting to ``port`` (and ``connect``)."""
    extra = tuple(f"tcp/127.0.0.1:{p}" for p in connect)
    return peer_config(f"tcp/127.0.0.1:{port}", listen=listen, connect=extra, **fields)
