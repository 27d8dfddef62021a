"""A small message-bus interface over Eclipse Zenoh, and an in-memory twin for unit tests.

:class:`Bus` is everything the services use: publish/subscribe, liveliness tokens and their
watchers, one queryable and its ``get``. :class:`ZenohBus` implements it on a zenoh-python
session opened from a frozen :class:`BusConfig`; :class:`MemoryBus` implements the same
semantics in process (several buses share one :class:`MemoryNetwork`), so service logic is
testable without the network (docs/architecture.md §2).

Threading contract (both implementations)
-----------------------------------------
Callbacks passed to :meth:`Bus.subscribe`, :meth:`Bus.watch_liveliness` and
:meth:`Bus.declare_queryable` run on a thread the bus owns (a zenoh thread for
:class:`ZenohBus`, the publisher's thread for :class:`MemoryBus`). They must return quickly,
never block and never call the bus: hand work to a queue. :meth:`Bus.subscribe_queue` and
:meth:`Bus.watch_liveliness_queue` do exactly that and are what services normally use::

    with ZenohBus(config) as bus, bus.subscribe_queue(wire.worker_reports_expr()) as sub:
        for sample in sub.until(deadline):      # monotonic deadline
            ...
        sample = sub.get(timeout=0.05)          # or one at a time, None on timeout

A callback that raises is logged (``logging.exception``) and the bus carries on.
Declare subscribers *before* the liveliness token that announces them: declarations travel in
order, so whoever sees the token can rely on the subscriber.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import queue
import re
import socket
import struct
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Collection, Iterator, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Final, Generic, TypeVar

import zenoh

log = logging.getLogger(__name__)

T = TypeVar("T")
SampleCallback = Callable[[str, bytes], None]
"""``callback(key, payload)`` for each publication."""
LivelinessCallback = Callable[[str, bool], None]
"""``callback(key, alive)``: True when a token appears, False when it goes."""
QueryHandler = Callable[[str], bytes | None]
"""``handler(selector) -> payload``; None means "no reply"."""

DEFAULT_QUEUE_SIZE: Final = 1024
_CLOSED: Final = object()  # the sentinel a closed EventQueue holds last


class BusError(RuntimeError):
    """The bus could not do what was asked (zenoh error, bad key expression)."""


class BusClosedError(BusError):
    """The bus (or the handle) has been closed."""


class BusConfigError(ValueError):
    """A :class:`BusConfig` field is invalid; the message names the field and the value."""


class KeyExprError(ValueError):
    """Not a canonical key expression (zenoh's rules; ``$*`` sub-chunk wildcards unsupported)."""


@dataclass(frozen=True)
class BusSample:
    """One publication as received: the concrete key and the payload bytes."""

    key: str
    payload: bytes


@dataclass(frozen=True)
class LivelinessEvent:
    """A liveliness token appeared (``alive``) or disappeared (not ``alive``)."""

    key: str
    alive: bool


# ---------------------------------------------------------------------------------------------
# key expressions (zenoh semantics, no zenoh import needed)

_FORBIDDEN = re.compile(r"[#?$\s]")


def validate_key_expr(expr: str) -> str:
    """Return ``expr`` if it is a canonical key expression, else raise :class:`KeyExprError`.

    Chunks are separated by ``/`` and non-empty; ``*`` (exactly one chunk) and ``**`` (any
    number of chunks, including none) must be whole chunks; ``**/**`` and ``**/*`` are
    non-canonical (write ``**`` and ``*/**``); ``#``, ``?``, ``$`` and whitespace are forbidden.
    """
    if not isinstance(expr, str) or not expr:
        raise KeyExprError(f"key expression: expected non-empty str, got {expr!r}")
    chunks = expr.split("/")
    for i, chunk in enumerate(chunks):
        if not chunk:
            raise KeyExprError(f"key expression {expr!r}: empty chunk")
        if _FORBIDDEN.search(chunk):
            raise KeyExprError(f"key expression {expr!r}: forbidden character in {chunk!r}")
        if "*" in chunk and chunk not in ("*", "**"):
            raise KeyExprError(f"key expression {expr!r}: '*' must be a whole chunk")
        if chunk == "**" and i + 1 < len(chunks) and chunks[i + 1] in ("*", "**"):
            raise KeyExprError(f"key expression {expr!r}: non-canonical '**/{chunks[i + 1]}'")
    return expr


def is_concrete(expr: str) -> bool:
    """True if ``expr`` has no wildcard chunk."""
    return all(c not in ("*", "**") for c in validate_key_expr(expr).split("/"))


def key_expr_intersects(a: str, b: str) -> bool:
    """True if some concrete key matches both key expressions (zenoh's ``intersects``)."""
    ca, cb = validate_key_expr(a).split("/"), validate_key_expr(b).split("/")
    memo: dict[tuple[int, int], bool] = {}

    def go(i: int, j: int) -> bool:
        if (i, j) in memo:
            return memo[i, j]
        if i == len(ca) or j == len(cb):
            # the rest of the other side must be able to match nothing: only "**"
            rest = ca[i:] if j == len(cb) else cb[j:]
            out = all(c == "**" for c in rest)
        elif ca[i] == "**":
            out = go(i + 1, j) or go(i, j + 1)
        elif cb[j] == "**":
            out = go(i, j + 1) or go(i + 1, j)
        else:
            out = (ca[i] == cb[j] or ca[i] == "*" or cb[j] == "*") and go(i + 1, j + 1)
        memo[i, j] = out
        return out

    return go(0, 0)


# ---------------------------------------------------------------------------------------------
# handles and queues


class Handle:
    """A declared entity (subscriber, token, queryable, watcher). ``close()`` is idempotent."""

    def __init__(self, undeclare: Callable[[], None], what: str) -> None:
        self._undeclare: Callable[[], None] | None = undeclare
        self._hooks: list[Callable[[], None]] = []
        self._lock = threading.Lock()
        self._what = what

    def add_close_hook(self, hook: Callable[[], None]) -> None:
        """Call ``hook()`` after the entity is undeclared (at once if it already is)."""
        with self._lock:
            if self._undeclare is not None:
                self._hooks.append(hook)
                return
        hook()

    @property
    def closed(self) -> bool:
        """True once closed (by the user or by the bus closing)."""
        return self._undeclare is None

    def close(self) -> None:
        """Undeclare the entity; later calls do nothing."""
        with self._lock:
            undeclare, self._undeclare = self._undeclare, None
            hooks, self._hooks = self._hooks, []
        if undeclare is not None:
            undeclare()
        for hook in hooks:
            hook()

    undeclare = close

    def __enter__(self) -> Handle:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<Handle {self._what}{' closed' if self.closed else ''}>"



class EventQueue(Generic[T]):
    """A bounded, thread-safe queue fed by a bus callback; the consumer reads with timeouts.

    When full, the oldest item is dropped (counted in :attr:`dropped`) so that a slow
    consumer never blocks a zenoh thread. Iterating blocks until the queue is closed;
    :meth:`until` stops at a deadline; :meth:`get` waits at most ``timeout`` seconds.
    Built on :class:`queue.SimpleQueue` (C): a hand-off between two threads costs half what a
    ``threading.Condition`` costs (docs/benchmarks.md, "Distributed loop", table 1). Closing
    enqueues a sentinel behind the queued items, so they can still be read.
    """

    def __init__(self, maxsize: int = DEFAULT_QUEUE_SIZE) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize: expected >= 1, got {maxsize!r}")
        self._items: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._maxsize = maxsize
        self._closed = False
        self._handle: Handle | None = None
        self.dropped = 0

    def _attach(self, handle: Handle) -> None:
        self._handle = handle
        handle.add_close_hook(self._mark_closed)  # closing the bus closes the queue too

    def _mark_closed(self) -> None:
        if not self._closed:
            self._closed = True
            self._items.put(_CLOSED)

    def put(self, item: T) -> None:
        """Enqueue (from a callback). Ignored once closed."""
        if self._closed:
            return
        if self._items.qsize() >= self._maxsize:
            try:
                self._items.get_nowait()
                self.dropped += 1
            except queue.Empty:  # the consumer took it meanwhile
                pass
        self._items.put(item)

    def _next(self, block: bool, timeout: float | None) -> T | None:
        try:
            item = self._items.get(block, timeout)
        except queue.Empty:
            return None
        if item is _CLOSED:
            self._items.put(_CLOSED)  # every later read (and other waiters) see it too
            return None
        return item

    def get(self, timeout: float | None = None) -> T | None:
        """Next item, waiting at most ``timeout`` s (forever if None); None on timeout/closed."""
        if timeout is not None and timeout <= 0:
            return self._next(False, None)
        return self._next(True, timeout)

    def get_nowait(self) -> T | None:
        """Next item if one is queued, else None."""
        return self._next(False, None)

    def drain(self) -> list[T]:
        """Everything queued now, without waiting."""
        items: list[T] = []
        while (item := self._next(False, None)) is not None:
            items.append(item)
        return items

    def until(self, deadline: float) -> Iterator[T]:
        """Yield items until ``time.monotonic()`` reaches ``deadline`` (or the queue closes)."""
        while True:
            item = self.get(timeout=deadline - time.monotonic())
            if item is None:
                return
            yield item

    def __iter__(self) -> Iterator[T]:
        while True:
            item = self.get()
            if item is None:
                return
            yield item

    def __len__(self) -> int:
        return max(0, self._items.qsize() - self._closed)

    @property
    def closed(self) -> bool:
        """True once closed; queued items can still be read."""
        return self._closed

    def close(self) -> None:
        """Undeclare the feeding entity and wake every waiter. Idempotent."""
        self._mark_closed()
        if self._handle is not None:
            self._handle.close()

    undeclare = close

    def __enter__(self) -> EventQueue[T]:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


Subscription = EventQueue[BusSample]
LivelinessWatch = EventQueue[LivelinessEvent]


def _guarded(what: str, fn: Callable[..., None]) -> Callable[..., None]:
    """Wrap a user callback so an exception is logged instead of reaching the bus thread."""

    def call(*args: Any) -> None:
        try:
            fn(*args)
        except Exception:  # a thread boundary: log, never propagate into zenoh
            log.exception("bus callback for %s raised", what)

    return call


# ---------------------------------------------------------------------------------------------
# the interface


class Bus(ABC):
    """What services need from the network. Use as a context manager; ``close()`` is
    idempotent and undeclares everything this bus declared."""

    @abstractmethod
    def publish(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on the concrete ``key``."""

    @abstractmethod
    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle:
        """Call ``callback(key, payload)`` for every publication matching ``key_expr``
        (including this bus's own). See the module's threading contract."""

    @abstractmethod
    def declare_token(self, key: str) -> Handle:
        """Declare a liveliness token on ``key``; it vanishes on close or when the process
        dies or is cut off (after the link lease)."""

    @abstractmethod
    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback, *,
                         history: bool = True) -> Handle:
        """Call ``callback(key, alive)`` when tokens matching ``key_expr`` appear/vanish;
        with ``history``, first once (alive=True) per token already present."""

    @abstractmethod
    def alive_keys(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens matching ``key_expr`` now (sorted)."""

    @abstractmethod
    def declare_queryable(self, key: str, handler: QueryHandler) -> Handle:
        """Answer queries intersecting the concrete ``key`` with ``handler(selector)``;
        a None result sends no reply. The handler must be quick (it reads a snapshot)."""

    @abstractmethod
    def get(self, selector: str, timeout: float = 1.0) -> list[BusSample]:
        """Query every matching queryable; the replies (key, payload) within ``timeout``."""

    @abstractmethod
    def wait_for_subscribers(self, key_expr: str, timeout: float) -> bool:
        """Wait until some subscriber (anywhere) matches ``key_expr``; False on timeout."""

    @abstractmethod
    def wait_for_queryables(self, key: str, timeout: float) -> bool:
        """Wait until some queryable (anywhere) can answer a query on the concrete ``key``;
        False on timeout. (zenoh reports no match for a wildcard querier, hence concrete.)"""

    @abstractmethod
    def close(self) -> None:
        """Undeclare everything and release the session. Idempotent."""

    @property
    @abstractmethod
    def closed(self) -> bool:
        """True once :meth:`close` has been called."""

    def subscribe_queue(self, key_expr: str, maxsize: int = DEFAULT_QUEUE_SIZE) -> Subscription:
        """Like :meth:`subscribe`, delivering :class:`BusSample` into a :class:`EventQueue`.
        Closing the queue undeclares the subscriber."""
        queue: Subscription = EventQueue(maxsize)
        queue._attach(self.subscribe(key_expr, lambda k, p: queue.put(BusSample(k, p))))
        return queue

    def watch_liveliness_queue(self, key_expr: str, *, history: bool = True,
                               maxsize: int = DEFAULT_QUEUE_SIZE) -> LivelinessWatch:
        """Like :meth:`watch_liveliness`, delivering :class:`LivelinessEvent` into a queue."""
        queue: LivelinessWatch = EventQueue(maxsize)
        queue._attach(self.watch_liveliness(
            key_expr, lambda k, a: queue.put(LivelinessEvent(k, a)), history=history))
        return queue

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class _Registry:
    """The handles a bus declared, so that close() can undeclare them (LIFO)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._handles: list[Handle] = []
        self.closed = False

    def add(self, handle: Handle) -> Handle:
        with self._lock:
            if self.closed:
                raise BusClosedError("bus is closed")
            self._handles.append(handle)
        return handle

    def discard(self, handle: Handle) -> None:
        with self._lock:
            if handle in self._handles:
                self._handles.remove(handle)

    def check_open(self) -> None:
        if self.closed:
            raise BusClosedError("bus is closed")

    def declare(self, what: str, undeclare: Callable[[], None]) -> Handle:
        """A handle for a declared entity: closing it undeclares it and forgets it; on a bus
        closed meanwhile the entity is undeclared at once."""
        def close() -> None:
            self.discard(handle)
            undeclare()

        handle = Handle(close, what)
        try:
            return self.add(handle)
        except BusClosedError:
            undeclare()
            raise

    def close_all(self) -> bool:
        """Mark closed and close every handle; False if it was already closed."""
        with self._lock:
            if self.closed:
                return False
            self.closed = True
            handles, self._handles = self._handles[::-1], []
        for handle in handles:
            handle.close()
        return True


# ---------------------------------------------------------------------------------------------
# zenoh


_MODES: Final = ("peer", "client", "router")
_ENDPOINT_RE: Final = re.compile(r"[a-z][a-z0-9-]*/\S+")


@dataclass(frozen=True)
class BusConfig:
    """How to open a zenoh session. Defaults: a peer on explicit endpoints, multicast
    scouting off, tuned to notice a dead link and to reconnect within about 2 s.

    Attributes
    ----------
    mode : ``"peer"`` (default), ``"client"`` or ``"router"``.
    listen : endpoints to listen on, e.g. ``("tcp/127.0.0.1:7447",)``; set explicitly (an
        empty tuple listens nowhere; zenoh's own default would listen on every interface).
    connect : endpoints to connect to; retried in the background until they answer.
    multicast_scouting : UDP multicast discovery (``scouting/multicast/enabled``), off.
    gossip_scouting : peers learn each other's locators from their neighbours and connect
        directly (``scouting/gossip/enabled``); needed for a peer mesh over one hub endpoint.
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
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    lease_ms: int = 2000
    keep_alive: int = 4
    retry_init_ms: int = 100
    retry_max_ms: int = 1000
    retry_factor: float = 2.0
    open_timeout_ms: int = 2000
    base_file: str | None = None
    overrides: tuple[tuple[str, str], ...] = field(default=())

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise BusConfigError(f"BusConfig.mode: expected one of {_MODES}, got {self.mode!r}")
        for name in ("listen", "connect"):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, (tuple, list)):
                raise BusConfigError(f"BusConfig.{name}: expected a tuple of endpoints, "
                                     f"got {value!r}")
            for ep in value:
                if not isinstance(ep, str) or not _ENDPOINT_RE.fullmatch(ep):
                    raise BusConfigError(f"BusConfig.{name}: expected 'proto/address' "
                                         f"endpoints, got {ep!r}")
            object.__setattr__(self, name, tuple(value))
        for name in ("lease_ms", "keep_alive", "retry_init_ms", "retry_max_ms",
                     "open_timeout_ms"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise BusConfigError(f"BusConfig.{name}: expected int > 0, got {value!r}")
        if self.retry_max_ms < self.retry_init_ms:
            raise BusConfigError(f"BusConfig.retry_max_ms: expected >= retry_init_ms "
                                 f"({self.retry_init_ms}), got {self.retry_max_ms!r}")
        if not (isinstance(self.retry_factor, (int, float)) and math.isfinite(self.retry_factor)
                and self.retry_factor >= 1.0):
            raise BusConfigError(f"BusConfig.retry_factor: expected finite >= 1, "
                                 f"got {self.retry_factor!r}")
        for pair in self.overrides:
            if not (isinstance(pair, tuple) and len(pair) == 2
                    and all(isinstance(s, str) and s for s in pair)):
                raise BusConfigError(f"BusConfig.overrides: expected (path, json5) pairs, "
                                     f"got {pair!r}")
        object.__setattr__(self, "overrides", tuple(self.overrides))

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
        if self.mode != "client":
            # retry configured peers forever in the background; open() does not fail when a
            # peer is not up yet (a client must reach its router at open: zenoh's default)
            out += [("connect/timeout_ms", "-1"), ("connect/exit_on_failure", "false")]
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


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for tests; another process may take it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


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


def loopback_config(port: int, *, listen: bool = True, connect: Sequence[int] = (),
                    **fields: Any) -> BusConfig:
    """A peer on 127.0.0.1: listening on ``port`` (and connecting to ``connect`` ports), or,
    with ``listen=False``, connecting to ``port`` (and ``connect``)."""
    extra = tuple(f"tcp/127.0.0.1:{p}" for p in connect)
    return peer_config(f"tcp/127.0.0.1:{port}", listen=listen, connect=extra, **fields)


_LINGER_OFF: Final = struct.pack("ii", 0, 0)
_linger_guard_lock = threading.Lock()
_linger_guard_started = False


def clear_tcp_linger(skip: Collection[str] = frozenset(),
                     examined: set[str] | None = None) -> int:
    """Turn SO_LINGER off on every TCP socket of this process; returns how many it changed.
    Sockets whose ``socket:[inode]`` is in ``skip`` are passed over; the TCP sockets looked at
    (linger now off) are added to ``examined``.

    zenoh's TCP links are made with ``SO_LINGER`` 10 s (a compile-time constant of
    zenoh-link-tcp, not configurable from zenoh-python 1.10). When the lease of a silently
    dead peer expires, zenoh drops its link on a runtime worker thread and that ``close()``
    blocks until the unsent data is acknowledged or 10 s pass; with every RX worker blocked
    so, the process receives nothing from anyone for ~10 s (a partition of one host stalled
    the whole loop: tests/test_netns.py; upstream eclipse-zenoh/zenoh#1101, #2718). With
    linger off, close() returns at once and the kernel finishes the close in the background.
    Linux only (/proc/self/fd); elsewhere it does nothing.
    """
    changed = 0
    try:
        fds = os.listdir("/proc/self/fd")
    except OSError:
        return 0
    for name in fds:
        try:
            target = os.readlink(f"/proc/self/fd/{name}")
            if not target.startswith("socket:") or target in skip:
                continue
            sock = socket.socket(fileno=os.dup(int(name)))
        except (OSError, ValueError):
            continue  # closed meanwhile, or not a socket after all
        try:
            if sock.type == socket.SOCK_STREAM and sock.family in (socket.AF_INET,
                                                                    socket.AF_INET6):
                on, _ = struct.unpack("ii", sock.getsockopt(socket.SOL_SOCKET,
                                                            socket.SO_LINGER, 8))
                if on:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, _LINGER_OFF)
                    changed += 1
                if examined is not None:
                    examined.add(target)
        except OSError:
            pass
        finally:
            sock.close()  # the dup only; zenoh's own descriptor stays open
    return changed


def start_linger_guard(period: float = 0.5) -> None:
    """Once per process: a daemon thread running :func:`clear_tcp_linger` over every socket
    each ``period`` seconds, so that links zenoh opens later (reconnects, gossip) are covered
    too (a link lives at least a lease, 2 s, before it can expire). A pass costs about 10 µs a
    socket."""
    global _linger_guard_started
    with _linger_guard_lock:
        if _linger_guard_started or not os.path.isdir("/proc/self/fd"):
            return
        _linger_guard_started = True

    def run() -> None:
        pause = threading.Event()  # never set: the thread's period
        while True:
            clear_tcp_linger()
            pause.wait(period)

    threading.Thread(target=run, name="pac-linger-guard", daemon=True).start()


class ZenohBus(Bus):
    """:class:`Bus` over one zenoh session, opened in the constructor, closed by
    :meth:`close` (always close it: an unclosed session can hang the process at exit).

    Callbacks run on zenoh's callback threads (``zenoh.handlers.Callback``, indirect); see the
    module's threading contract.
    """

    def __init__(self, config: BusConfig | None = None) -> None:
        self.config = config if config is not None else BusConfig()
        try:
            self._session: zenoh.Session = zenoh.open(self.config.to_zenoh())
        except zenoh.ZError as exc:
            raise BusError(f"cannot open zenoh session ({exc}) with {self.config!r}") from None
        self._registry = _Registry()
        self._close_lock = threading.Lock()
        start_linger_guard()  # see clear_tcp_linger: a dead peer must not stall the session

    @property
    def session(self) -> zenoh.Session:
        """The underlying session, for what the interface does not cover."""
        return self._session

    @property
    def closed(self) -> bool:
        return self._registry.closed

    def _check_open(self) -> None:
        self._registry.check_open()

    def _declare(self, what: str, entity: Any) -> Handle:
        def undeclare() -> None:
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # already undeclared, e.g. by session close
                log.debug("undeclare %s: %s", what, exc)

        return self._registry.declare(what, undeclare)

    def publish(self, key: str, payload: bytes) -> None:
        self._check_open()
        try:
            self._session.put(key, payload)
        except zenoh.ZError as exc:
            raise self._error(f"publish on {key!r}", exc) from None

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle:
        self._check_open()
        guarded = _guarded(key_expr, callback)

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                guarded(str(sample.key_expr), sample.payload.to_bytes())

        try:
            # zenoh-python's own callback thread (indirect), then an EventQueue: measured
            # faster than a callback on zenoh's network thread (indirect=False), which must
            # take the GIL from a foreign thread per sample (docs/benchmarks.md, table 1)
            sub = self._session.declare_subscriber(key_expr, zenoh.handlers.Callback(on_sample))
        except zenoh.ZError as exc:
            raise self._error(f"subscribe to {key_expr!r}", exc) from None
        return self._declare(f"subscriber {key_expr}", sub)

    def declare_token(self, key: str) -> Handle:
        self._check_open()
        try:
            token = self._session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise self._error(f"declare token {key!r}", exc) from None
        return self._declare(f"token {key}", token)

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback, *,
                         history: bool = True) -> Handle:
        self._check_open()
        guarded = _guarded(key_expr, callback)

        def on_sample(sample: zenoh.Sample) -> None:
            guarded(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        try:
            sub = self._session.liveliness().declare_subscriber(
                key_expr, zenoh.handlers.Callback(on_sample), history=history)
        except zenoh.ZError as exc:
            raise self._error(f"watch liveliness {key_expr!r}", exc) from None
        return self._declare(f"liveliness watcher {key_expr}", sub)

    def alive_keys(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        self._check_open()
        try:
            replies = self._session.liveliness().get(key_expr, timeout=timeout)
            keys = {str(r.ok.key_expr) for r in replies if r.ok is not None}
        except zenoh.ZError as exc:
            raise self._error(f"liveliness get {key_expr!r}", exc) from None
        return sorted(keys)

    def declare_queryable(self, key: str, handler: QueryHandler) -> Handle:
        self._check_open()
        if not is_concrete(key):
            raise KeyExprError(f"queryable key: expected a concrete key, got {key!r}")

        def on_query(query: zenoh.Query) -> None:
            try:
                payload = handler(str(query.selector))
                if payload is not None:
                    query.reply(key, payload)
            except Exception:  # a thread boundary: log, never propagate into zenoh
                log.exception("queryable %s: handler raised", key)
            finally:
                query.drop()  # final reply: the querier need not wait for its timeout

        try:
            qbl = self._session.declare_queryable(key, zenoh.handlers.Callback(on_query))
        except zenoh.ZError as exc:
            raise self._error(f"declare queryable {key!r}", exc) from None
        return self._declare(f"queryable {key}", qbl)

    def get(self, selector: str, timeout: float = 1.0) -> list[BusSample]:
        self._check_open()
        try:
            replies = self._session.get(selector, target=zenoh.QueryTarget.ALL,
                                        consolidation=zenoh.ConsolidationMode.NONE,
                                        timeout=timeout)
            out = []
            for reply in replies:
                if reply.ok is not None:
                    out.append(BusSample(str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
                else:
                    log.debug("get %s: error reply %s", selector, reply.err)
        except zenoh.ZError as exc:
            raise self._error(f"get {selector!r}", exc) from None
        return out

    def _wait_matching(self, entity: Any, timeout: float) -> bool:
        matched = threading.Event()

        def on_status(status: zenoh.MatchingStatus) -> None:
            if status.matching:
                matched.set()

        # the listener reports the current status at once, then every change
        listener = entity.declare_matching_listener(zenoh.handlers.Callback(on_status))
        try:
            return matched.wait(timeout)
        finally:
            listener.undeclare()
            entity.undeclare()

    def wait_for_subscribers(self, key_expr: str, timeout: float) -> bool:
        self._check_open()
        try:
            return self._wait_matching(self._session.declare_publisher(key_expr), timeout)
        except zenoh.ZError as exc:
            raise self._error(f"wait for subscribers of {key_expr!r}", exc) from None

    def wait_for_queryables(self, key: str, timeout: float) -> bool:
        self._check_open()
        if not is_concrete(key):
            raise KeyExprError(f"wait_for_queryables: expected a concrete key, got {key!r}")
        try:
            querier = self._session.declare_querier(key, target=zenoh.QueryTarget.ALL)
            return self._wait_matching(querier, timeout)
        except zenoh.ZError as exc:
            raise self._error(f"wait for queryables of {key!r}", exc) from None

    def close(self) -> None:
        with self._close_lock:
            if self._registry.close_all():
                try:
                    self._session.close()
                except zenoh.ZError as exc:
                    log.warning("closing zenoh session: %s", exc)

    def _error(self, what: str, exc: zenoh.ZError) -> BusError:
        if self._registry.closed or self._session.is_closed():
            return BusClosedError(f"{what}: bus is closed")
        return BusError(f"{what}: {exc}")

    def __enter__(self) -> ZenohBus:
        return self

    def __repr__(self) -> str:
        state = "closed" if self.closed else "open"
        return f"<ZenohBus {state} listen={self.config.listen} connect={self.config.connect}>"


# ---------------------------------------------------------------------------------------------
# in memory


@dataclass(eq=False)
class _Entry:
    bus: MemoryBus
    key_expr: str
    callback: Callable[..., Any]


class MemoryNetwork:
    """The shared medium of several :class:`MemoryBus` instances (one process, no sockets).

    Delivery is synchronous, on the caller's thread, outside the network's lock (so a
    callback may take its own locks without deadlocking against a publisher); the
    order of one publisher's samples is preserved. A token key counts as alive while at
    least one bus holds a token on it; watchers see each 0 -> 1 and 1 -> 0 transition.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.RLock())
        self._subs: list[_Entry] = []
        self._watchers: list[_Entry] = []
        self._queryables: list[_Entry] = []
        self._tokens: collections.Counter[str] = collections.Counter()

    def bus(self) -> MemoryBus:
        """A new bus on this network."""
        return MemoryBus(self)

    def tokens(self) -> list[str]:
        """Keys of the live tokens (sorted), for assertions."""
        with self._cond:
            return sorted(k for k, n in self._tokens.items() if n > 0)

    def _add(self, table: list[_Entry], entry: _Entry) -> Callable[[], None]:
        with self._cond:
            table.append(entry)
            self._cond.notify_all()

        def remove() -> None:
            with self._cond:
                if entry in table:
                    table.remove(entry)

        return remove

    def _matching(self, table: list[_Entry], key: str) -> list[_Entry]:
        with self._cond:
            return [e for e in table if key_expr_intersects(e.key_expr, key)]

    def _token(self, key: str, delta: int) -> None:
        with self._cond:
            before = self._tokens[key]
            self._tokens[key] = before + delta
            if self._tokens[key] <= 0:
                del self._tokens[key]
            changed = (before == 0) != (self._tokens.get(key, 0) == 0)
            watchers = self._matching(self._watchers, key) if changed else []
        for w in watchers:
            w.callback(key, delta > 0)

    def _wait(self, table: list[_Entry], key_expr: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        with self._cond:
            while not self._matching(table, key_expr):
                remaining = end - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True


class MemoryBus(Bus):
    """:class:`Bus` in memory, with the same semantics as :class:`ZenohBus`.

    Parameters
    ----------
    network
        Shared with the other buses of the test; a private one if None.
    """

    def __init__(self, network: MemoryNetwork | None = None) -> None:
        self.network = network if network is not None else MemoryNetwork()
        self._registry = _Registry()
        self._close_lock = threading.Lock()

    @property
    def closed(self) -> bool:
        return self._registry.closed

    def _check_open(self) -> None:
        self._registry.check_open()

    def _declare(self, what: str, undeclare: Callable[[], None]) -> Handle:
        return self._registry.declare(what, undeclare)

    def publish(self, key: str, payload: bytes) -> None:
        self._check_open()
        validate_key_expr(key)
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise TypeError(f"payload: expected bytes, got {type(payload).__name__}")
        data = bytes(payload)
        for sub in self.network._matching(self.network._subs, key):
            sub.callback(key, data)

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle:
        self._check_open()
        validate_key_expr(key_expr)
        entry = _Entry(self, key_expr, _guarded(key_expr, callback))
        return self._declare(f"subscriber {key_expr}", self.network._add(self.network._subs,
                                                                        entry))

    def declare_token(self, key: str) -> Handle:
        self._check_open()
        if not is_concrete(key):
            raise KeyExprError(f"token key: expected a concrete key, got {key!r}")
        self.network._token(key, +1)
        return self._declare(f"token {key}", lambda: self.network._token(key, -1))

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback, *,
                         history: bool = True) -> Handle:
        self._check_open()
        validate_key_expr(key_expr)
        entry = _Entry(self, key_expr, _guarded(key_expr, callback))
        with self.network._cond:  # no token change between the snapshot and the registration
            present = [k for k in self.network.tokens() if key_expr_intersects(key_expr, k)]
            remove = self.network._add(self.network._watchers, entry)
        if history:
            for key in present:
                entry.callback(key, True)
        return self._declare(f"liveliness watcher {key_expr}", remove)

    def alive_keys(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        self._check_open()
        validate_key_expr(key_expr)
        return [k for k in self.network.tokens() if key_expr_intersects(key_expr, k)]

    def declare_queryable(self, key: str, handler: QueryHandler) -> Handle:
        self._check_open()
        if not is_concrete(key):
            raise KeyExprError(f"queryable key: expected a concrete key, got {key!r}")
        entry = _Entry(self, key, handler)
        return self._declare(f"queryable {key}", self.network._add(self.network._queryables,
                                                                  entry))

    def get(self, selector: str, timeout: float = 1.0) -> list[BusSample]:
        self._check_open()
        key_expr = selector.split("?", 1)[0]
        validate_key_expr(key_expr)
        out = []
        for q in self.network._matching(self.network._queryables, key_expr):
            try:
                payload = q.callback(selector)
            except Exception:  # as ZenohBus: a failing handler sends no reply
                log.exception("queryable %s: handler raised", q.key_expr)
                continue
            if payload is not None:
                out.append(BusSample(q.key_expr, bytes(payload)))
        return out

    def wait_for_subscribers(self, key_expr: str, timeout: float) -> bool:
        self._check_open()
        return self.network._wait(self.network._subs, validate_key_expr(key_expr), timeout)

    def wait_for_queryables(self, key: str, timeout: float) -> bool:
        self._check_open()
        if not is_concrete(key):
            raise KeyExprError(f"wait_for_queryables: expected a concrete key, got {key!r}")
        return self.network._wait(self.network._queryables, key, timeout)

    def close(self) -> None:
        with self._close_lock:
            self._registry.close_all()

    def __enter__(self) -> MemoryBus:
        return self

    def __repr__(self) -> str:
        return f"<MemoryBus {'closed' if self.closed else 'open'}>"
