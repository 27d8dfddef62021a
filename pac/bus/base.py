"""The bus interface: :class:`Bus`, what it delivers, its handles and queues, its errors.

:class:`Bus` is everything the services use: publish/subscribe (a :class:`Publisher` for a key
published every tick), liveliness tokens and their watchers, one queryable and its ``get``.
Its implementations are :class:`~pac.bus.ZenohBus` (pac/bus/zenoh_bus.py) and
:class:`~pac.bus.MemoryBus` (pac/bus/memory.py); both match key expressions with zenoh's own
rules (pac/bus/keyexpr.py).

Threading contract (both implementations)
-----------------------------------------
Callbacks passed to :meth:`Bus.subscribe`, :meth:`Bus.watch_liveliness` and
:meth:`Bus.declare_queryable` run on a thread the bus owns (a zenoh thread for ``ZenohBus``,
the publisher's thread for ``MemoryBus``). They must return quickly, never block and never
call the bus: hand work to a queue. :meth:`Bus.subscribe_queue` and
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

import logging
import queue
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Final, Generic, TypeVar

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


class KeyExprError(BusError, ValueError):
    """Not a canonical key expression by zenoh's rules; the message names the expression."""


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


class Publisher:
    """A publisher declared once on a concrete key and held for the process's life:
    :meth:`put` is :meth:`Bus.publish` on that key without resolving the key again
    (docs/protocol.md §10). ``close()``
    is idempotent; the bus's close closes it too; a put after either raises
    :class:`BusClosedError`."""

    __slots__ = ("_handle", "_put", "key")

    def __init__(self, key: str, put: Callable[[bytes], None], handle: Handle) -> None:
        self.key, self._put, self._handle = key, put, handle

    def put(self, payload: bytes) -> None:
        """Publish ``payload`` on :attr:`key`."""
        if self._handle.closed:
            raise BusClosedError(f"publish on {self.key!r}: publisher is closed")
        self._put(payload)

    @property
    def closed(self) -> bool:
        return self._handle.closed

    def close(self) -> None:
        """Undeclare the publisher; later calls do nothing."""
        self._handle.close()

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<Publisher {self.key}{' closed' if self.closed else ''}>"


Subscription = EventQueue[BusSample]
LivelinessWatch = EventQueue[LivelinessEvent]


def guarded_callback(what: str, fn: Callable[..., None]) -> Callable[..., None]:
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
    def declare_publisher(self, key: str) -> Publisher:
        """A :class:`Publisher` on the concrete ``key``, for a key published every tick."""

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


class HandleRegistry:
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
