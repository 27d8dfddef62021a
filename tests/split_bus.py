"""A bus that hears on one session and speaks on another: what a worker whose links to the
replicas are gone looks like from inside (docs/protocol.md §7, "An unheard worker").

:class:`SplitBus` takes its subscriptions, tokens, liveliness and queries from ``hear`` and
sends its publications to ``speak`` — a session linked to nobody, or to the loop — choosing
per message, so that a worker can go unheard from its start or from its n-th report on.
Both sessions are its own and closed with it.
"""

from __future__ import annotations

from collections.abc import Callable

from pac.bus import Bus, BusSample, Handle, Publisher
from pac.bus.base import LivelinessCallback, QueryHandler, SampleCallback


class SplitBus(Bus):
    """``hear`` for everything but publishing; a publication goes to ``hear`` while
    ``heard(key)`` is true, else to ``speak``."""

    def __init__(self, hear: Bus, speak: Bus, heard: Callable[[str], bool]) -> None:
        self.hear, self.speak, self.heard = hear, speak, heard

    def _to(self, key: str) -> Bus:
        return self.hear if self.heard(key) else self.speak

    def publish(self, key: str, payload: bytes) -> None:
        self._to(key).publish(key, payload)

    def declare_publisher(self, key: str) -> Publisher:
        on_hear, on_speak = self.hear.declare_publisher(key), self.speak.declare_publisher(key)

        def put(payload: bytes) -> None:
            (on_hear if self.heard(key) else on_speak).put(payload)

        def undeclare() -> None:
            on_hear.close()
            on_speak.close()

        return Publisher(key, put, Handle(undeclare, f"split publisher {key}"))

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle:
        return self.hear.subscribe(key_expr, callback)

    def declare_token(self, key: str) -> Handle:
        return self.hear.declare_token(key)

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback, *,
                         history: bool = True) -> Handle:
        return self.hear.watch_liveliness(key_expr, callback, history=history)

    def alive_keys(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        return self.hear.alive_keys(key_expr, timeout)

    def declare_queryable(self, key: str, handler: QueryHandler) -> Handle:
        return self.hear.declare_queryable(key, handler)

    def get(self, selector: str, timeout: float = 1.0) -> list[BusSample]:
        return self.hear.get(selector, timeout)

    def wait_for_subscribers(self, key_expr: str, timeout: float) -> bool:
        return self.hear.wait_for_subscribers(key_expr, timeout)

    def wait_for_queryables(self, key: str, timeout: float) -> bool:
        return self.hear.wait_for_queryables(key, timeout)

    def close(self) -> None:
        self.hear.close()
        self.speak.close()

    @property
    def closed(self) -> bool:
        return self.hear.closed
