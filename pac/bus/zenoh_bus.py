""":class:`ZenohBus`: the :class:`~pac.bus.Bus` over one zenoh-python session.

Every zenoh call goes through :class:`_ZenohErrors`, which turns a ``zenoh.ZError`` into the
bus's errors: :class:`BusClosedError` once the bus or its session is closed,
:class:`KeyExprError` (naming the expression) when zenoh refused a key expression,
:class:`BusError` naming the operation otherwise.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from types import TracebackType
from typing import Any

import zenoh

from pac.bus.base import (
    DEFAULT_QUEUE_SIZE,
    Bus,
    BusClosedError,
    BusError,
    BusSample,
    Handle,
    HandleRegistry,
    KeyExprError,
    LivelinessCallback,
    Publisher,
    QueryHandler,
    SampleCallback,
    guarded_callback,
)
from pac.bus.config import BusConfig
from pac.bus.keyexpr import require_concrete, validate_key_expr
from pac.bus.linger import start_linger_guard

log = logging.getLogger(__name__)


class _ZenohErrors:
    """``with _ZenohErrors(bus, "publish on", key): ...``: the one place a ``zenoh.ZError``
    becomes the bus's error (see the module's docstring). ``key_expr`` is the key-expression
    part of ``subject`` (a selector's, for ``get``). A class, not a generator function: it
    wraps every publish."""

    __slots__ = ("_bus", "_key_expr", "_subject", "_what")

    def __init__(self, bus: ZenohBus, what: str, subject: str,
                 key_expr: str | None = None) -> None:
        self._bus, self._what, self._subject = bus, what, subject
        self._key_expr = subject if key_expr is None else key_expr

    def __enter__(self) -> None:
        return None

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if not isinstance(exc, zenoh.ZError):
            return
        what = f"{self._what} {self._subject!r}"
        if self._bus.closed or self._bus.session.is_closed():
            raise BusClosedError(f"{what}: bus is closed") from None
        try:
            validate_key_expr(self._key_expr)
        except KeyExprError as bad:  # zenoh refused the expression: say which and why
            raise bad from None
        raise BusError(f"{what}: {exc}") from None


def wake_key(key_expr: str) -> str:
    """A concrete key that ``key_expr`` matches: each wildcard chunk (``*``, ``**``, a
    chunk's ``$*``) as ``_``. A :class:`RingSubscription` is woken by a session-local DELETE
    on it, which only this session's own subscribers receive and ignore (docs/protocol.md §1:
    a DELETE on a message key carries nothing)."""
    chunks = ["_" if c in ("*", "**") else (c.replace("$*", "") or "_")
              for c in key_expr.split("/")]
    return "/".join(chunks)


class _Waker:
    """Wakes a thread blocked in a ring channel's ``recv()`` (zenoh-python's has no timeout)
    at the deadline it armed: a thread of the bus's own, started on first use, sleeps until the
    earliest deadline and then puts a session-local DELETE on the channel's wake key.

    A deadline armed later than the one the thread sleeps for needs no notice: the thread
    looks again when it wakes. So a loop that re-arms a little later on every turn (a
    service's main loop, every tick) costs the thread one wake-up per timeout, not one per
    turn. A wake-up that comes after its reader got a sample is a DELETE the reader skips."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session
        self._cond = threading.Condition(threading.Lock())
        self._due: dict[str, float] = {}  # wake key -> deadline [monotonic s]
        self._target = math.inf  # what the thread sleeps until
        self._thread: threading.Thread | None = None
        self._closed = False

    def arm(self, key: str, deadline: float) -> None:
        """Make sure a wake-up reaches ``key``'s subscription by ``deadline``."""
        with self._cond:
            self._due[key] = deadline
            if deadline < self._target and not self._closed:
                self._target = deadline
                if self._thread is None:
                    self._thread = threading.Thread(target=self._run, name="pac-bus-waker",
                                                    daemon=True)
                    self._thread.start()
                self._cond.notify()

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                now = time.monotonic()
                fire = [k for k, d in self._due.items() if d <= now]
                for k in fire:
                    del self._due[k]
                self._target = min(self._due.values(), default=math.inf)
                if fire:
                    self._cond.release()
                    try:
                        for k in fire:
                            self._wake(k)
                    finally:
                        self._cond.acquire()
                    continue
                self._cond.wait(None if self._target == math.inf else self._target - now)

    def _wake(self, key: str) -> None:
        try:
            self._session.delete(key, allowed_destination=zenoh.Locality.SESSION_LOCAL)
        except zenoh.ZError as exc:  # the session closed meanwhile: nobody waits any more
            log.debug("wake %s: %s", key, exc)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


class RingSubscription:
    """A subscription read by one thread from zenoh's own ring channel (the newest ``maxsize``
    samples, the oldest dropped when full: zenoh's thread never waits for the reader), with
    the :class:`~pac.bus.SampleChannel` reads: no Python callback thread and no hand-off
    between two Python threads per sample, which cost a receiver about half of a round
    trip's CPU (docs/benchmarks.md, "Distributed loop", table 1; "Cheap messages"). A timed
    :meth:`get` blocks in zenoh's ``recv()``, which releases the GIL, and is woken at its
    deadline by the bus's :class:`_Waker`. Only PUT samples are returned."""

    def __init__(self, sub: Any, key_expr: str, waker: _Waker, handle: Handle) -> None:
        self._handler, self._waker, self._handle = sub.handler, waker, handle
        self._wake_key = wake_key(key_expr)
        self.key_expr = key_expr

    @property
    def closed(self) -> bool:
        return self._handle.closed

    def close(self) -> None:
        """Undeclare the subscriber. Idempotent."""
        self._handle.close()

    undeclare = close

    @staticmethod
    def _sample(s: zenoh.Sample) -> BusSample | None:
        if s.kind != zenoh.SampleKind.PUT:
            return None  # a wake-up, or a DELETE, which carries no message
        return BusSample(str(s.key_expr), s.payload.to_bytes())

    def get_nowait(self) -> BusSample | None:
        """The next sample queued, else None (also once closed)."""
        try:
            while (s := self._handler.try_recv()) is not None:
                if (got := self._sample(s)) is not None:
                    return got
        except zenoh.ZError:  # undeclared
            pass
        return None

    def get(self, timeout: float | None = None) -> BusSample | None:
        """The next sample, waiting at most ``timeout`` s (forever if None); None on timeout
        or once closed."""
        got = self.get_nowait()
        if got is not None or (timeout is not None and timeout <= 0) or self.closed:
            return got
        deadline = math.inf if timeout is None else time.monotonic() + timeout
        while True:
            if deadline != math.inf:
                self._waker.arm(self._wake_key, deadline)
            try:
                s = self._handler.recv()
            except zenoh.ZError:  # undeclared (the bus closed)
                return None
            if (got := self._sample(s)) is not None:
                return got
            if time.monotonic() >= deadline:
                return None

    def drain(self) -> list[BusSample]:
        """Everything queued now, without waiting."""
        items: list[BusSample] = []
        while (item := self.get_nowait()) is not None:
            items.append(item)
        return items

    def until(self, deadline: float) -> Iterator[BusSample]:
        """Samples until ``time.monotonic()`` reaches ``deadline`` (or the channel closes)."""
        while (item := self.get(timeout=deadline - time.monotonic())) is not None:
            yield item

    def __enter__(self) -> RingSubscription:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class ZenohBus(Bus):
    """:class:`Bus` over one zenoh session, opened in the constructor, closed by
    :meth:`close` (always close it: an unclosed session can hang the process at exit).

    Callbacks run on zenoh's callback threads (``zenoh.handlers.Callback``, indirect); see the
    threading contract in pac/bus/base.py. With ``config.linger_guard`` (the default) the
    constructor starts the process's linger guard (pac/bus/linger.py).
    """

    def __init__(self, config: BusConfig | None = None) -> None:
        self.config = config if config is not None else BusConfig()
        try:
            self._session: zenoh.Session = zenoh.open(self.config.to_zenoh())
        except zenoh.ZError as exc:
            if "Address already in use" in str(exc):  # one line, not zenoh's source paths
                raise BusError(f"cannot listen on {', '.join(self.config.listen)}: address "
                               f"already in use (another process listens there)") from None
            raise BusError(f"cannot open zenoh session ({exc}) with {self.config!r}") from None
        self._registry = HandleRegistry()
        self._close_lock = threading.Lock()
        self._waker = _Waker(self._session)
        if self.config.linger_guard:
            start_linger_guard()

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
        with _ZenohErrors(self, "publish on", key):
            self._session.put(key, payload)

    def declare_publisher(self, key: str) -> Publisher:
        self._check_open()
        require_concrete(key, "publisher key")
        with _ZenohErrors(self, "declare publisher", key):
            # not express: an express message takes a batch of the link's queue
            # to itself, and zenoh drops a put that finds the queue full; a burst of 100 on a
            # loaded machine loses messages that batching keeps (docs/protocol.md §10)
            pub = self._session.declare_publisher(key)
        errors = _ZenohErrors(self, "publish on", key)

        def put(payload: bytes) -> None:
            with errors:
                pub.put(payload)

        return Publisher(key, put, self._declare(f"publisher {key}", pub))

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle:
        self._check_open()
        guarded = guarded_callback(key_expr, callback)

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                guarded(str(sample.key_expr), sample.payload.to_bytes())

        with _ZenohErrors(self, "subscribe to", key_expr):
            # zenoh-python's own callback thread (indirect), then an EventQueue: measured
            # faster than a callback on zenoh's network thread (indirect=False), which must
            # take the GIL from a foreign thread per sample (docs/benchmarks.md, table 1)
            sub = self._session.declare_subscriber(key_expr, zenoh.handlers.Callback(on_sample))
        return self._declare(f"subscriber {key_expr}", sub)

    def subscribe_channel(self, key_expr: str, maxsize: int = DEFAULT_QUEUE_SIZE
                          ) -> RingSubscription:
        """A :class:`RingSubscription` of ``key_expr``: zenoh's ring channel of ``maxsize``
        samples, read by the calling thread (see :meth:`Bus.subscribe_channel`)."""
        self._check_open()
        if maxsize < 1:
            raise ValueError(f"maxsize: expected >= 1, got {maxsize!r}")
        with _ZenohErrors(self, "subscribe to", key_expr):
            sub = self._session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(maxsize))
        return RingSubscription(sub, key_expr, self._waker,
                                self._declare(f"subscriber {key_expr}", sub))

    def declare_token(self, key: str) -> Handle:
        self._check_open()
        require_concrete(key, "token key")  # zenoh would take a wildcard token; MemoryBus not
        with _ZenohErrors(self, "declare token", key):
            token = self._session.liveliness().declare_token(key)
        return self._declare(f"token {key}", token)

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback, *,
                         history: bool = True) -> Handle:
        self._check_open()
        guarded = guarded_callback(key_expr, callback)

        def on_sample(sample: zenoh.Sample) -> None:
            guarded(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        with _ZenohErrors(self, "watch liveliness", key_expr):
            sub = self._session.liveliness().declare_subscriber(
                key_expr, zenoh.handlers.Callback(on_sample), history=history)
        return self._declare(f"liveliness watcher {key_expr}", sub)

    def alive_keys(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        self._check_open()
        with _ZenohErrors(self, "liveliness get", key_expr):
            replies = self._session.liveliness().get(key_expr, timeout=timeout)
            keys = {str(r.ok.key_expr) for r in replies if r.ok is not None}
        return sorted(keys)

    def declare_queryable(self, key: str, handler: QueryHandler) -> Handle:
        self._check_open()
        require_concrete(key, "queryable key")

        def on_query(query: zenoh.Query) -> None:
            try:
                payload = handler(str(query.selector))
                if payload is not None:
                    query.reply(key, payload)
            except Exception:  # a thread boundary: log, never propagate into zenoh
                log.exception("queryable %s: handler raised", key)
            finally:
                query.drop()  # final reply: the querier need not wait for its timeout

        with _ZenohErrors(self, "declare queryable", key):
            qbl = self._session.declare_queryable(key, zenoh.handlers.Callback(on_query))
        return self._declare(f"queryable {key}", qbl)

    def get(self, selector: str, timeout: float = 1.0) -> list[BusSample]:
        self._check_open()
        out = []
        with _ZenohErrors(self, "get", selector, selector.split("?", 1)[0]):
            replies = self._session.get(selector, target=zenoh.QueryTarget.ALL,
                                        consolidation=zenoh.ConsolidationMode.NONE,
                                        timeout=timeout)
            for reply in replies:
                if reply.ok is not None:
                    out.append(BusSample(str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
                else:
                    log.debug("get %s: error reply %s", selector, reply.err)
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
        with _ZenohErrors(self, "wait for subscribers of", key_expr):
            return self._wait_matching(self._session.declare_publisher(key_expr), timeout)

    def wait_for_queryables(self, key: str, timeout: float) -> bool:
        self._check_open()
        require_concrete(key, "wait_for_queryables")
        with _ZenohErrors(self, "wait for queryables of", key):
            querier = self._session.declare_querier(key, target=zenoh.QueryTarget.ALL)
            return self._wait_matching(querier, timeout)

    def close(self) -> None:
        with self._close_lock:
            if self._registry.close_all():
                self._waker.close()
                try:
                    self._session.close()
                except zenoh.ZError as exc:
                    log.warning("closing zenoh session: %s", exc)

    def __enter__(self) -> ZenohBus:
        return self

    def __repr__(self) -> str:
        state = "closed" if self.closed else "open"
        return f"<ZenohBus {state} listen={self.config.listen} connect={self.config.connect}>"


def open_if_answered(config: BusConfig, factory: Callable[[BusConfig], Bus] = ZenohBus
                     ) -> Bus | None:
    """Open ``config``'s session, once: None if it is a client whose router does not answer
    yet. Other errors, and a peer's, raise (a peer's open does not wait: it dials in the
    background)."""
    try:
        return factory(config)
    except BusError as exc:
        if config.mode != "client" or "Unable to connect" not in str(exc):
            raise
        return None


def open_when_answered(config: BusConfig, stop: threading.Event,
                       factory: Callable[[BusConfig], Bus] = ZenohBus,
                       between: Callable[[], bool] = lambda: True) -> Bus | None:
    """Open ``config``'s session; a client whose router does not answer yet (an observer
    started before the run's hub) tries again until it does, logging once that it waits and
    calling ``between()`` after each attempt (about every
    :data:`~pac.bus.config.CLIENT_OPEN_WAIT_MS`). None when ``stop`` is set or ``between()``
    returns False first. Other errors raise at once (:func:`open_if_answered`)."""
    waiting = False
    while True:
        bus = open_if_answered(config, factory)
        if bus is not None:
            return bus
        if not waiting:
            log.info("waiting for the loop's hub at %s", ", ".join(config.connect))
            waiting = True
        if not between() or stop.is_set():
            return None
