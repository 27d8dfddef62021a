"""The transport layer: a small message-bus interface over Eclipse Zenoh, and an in-memory twin
for unit tests (docs/architecture.md §2).

:class:`Bus` is everything the services use: publish/subscribe (a :class:`Publisher` for a key
published every tick), liveliness tokens and their watchers, one queryable and its ``get``.
:class:`ZenohBus` implements it on a zenoh-python session opened from a frozen
:class:`BusConfig`; :class:`MemoryBus` implements the same semantics in process (several buses
share one :class:`MemoryNetwork`), so service logic is testable without the network. Import
from here; the modules are:

- ``base``: the :class:`Bus` interface, :class:`Publisher`, :class:`BusSample`,
  :class:`LivelinessEvent`, :class:`Handle`, :class:`EventQueue`, the errors and callback
  types, and the threading contract every implementation keeps (callbacks quick, never
  blocking, never calling the bus);
- ``keyexpr``: key expressions parsed and matched by zenoh itself;
- ``config``: :class:`BusConfig` and the helpers that build one (:func:`peer_config`,
  :func:`client_config`,
  :func:`loopback_config`, :func:`free_tcp_port`);
- ``zenoh_bus``: :class:`ZenohBus` (and :func:`open_when_answered`, an observer's open;
  :func:`open_if_answered`, one try of it);
- ``memory``: :class:`MemoryNetwork` and :class:`MemoryBus`;
- ``linger``: the guard that clears zenoh's 10 s ``SO_LINGER`` (:attr:`BusConfig.linger_guard`);
- ``security``: the secure profile (TLS, access control) on top of a :class:`BusConfig`.
"""

from pac.bus.base import (
    DEFAULT_QUEUE_SIZE,
    Bus,
    BusClosedError,
    BusError,
    BusSample,
    EventQueue,
    Handle,
    KeyExprError,
    LivelinessCallback,
    LivelinessEvent,
    LivelinessWatch,
    Publisher,
    QueryHandler,
    SampleCallback,
    Subscription,
)
from pac.bus.config import (
    BusConfig,
    BusConfigError,
    client_config,
    free_tcp_port,
    free_tcp_ports,
    loopback_config,
    peer_config,
)
from pac.bus.keyexpr import is_concrete, validate_key_expr
from pac.bus.memory import MemoryBus, MemoryNetwork
from pac.bus.zenoh_bus import ZenohBus, open_if_answered, open_when_answered

__all__ = [
    "DEFAULT_QUEUE_SIZE",
    "Bus",
    "BusClosedError",
    "BusConfig",
    "BusConfigError",
    "BusError",
    "BusSample",
    "EventQueue",
    "Handle",
    "KeyExprError",
    "LivelinessCallback",
    "LivelinessEvent",
    "LivelinessWatch",
    "MemoryBus",
    "MemoryNetwork",
    "Publisher",
    "QueryHandler",
    "SampleCallback",
    "Subscription",
    "ZenohBus",
    "client_config",
    "free_tcp_port",
    "free_tcp_ports",
    "is_concrete",
    "loopback_config",
    "open_if_answered",
    "open_when_answered",
    "peer_config",
    "validate_key_expr",
]
