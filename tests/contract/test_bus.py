"""The bus (pac.bus): one behavioural contract run against both buses, then what only one of
them has.

The contract suite runs every test twice, through the ``pair`` fixture: on two
:class:`MemoryBus` of one :class:`MemoryNetwork`, and on two real :class:`ZenohBus` sessions on
loopback (one listening on a free port, one connecting; multicast off; both closed by the
fixture). The reference is zenoh itself: what the pair of real sessions does is what the memory
bus must do. After it: key-expression parsing, the :class:`EventQueue`, and what only
:class:`ZenohBus` has (its config, endpoints, reconnection, the linger guard).

Every wait is an event or a queue read with a bounded timeout. Where something must *not*
arrive, a marker published after it on the same subscription proves it would have arrived
by then (one publisher, one subscriber: delivery is in order).
"""

from __future__ import annotations

import json
import logging
import os
import queue
import re
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from pac import wire
from pac.bus import (
    Bus,
    BusClosedError,
    BusConfig,
    BusConfigError,
    BusSample,
    EventQueue,
    KeyExprError,
    LivelinessEvent,
    MemoryBus,
    MemoryNetwork,
    ZenohBus,
    free_tcp_port,
    is_concrete,
    loopback_config,
    peer_config,
    validate_key_expr,
)
from pac.bus.config import CLIENT_OPEN_WAIT_MS

WAIT = 5.0  # bound on every wait for something that should happen
ABSENT = 0.2  # how long to wait for something that must not happen (a timeout is the point)

# ----------------------------------------------------------------------- the contract


@pytest.fixture(params=["memory", "zenoh"])
def pair(request: pytest.FixtureRequest) -> Iterator[tuple[Bus, Bus]]:
    """Two connected buses: ``a`` and ``b`` (for zenoh, ``a`` listens and ``b`` connects)."""
    if request.param == "memory":
        net = MemoryNetwork()
        a: Bus = net.bus()
        b: Bus = net.bus()
    else:
        port = free_tcp_port()
        a = ZenohBus(loopback_config(port))
        try:
            b = ZenohBus(loopback_config(port, listen=False))
        except BaseException:
            a.close()
            raise
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def publish_then_marker(pub: Bus, sub: EventQueue[BusSample], key: str, marker: str) -> bool:
    """Publish on ``key``, then on ``marker`` (which ``sub`` matches): True if ``key`` reached
    ``sub`` before the marker did."""
    assert pub.wait_for_subscribers(marker, WAIT)
    pub.publish(key, b"subject")
    pub.publish(marker, b"marker")
    got = []
    while (sample := sub.get(WAIT)) is not None and sample.payload != b"marker":
        got.append(sample)
    assert sample is not None, f"the marker {marker!r} never arrived"
    assert got in ([], [BusSample(key, b"subject")])
    return bool(got)


def test_publish_reaches_subscribers_in_order_own_bus_included(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    key = wire.worker_report_key("auv0", "j1")
    with b.subscribe_queue(wire.worker_reports_expr()) as remote:
        assert a.wait_for_subscribers(key, WAIT)
        for i in range(100):
            a.publish(key, i.to_bytes(2, "big"))
        assert [remote.get(WAIT) for _ in range(100)] == [
            BusSample(key, i.to_bytes(2, "big")) for i in range(100)]
        with a.subscribe_queue(key) as own:
            a.publish(key, b"own")
            assert own.get(WAIT) == BusSample(key, b"own")
            assert remote.get(WAIT) == BusSample(key, b"own")
    with a.subscribe_queue(wire.measurement_key()) as back:  # the other direction
        assert b.wait_for_subscribers(wire.measurement_key(), WAIT)
        b.publish(wire.measurement_key(), b"z")
        assert back.get(WAIT) == BusSample(wire.measurement_key(), b"z")
        assert publish_then_marker(b, back, "elsewhere/x", wire.measurement_key()) is False


def test_a_declared_publisher_delivers_what_publish_does_until_closed(
        pair: tuple[Bus, Bus]) -> None:
    """Reference: ``publish`` on the same key (above). A :class:`Publisher` delivers in order
    to every matching subscriber, its own bus's included; closing it, or its bus, ends it
    (a put raises :class:`BusClosedError`); a wildcard key is refused, naming it."""
    a, b = pair
    key = wire.worker_report_key("auv0", "j1")
    with b.subscribe_queue(wire.worker_reports_expr()) as remote:
        assert a.wait_for_subscribers(key, WAIT)  # the remote one (before any of a's own)
        with a.subscribe_queue(key) as own:
            pub = a.declare_publisher(key)
            assert pub.key == key and not pub.closed
            for i in range(100):
                pub.put(i.to_bytes(2, "big"))
            sent = [BusSample(key, i.to_bytes(2, "big")) for i in range(100)]
            assert [remote.get(WAIT) for _ in range(100)] == sent
            assert [own.get(WAIT) for _ in range(100)] == sent
            pub.close()
            pub.close()  # idempotent
            with pytest.raises(BusClosedError, match=r"j1/report"):
                pub.put(b"late")
            a.publish(key, b"after")  # the key itself is still open to publish
            assert remote.get(WAIT) == BusSample(key, b"after")
    with pytest.raises(KeyExprError, match=r"expected a concrete key.*worker/\*/report"):
        a.declare_publisher(wire.worker_reports_expr())
    held = a.declare_publisher(key)
    a.close()
    assert held.closed
    with pytest.raises(BusClosedError):
        held.put(b"")


#: (subscription, published key, delivered): zenoh's rules, as two real sessions apply them
MATCHING = [
    ("pac/auv0/worker/*/report", "pac/auv0/worker/j1/report", True),
    ("pac/auv0/fusion/*/control", "pac/auv0/worker/j1/report", False),
    ("pac/auv0/alive/**", "pac/auv0/alive/worker/j1", True),
    ("pac/auv0/alive/**", "pac/auv0/alive", True),  # ** matches zero chunks
    ("pac/auv0/alive/*", "pac/auv0/alive/worker/j1", False),  # * is exactly one chunk
    ("pac/auv0/alive/*", "pac/auv0/alive", False),
    ("a/**/c", "a/b/x/c", True),
    ("a/*/c", "a/b/x/c", False),
    ("a/b/c", "a/b", False),
    ("a/b", "a/b/c", False),
    ("a/*/**", "a", False),  # */** needs at least one chunk
    ("**", "anything/at/all", True),
    ("a/b$*", "a/bcd", True),  # $* is a wildcard inside a chunk
    ("a/b$*", "a/cb", False),
    ("pac/auv0/**", "pac/*/plant/measurement", True),  # a wildcard publication intersects
    ("a/*/c/**", "a/**/d", True),
    ("a/*/c", "b/**", False),
]


def test_key_expression_matching(pair: tuple[Bus, Bus]) -> None:
    """Case i: its subscription, then ``key`` published with payload ``s<i>`` and a marker key
    the subscription matches with ``m<i>``; delivered if ``s<i>`` came before ``m<i>``."""
    a, b = pair
    subs = [b.subscribe_queue(expr) for expr, _, _ in MATCHING]
    try:
        with b.subscribe_queue("sync/last"):  # declared last: once a knows it, it knows all
            assert a.wait_for_subscribers("sync/last", WAIT)
            for i, (expr, key, _) in enumerate(MATCHING):
                a.publish(key, f"s{i}".encode())
                a.publish(expr.replace("$*", "").replace("**", "m").replace("*", "m"),
                          f"m{i}".encode())
        delivered = {}
        for i, ((expr, key, _), sub) in enumerate(zip(MATCHING, subs, strict=True)):
            got = []  # this case's samples ("**" also gets every other case's)
            while (sample := sub.get(WAIT)) is not None and sample.payload != f"m{i}".encode():
                got += [sample] if sample.payload == f"s{i}".encode() else []
            assert sample is not None, f"case {i}: the marker never arrived"
            assert got in ([], [BusSample(key, f"s{i}".encode())])
            delivered[expr, key] = bool(got)
    finally:
        for sub in subs:
            sub.close()
    assert delivered == {(expr, key): d for expr, key, d in MATCHING}


def test_closed_subscription_gets_nothing_more(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    seen: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    handle = b.subscribe("x/**", lambda k, p: seen.put((k, p)))
    with b.subscribe_queue("x/*") as witness:
        assert publish_then_marker(a, witness, "x/1", "x/m")
        assert [seen.get(timeout=WAIT) for _ in range(2)] == [("x/1", b"subject"),
                                                               ("x/m", b"marker")]
        handle.close()
        handle.close()  # idempotent
        assert handle.closed
        assert publish_then_marker(a, witness, "x/2", "x/m")
    assert seen.empty()


def test_callback_exception_is_logged_and_the_bus_carries_on(
        pair: tuple[Bus, Bus], caplog: pytest.LogCaptureFixture) -> None:
    a, b = pair
    got: queue.SimpleQueue[bytes] = queue.SimpleQueue()

    def flaky(key: str, payload: bytes) -> None:
        if payload == b"1":
            raise RuntimeError("bad callback")
        got.put(payload)

    b.subscribe("x", flaky)
    assert a.wait_for_subscribers("x", WAIT)
    with caplog.at_level(logging.ERROR, logger="pac.bus"):
        a.publish("x", b"1")
        a.publish("x", b"2")
        assert got.get(timeout=WAIT) == b"2"  # the same callback, after it raised
    assert "bad callback" in caplog.text and "bus callback for x raised" in caplog.text


def test_liveliness_appears_and_disappears(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    plant, worker = wire.alive_key("auv0", "plant", "p"), wire.alive_key("auv0", "worker", "j1")
    early = a.declare_token(plant)
    with b.watch_liveliness_queue(wire.alive_expr()) as events:
        assert events.get(WAIT) == LivelinessEvent(plant, True)  # history
        late = b.watch_liveliness_queue(wire.alive_expr(), history=False)
        token = a.declare_token(worker)
        assert events.get(WAIT) == LivelinessEvent(worker, True)
        assert late.get(WAIT) == LivelinessEvent(worker, True)  # not the plant's, before it
        assert b.alive_keys(wire.alive_expr("auv0", "worker"), timeout=WAIT) == [worker]
        assert b.alive_keys(wire.alive_expr(), timeout=WAIT) == [plant, worker]
        token.close()
        assert events.get(WAIT) == LivelinessEvent(worker, False)
        token.close()  # idempotent (zenoh itself raises on a second undeclare)
        early.close()
        assert events.get(WAIT) == LivelinessEvent(plant, False)
        assert [late.get(WAIT), late.get(WAIT)] == [LivelinessEvent(worker, False),
                                                    LivelinessEvent(plant, False)]
        assert b.alive_keys(wire.alive_expr(), timeout=WAIT) == []
        late.close()


def test_tokens_vanish_when_their_bus_closes(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    keys = {wire.alive_key("auv0", "worker", w) for w in ("j1", "j2")}
    with b.watch_liveliness_queue(wire.alive_expr()) as events:
        for key in sorted(keys):
            a.declare_token(key)
        assert {events.get(WAIT) for _ in keys} == {LivelinessEvent(k, True) for k in keys}
        a.close()
        assert {events.get(WAIT) for _ in keys} == {LivelinessEvent(k, False) for k in keys}
    assert b.alive_keys(wire.alive_expr(), timeout=WAIT) == []


@pytest.mark.parametrize("what", ["token", "queryable"])
def test_wildcard_tokens_and_queryables_are_refused(pair: tuple[Bus, Bus], what: str) -> None:
    """Reference: a liveliness token or a queryable is one key (docs/protocol.md §2); both buses
    refuse a wildcard one alike, naming it (zenoh itself would take a wildcard token)."""
    a, _ = pair
    expr = wire.alive_expr("auv0", "worker")
    declare = a.declare_token if what == "token" else (lambda k: a.declare_queryable(k, bytes))
    with pytest.raises(KeyExprError, match=r"expected a concrete key.*alive/worker/\*\*?"):
        declare(expr)


def test_queryable_and_get(pair: tuple[Bus, Bus], caplog: pytest.LogCaptureFixture) -> None:
    a, b = pair
    selectors: list[str] = []

    def state(selector: str) -> bytes:
        selectors.append(selector)
        return b"state-a"

    def broken(selector: str) -> bytes:
        raise RuntimeError("handler broke")

    keys = [wire.fusion_state_key("auv0", f) for f in ("a", "b", "c")]
    a.declare_queryable(keys[0], state)
    a.declare_queryable(keys[1], lambda s: None)  # no reply
    b.declare_queryable(keys[2], broken)
    assert all(b.wait_for_queryables(k, WAIT) for k in keys)
    with caplog.at_level(logging.ERROR, logger="pac.bus"):
        replies = b.get(wire.fusion_states_expr() + "?since=3", timeout=WAIT)
    assert replies == [BusSample(keys[0], b"state-a")]
    assert selectors == ["pac/auv0/fusion/*/state?since=3"]
    assert "handler broke" in caplog.text
    t0 = time.monotonic()
    assert b.get("pac/auv0/nobody/home", timeout=WAIT) == []
    assert time.monotonic() - t0 < WAIT  # nobody to ask: no need to wait for the timeout


def test_wait_for_subscribers_and_queryables(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    t0 = time.monotonic()
    assert not b.wait_for_subscribers("w/1", timeout=ABSENT)
    assert time.monotonic() - t0 >= ABSENT
    later = threading.Timer(0.05, a.subscribe, args=("w/*", lambda k, p: None))
    later.start()
    try:
        assert b.wait_for_subscribers("w/1", timeout=WAIT)
    finally:
        later.join(WAIT)
    assert not b.wait_for_queryables("q/1", timeout=ABSENT)
    a.declare_queryable("q/1", lambda s: b"")
    assert b.wait_for_queryables("q/1", timeout=WAIT)


def test_queues_time_out_and_stop_at_deadlines(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    with b.subscribe_queue("t/*") as sub, b.watch_liveliness_queue("t/**") as events:
        t0 = time.monotonic()
        assert sub.get(timeout=ABSENT) is None and events.get(timeout=ABSENT) is None
        assert time.monotonic() - t0 >= 2 * ABSENT
        assert a.wait_for_subscribers("t/1", WAIT)
        a.publish("t/1", b"1")
        assert sub.get(timeout=WAIT) == BusSample("t/1", b"1")
        t0 = time.monotonic()
        assert list(sub.until(t0 + ABSENT)) == []
        assert time.monotonic() - t0 >= ABSENT
        a.declare_token("t/live")
        assert events.get(WAIT) == LivelinessEvent("t/live", True)
        sub.close()
        t0 = time.monotonic()
        assert sub.closed and sub.get(timeout=WAIT) is None
        assert time.monotonic() - t0 < WAIT  # closed: at once, not after the timeout


def test_use_after_close_raises_bus_closed_error(pair: tuple[Bus, Bus]) -> None:
    a, _ = pair
    sub = a.subscribe_queue("x")
    tok = a.declare_token("t/1")
    released: list[BusSample | None] = []
    consumer = threading.Thread(target=lambda: released.append(sub.get(timeout=WAIT)))
    consumer.start()
    a.close()
    a.close()  # idempotent
    consumer.join(WAIT)
    assert released == [None] and not consumer.is_alive()  # a blocked consumer is released
    assert a.closed and sub.closed and tok.closed
    tok.close()
    calls: dict[str, Callable[[], object]] = {
        "publish": lambda: a.publish("x", b""),
        "declare_publisher": lambda: a.declare_publisher("x"),
        "subscribe": lambda: a.subscribe("x", lambda k, p: None),
        "subscribe_queue": lambda: a.subscribe_queue("x"),
        "declare_token": lambda: a.declare_token("t/2"),
        "watch_liveliness": lambda: a.watch_liveliness("t/*", lambda k, alive: None),
        "watch_liveliness_queue": lambda: a.watch_liveliness_queue("t/*"),
        "alive_keys": lambda: a.alive_keys("t/*"),
        "declare_queryable": lambda: a.declare_queryable("q/1", lambda s: None),
        "get": lambda: a.get("q/*"),
        "wait_for_subscribers": lambda: a.wait_for_subscribers("x", WAIT),
        "wait_for_queryables": lambda: a.wait_for_queryables("q/1", WAIT),
    }
    for name, call in calls.items():
        with pytest.raises(BusClosedError):
            call()
            pytest.fail(f"{name} worked on a closed bus")


def test_bus_is_a_context_manager(pair: tuple[Bus, Bus]) -> None:
    a, _ = pair
    with a as bus:
        sub = bus.subscribe_queue("x")
    assert bus is a and a.closed and sub.closed


@pytest.mark.parametrize("expr", ["a//b", "a/**/*", "a/b*", "a/#"])
def test_invalid_key_expressions_refused_naming_the_expression(pair: tuple[Bus, Bus],
                                                               expr: str) -> None:
    a, b = pair
    calls: dict[str, Callable[[], object]] = {
        "publish": lambda: a.publish(expr, b""),
        "subscribe": lambda: a.subscribe(expr, lambda k, p: None),
        "subscribe_queue": lambda: a.subscribe_queue(expr),
        "declare_token": lambda: a.declare_token(expr),
        "watch_liveliness": lambda: a.watch_liveliness(expr, lambda k, alive: None),
        "alive_keys": lambda: a.alive_keys(expr),
        "declare_queryable": lambda: a.declare_queryable(expr, lambda s: None),
        "get": lambda: a.get(expr + "?since=3"),
        "wait_for_subscribers": lambda: a.wait_for_subscribers(expr, ABSENT),
        "wait_for_queryables": lambda: a.wait_for_queryables(expr, ABSENT),
    }
    for name, call in calls.items():
        with pytest.raises(KeyExprError, match=re.escape(f"key expression {expr!r}: ")):
            call()
            pytest.fail(f"{name} accepted {expr!r}")
    with b.subscribe_queue("still/works") as sub:  # nothing half-declared got in the way
        assert publish_then_marker(a, sub, "still/works", "still/works")


@pytest.mark.parametrize("expr", ["q/*", "q/**", "q/b$*"])
def test_queryables_need_a_concrete_key(pair: tuple[Bus, Bus], expr: str) -> None:
    a, _ = pair
    with pytest.raises(KeyExprError, match="concrete"):
        a.declare_queryable(expr, lambda s: None)
    with pytest.raises(KeyExprError, match="concrete"):
        a.wait_for_queryables(expr, ABSENT)


# -------------------------------------------------------------------- key expressions


@pytest.mark.parametrize(("expr", "reason"), [
    ("a/**/*", "`**/*` must be replaced by `*/**`"),
    ("a/**/**", "`**/**` must be replaced by `**`"),
    ("a//b", "empty chunks are forbidden"),
    ("/a", "empty chunks are forbidden"),
    ("a/", "empty chunks are forbidden"),
    ("", "empty chunks are forbidden"),
    ("a/b*", "`*` may only be preceded by `/` or `$`"),
    ("a/*b", "`*` may only be preceded by `/` or `$`"),
    ("a/#", "`#` and `?` are forbidden"),
    ("a/?x", "`#` and `?` are forbidden"),
    ("a/b$c", "`$` is only allowed in `$*`"),
])
def test_invalid_key_expr_message_names_it_and_gives_zenohs_reason(expr: str,
                                                                   reason: str) -> None:
    with pytest.raises(KeyExprError) as err:
        validate_key_expr(expr)
    message = str(err.value)
    assert message.startswith(f"key expression {expr!r}: {reason}"), message
    assert "Invalid Key Expr" not in message and ".rs:" not in message  # zenoh's source line


def test_key_expr_must_be_a_str() -> None:
    with pytest.raises(KeyExprError, match="expected str, got None"):
        validate_key_expr(None)  # type: ignore[arg-type]


def test_is_concrete() -> None:
    assert is_concrete(wire.measurement_key())
    assert not is_concrete(wire.worker_reports_expr())
    assert not is_concrete(wire.alive_expr())
    assert not is_concrete("a/b$*")
    with pytest.raises(KeyExprError, match="'a//b'"):
        is_concrete("a//b")


# --------------------------------------------------------------------------- queues


def test_event_queue_get_timeout_drop_oldest_and_close() -> None:
    q: EventQueue[int] = EventQueue(maxsize=3)
    t0 = time.monotonic()
    assert q.get(timeout=0.05) is None
    assert time.monotonic() - t0 >= 0.05
    for i in range(5):
        q.put(i)
    assert q.dropped == 2 and len(q) == 3
    assert q.drain() == [2, 3, 4] and q.get_nowait() is None
    q.put(7)
    q.close()
    q.put(8)  # ignored once closed
    assert list(q) == [7]  # iteration ends on close, after the queued items
    assert q.get() is None


def test_event_queue_wakes_on_put_and_close_from_another_thread() -> None:
    q: EventQueue[str] = EventQueue()

    def produce() -> None:
        q.put("late")
        q.close()

    producer = threading.Timer(0.05, produce)
    producer.start()
    try:
        assert list(q.until(time.monotonic() + WAIT)) == ["late"]  # ends on close, not deadline
    finally:
        producer.join(WAIT)


def test_event_queue_close_wakes_every_waiter() -> None:
    q: EventQueue[int] = EventQueue()
    got: list[int | None] = []
    waiters = [threading.Thread(target=lambda: got.append(q.get(timeout=WAIT)))
               for _ in range(3)]
    for w in waiters:
        w.start()
    q.close()
    for w in waiters:
        w.join(WAIT)
    assert got == [None, None, None] and len(q) == 0 and q.drain() == []


def test_event_queue_until_stops_at_deadline() -> None:
    q: EventQueue[int] = EventQueue()
    q.put(1)
    t0 = time.monotonic()
    assert list(q.until(t0 + 0.05)) == [1]
    assert time.monotonic() - t0 >= 0.05


# ------------------------------------------------------------------ MemoryBus only


def test_memory_same_token_key_twice_counts() -> None:
    net = MemoryNetwork()
    a, b = net.bus(), net.bus()
    try:
        events = a.watch_liveliness_queue("k/**")
        t1, t2 = a.declare_token("k/1"), b.declare_token("k/1")
        t1.close()
        assert events.drain() == [LivelinessEvent("k/1", True)]
        t2.close()
        assert events.drain() == [LivelinessEvent("k/1", False)]
        assert net.tokens() == []
    finally:
        a.close()
        b.close()


def test_memory_delivers_on_the_publishers_thread() -> None:
    with MemoryBus() as bus:
        threads: list[str] = []
        bus.subscribe("x", lambda k, p: threads.append(threading.current_thread().name))
        bus.publish("x", b"")
        assert threads == [threading.current_thread().name]  # synchronous, no queue needed


# -------------------------------------------------------------------- ZenohBus only


def test_default_config_is_tuned_and_explicit() -> None:
    cfg = BusConfig()
    ins = dict(cfg.insertions())
    assert ins["scouting/multicast/enabled"] == "false"
    assert ins["listen/endpoints"] == "[]" and ins["connect/endpoints"] == "[]"
    assert json.loads(ins["connect/retry"]) == {"period_init_ms": 100, "period_max_ms": 1000,
                                                "period_increase_factor": 2.0}
    assert ins["transport/link/tx/lease"] == "2000"
    assert ins["connect/timeout_ms"] == "-1" and ins["connect/exit_on_failure"] == "false"
    client = dict(BusConfig(mode="client").insertions())
    assert client["connect/timeout_ms"] == str(CLIENT_OPEN_WAIT_MS)  # waits for its router
    assert "connect/exit_on_failure" not in client
    assert cfg.linger_guard is True
    assert BusConfig(linger_guard=False).insertions() == cfg.insertions()  # not a zenoh key


def test_config_reaches_zenoh() -> None:
    cfg = loopback_config(7447, listen=False, lease_ms=3000,
                          overrides=(("scouting/delay", "100"),)).to_zenoh()
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 3000
    assert json.loads(cfg.get_json("connect/retry"))["period_max_ms"] == 1000
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/delay")) == 100


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"mode": "hub"}, "mode"),
    ({"listen": "tcp/127.0.0.1:1"}, "listen"),
    ({"connect": ("127.0.0.1:7447",)}, "connect"),
    ({"lease_ms": 0}, "lease_ms"),
    ({"keep_alive": True}, "keep_alive"),
    ({"retry_init_ms": 500, "retry_max_ms": 100}, "retry_max_ms"),
    ({"retry_factor": 0.5}, "retry_factor"),
    ({"overrides": (("only-path",),)}, "overrides"),
    ({"linger_guard": "no"}, "linger_guard"),
])
def test_config_validation_names_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(BusConfigError, match=f"BusConfig.{field}"):
        BusConfig(**kwargs)  # type: ignore[arg-type]


def test_bad_override_path_is_reported() -> None:
    with pytest.raises(BusConfigError, match="transport/link/tx/no_such_key"):
        BusConfig(overrides=(("transport/link/tx/no_such_key", "1"),)).to_zenoh()


def test_peer_config_connecting_side_listens_on_ephemeral_port() -> None:
    c = peer_config("tls/10.0.0.1:7447", listen=False)
    assert c.listen == ("tls/10.0.0.1:0",) and c.connect == ("tls/10.0.0.1:7447",)
    assert loopback_config(9, connect=[10]).connect == ("tcp/127.0.0.1:10",)
    with pytest.raises(BusConfigError, match="endpoint"):
        peer_config("127.0.0.1", listen=True)


def test_free_tcp_port_is_bindable() -> None:
    import socket

    port = free_tcp_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_zenoh_callback_runs_off_the_caller_thread() -> None:
    port = free_tcp_port()
    with ZenohBus(loopback_config(port)) as listener, \
            ZenohBus(loopback_config(port, listen=False)) as connector:
        seen: queue.SimpleQueue[str] = queue.SimpleQueue()
        listener.subscribe("cb/x", lambda k, p: seen.put(threading.current_thread().name))
        assert connector.wait_for_subscribers("cb/x", WAIT)
        connector.publish("cb/x", b"")
        assert seen.get(timeout=WAIT) != threading.current_thread().name


def test_zenoh_session_closed_underneath_raises_bus_closed_error() -> None:
    bus = ZenohBus(loopback_config(free_tcp_port()))
    try:
        bus.session.close()  # not through the bus: zenoh's own error, translated
        with pytest.raises(BusClosedError, match="publish on 'x': bus is closed"):
            bus.publish("x", b"")
        with pytest.raises(BusClosedError, match="subscribe to 'x/\\*': bus is closed"):
            bus.subscribe("x/*", lambda k, p: None)
    finally:
        bus.close()
    assert bus.closed


def test_zenoh_connector_started_first_connects_when_listener_appears() -> None:
    port = free_tcp_port()
    connector = ZenohBus(loopback_config(port, listen=False))
    try:
        listener = ZenohBus(loopback_config(port))
        try:
            with listener.watch_liveliness_queue("w/**") as events:
                connector.declare_token("w/connector")
                assert events.get(WAIT) == LivelinessEvent("w/connector", True)
        finally:
            listener.close()
    finally:
        connector.close()


def test_zenoh_reconnects_after_listener_restart() -> None:
    # the connector retries with back-off <= 1 s (BusConfig.retry_max_ms): the token it
    # holds reappears at a new listener on the same endpoint
    port = free_tcp_port()
    connector = ZenohBus(loopback_config(port, listen=False))
    try:
        connector.declare_token("w/connector")
        for _ in range(2):
            listener = ZenohBus(loopback_config(port))
            try:
                with listener.watch_liveliness_queue("w/**") as events:
                    assert events.get(WAIT) == LivelinessEvent("w/connector", True)
            finally:
                listener.close()
    finally:
        connector.close()


LINGER_PROBE = textwrap.dedent("""
    import json, os, socket, struct, threading, time
    from pac.bus import BusConfig, ZenohBus, free_tcp_port, loopback_config
    from pac.bus.linger import clear_tcp_linger

    def tcp_lingers(port):
        # (l_onoff, l_linger) of this process's connected TCP sockets with ``port`` at an end
        out = []
        for name in os.listdir("/proc/self/fd"):
            try:
                s = socket.socket(fileno=os.dup(int(name)))
            except OSError:
                continue
            try:
                if s.type == socket.SOCK_STREAM and s.family == socket.AF_INET:
                    try:
                        ends = (s.getsockname()[1], s.getpeername()[1])
                    except OSError:  # not connected: a listener
                        continue
                    if port in ends:
                        out.append(list(struct.unpack(
                            "ii", s.getsockopt(socket.SOL_SOCKET, socket.SO_LINGER, 8))))
            finally:
                s.close()
        return out

    def guard_running():
        return any(t.name == "pac-linger-guard" for t in threading.enumerate())

    result = {}
    with socket.socket() as ls:
        ls.bind(("127.0.0.1", 0))
        ls.listen(1)
        port = ls.getsockname()[1]
        c = socket.create_connection(("127.0.0.1", port))
        s, _ = ls.accept()
        for sk in (c, s):
            sk.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 7))
        result["plain_before"] = tcp_lingers(port)
        result["plain_changed"] = clear_tcp_linger()
        result["plain_after"] = tcp_lingers(port)
        c.close()
        s.close()

    port = free_tcp_port()
    off = dict(linger_guard=False)
    with ZenohBus(loopback_config(port, **off)) as a, \\
            ZenohBus(loopback_config(port, listen=False, **off)) as b:
        sub = a.subscribe_queue("x")
        assert b.wait_for_subscribers("x", 5.0)
        result["zenoh_lingers"] = tcp_lingers(port)
        result["guard_without"] = guard_running()
        with ZenohBus(BusConfig()):  # the default: linger_guard on
            result["guard_with"] = guard_running()
            end = time.monotonic() + 5.0
            while any(on for on, _ in tcp_lingers(port)) and time.monotonic() < end:
                time.sleep(0.05)
            result["guarded_lingers"] = tcp_lingers(port)
        sub.close()
    print(json.dumps(result))
""")


@pytest.mark.slow  # a fresh process and zenoh links, 2-3 s: in `make test`, not `test-fast`
@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="the guard reads /proc/self/fd")
def test_linger_guard_clears_zenohs_so_linger_only_when_configured() -> None:
    """In a fresh process (the guard is process-wide, and this one has run ZenohBus with it):
    zenoh's TCP links linger 10 s (zenoh-link-tcp's TCP_LINGER_TIMEOUT; when this stops being
    so, pac/bus/linger.py says what to delete); with ``linger_guard`` off no guard runs; a bus
    with it on starts the guard, and every link's linger goes off."""
    done = subprocess.run([sys.executable, "-c", LINGER_PROBE], capture_output=True,
                          text=True, timeout=60, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    r = json.loads(done.stdout.strip().splitlines()[-1])
    assert r["plain_before"] == [[1, 7], [1, 7]]
    assert r["plain_changed"] >= 2 and [on for on, _ in r["plain_after"]] == [0, 0]
    assert r["zenoh_lingers"] and all(on and secs == 10 for on, secs in r["zenoh_lingers"]), (
        r["zenoh_lingers"])
    assert r["guard_without"] is False and r["guard_with"] is True
    assert r["guarded_lingers"] and not any(on for on, _ in r["guarded_lingers"])
