""":class:`ZenohBus`: the :class:`~pac.bus.Bus` over one zenoh-python session.

Every zenoh call goes through :class:`_ZenohErrors`, which turns a ``zenoh.ZError`` into the
bus's errors: :class:`BusClosedError` once the bus or its session is closed,
:class:`KeyExprError` (naming the expression) when zenoh refused a key expression,
:class:`BusError` naming the operation otherwise.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from types import TracebackType
from typing import Any

import zenoh

from pac.bus.base import (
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
