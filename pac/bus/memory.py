""":class:`MemoryBus`: the :class:`~pac.bus.Bus` in one process, for tests without sockets.

Several buses share one :class:`MemoryNetwork`. Key expressions are zenoh's own
(pac/bus/keyexpr.py: parsed and matched by ``zenoh.KeyExpr``), so a MemoryBus accepts, refuses
and delivers what a :class:`~pac.bus.ZenohBus` would; tests/contract/test_bus.py runs one
contract suite against both.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from pac.bus.base import (
    Bus,
    BusSample,
    Handle,
    HandleRegistry,
    LivelinessCallback,
    Publisher,
    QueryHandler,
    SampleCallback,
    guarded_callback,
)
from pac.bus.keyexpr import parse_key_expr, require_concrete

log = logging.getLogger(__name__)


@dataclass(eq=False)
class _Entry:
    bus: MemoryBus
    key_expr: str
    callback: Callable[..., Any]
    parsed: zenoh.KeyExpr = field(init=False)

    def __post_init__(self) -> None:
        self.parsed = parse_key_expr(self.key_expr)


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

    def _matching(self, table: list[_Entry], expr: zenoh.KeyExpr) -> list[_Entry]:
        with self._cond:
            return [e for e in table if e.parsed.intersects(expr)]

    def _alive(self, expr: zenoh.KeyExpr) -> list[str]:
        with self._cond:
            return [k for k in self.tokens() if expr.intersects(k)]

    def _token(self, key: str, delta: int) -> None:
        with self._cond:
            before = self._tokens[key]
            self._tokens[key] = before + delta
            if self._tokens[key] <= 0:
                del self._tokens[key]
            changed = (before == 0) != (self._tokens.get(key, 0) == 0)
            watchers = self._matching(self._watchers, parse_key_expr(key)) if changed else []
        for w in watchers:
            w.callback(key, delta > 0)

    def _wait(self, table: list[_Entry], expr: zenoh.KeyExpr, timeout: float) -> bool:
        end = time.monotonic() + timeout
        with self._cond:
            while not self._matching(table, expr):
                remaining = end - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True


class MemoryBus(Bus):
    """:class:`Bus` in memory, with the same semantics as :class:`~pac.bus.ZenohBus`.

    Parameters
    ----------
    network
        Shared with the other buses of the test; a private one if None.
    """

    def __init__(self, network: MemoryNetwork | None = None) -> None:
        self.network = network if network is not None else MemoryNetwork()
        self._registry = HandleRegistry()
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
        expr = parse_key_expr(key)
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise TypeError(f"payload: expected bytes, got {type(payload).__name__}")
        data = bytes(payload)
        for sub in self.network._matching(self.network._subs, expr):
            sub.callback(key, data)

    def declare_publisher(self, key: str) -> Publisher:
        self._check_open()
        require_concrete(key, "publisher key")
        return Publisher(key, lambda payload: self.publish(key, payload),
                         self._declare(f"publisher {key}", lambda: None))

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle:
        self._check_open()
        entry = _Entry(self, key_expr, guarded_callback(key_expr, callback))
        return self._declare(f"subscriber {key_expr}", self.network._add(self.network._subs,
                                                                        entry))

    def declare_token(self, key: str) -> Handle:
        self._check_open()
        require_concrete(key, "token key")
        self.network._token(key, +1)
        return self._declare(f"token {key}", lambda: self.network._token(key, -1))

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback, *,
                         history: bool = True) -> Handle:
        self._check_open()
        entry = _Entry(self, key_expr, guarded_callback(key_expr, callback))
        with self.network._cond:  # no token change between the snapshot and the registration
            present = self.network._alive(entry.parsed)
            remove = self.network._add(self.network._watchers, entry)
        if history:
            for key in present:
                entry.callback(key, True)
        return self._declare(f"liveliness watcher {key_expr}", remove)

    def alive_keys(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        self._check_open()
        return self.network._alive(parse_key_expr(key_expr))

    def declare_queryable(self, key: str, handler: QueryHandler) -> Handle:
        self._check_open()
        require_concrete(key, "queryable key")
        entry = _Entry(self, key, handler)
        return self._declare(f"queryable {key}", self.network._add(self.network._queryables,
                                                                  entry))

    def get(self, selector: str, timeout: float = 1.0) -> list[BusSample]:
        self._check_open()
        expr = parse_key_expr(selector.split("?", 1)[0])
        out = []
        for q in self.network._matching(self.network._queryables, expr):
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
        return self.network._wait(self.network._subs, parse_key_expr(key_expr), timeout)

    def wait_for_queryables(self, key: str, timeout: float) -> bool:
        self._check_open()
        require_concrete(key, "wait_for_queryables")
        return self.network._wait(self.network._queryables, parse_key_expr(key), timeout)

    def close(self) -> None:
        with self._close_lock:
            self._registry.close_all()

    def __enter__(self) -> MemoryBus:
        return self

    def __repr__(self) -> str:
        return f"<MemoryBus {'closed' if self.closed else 'open'}>"
