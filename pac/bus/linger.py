"""The linger guard: turn ``SO_LINGER`` off on zenoh's TCP sockets, which zenoh lets no one do.

The problem. zenoh-link-tcp gives every TCP link ``SO_LINGER`` 10 s: the constant
``TCP_LINGER_TIMEOUT`` of its ``lib.rs``, with no config key or endpoint parameter as of
zenoh 1.10.2. When the lease of a silently dead peer
expires, zenoh drops its link on a runtime worker thread, and that ``close()`` blocks until the
unsent data is acknowledged (never, by a dead peer) or the 10 s pass, even on a non-blocking
socket. With every receive worker blocked so, the process hears nothing from anyone for about
10 s: without the guard, cutting one host off stalls the whole loop (docs/multihost.md;
tests/system/test_netns.py). Upstream: https://github.com/eclipse-zenoh/zenoh/issues/1101 ("Drop of
``LinkUnicastTcp`` can stall Runtime") and https://github.com/eclipse-zenoh/zenoh/issues/2718
(a ~10 s stall of all forwarding at the lease expiry of a silently dead peer).

What the guard does. With linger off, ``close()`` returns at once and the kernel finishes the
close in the background. :func:`start_linger_guard` runs :func:`clear_tcp_linger` over every
socket of the process twice a second, so links zenoh opens later (reconnects, gossip) are
covered too (a link lives at least a lease, 2 s, before it can expire). Linux only
(``/proc/self/fd``); elsewhere it does nothing. :class:`~pac.bus.ZenohBus` starts it when its
:attr:`BusConfig.linger_guard <pac.bus.BusConfig>` is on (the default).

When to delete this module. Upstream pull request
https://github.com/eclipse-zenoh/zenoh/pull/2547 ("Add 'so_linger' configuration parameter":
``so_linger`` settable from the config file or the endpoint, default unset) would make the
linger configurable; https://github.com/eclipse-zenoh/zenoh/issues/2350 asks zenoh to stop
setting it at all. Once the pinned zenoh has either, set linger off (or unset) through
:class:`~pac.bus.BusConfig` (an ``overrides`` pair or the endpoints), drop the
``linger_guard`` field and this module, and check that tests/system/test_netns.py's partition cases
still miss no tick.
"""

from __future__ import annotations

import os
import socket
import struct
import threading
from typing import Final

GUARD_PERIOD_S: Final = 0.5
"""Seconds between two passes of the guard (a link lives at least a lease, 2 s)."""

_LINGER_OFF: Final = struct.pack("ii", 0, 0)
_guard_lock = threading.Lock()
_guard_started = False


def clear_tcp_linger() -> int:
    """Turn ``SO_LINGER`` off on every TCP socket of this process; returns how many it changed.

    A pass costs about 10 µs a socket (docs/benchmarks.md). Linux only: 0 elsewhere.
    """
    changed = 0
    try:
        fds = os.listdir("/proc/self/fd")
    except OSError:
        return 0
    for name in fds:
        try:
            if not os.readlink(f"/proc/self/fd/{name}").startswith("socket:"):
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
        except OSError:
            pass
        finally:
            sock.close()  # the dup only; zenoh's own descriptor stays open
    return changed


def start_linger_guard(period: float = GUARD_PERIOD_S) -> None:
    """Once per process: a daemon thread running :func:`clear_tcp_linger` every ``period``
    seconds. Later calls do nothing; without ``/proc/self/fd`` neither does the first."""
    global _guard_started
    with _guard_lock:
        if _guard_started or not os.path.isdir("/proc/self/fd"):
            return
        _guard_started = True

    def run() -> None:
        pause = threading.Event()  # never set: the thread's period
        while True:
            clear_tcp_linger()
            pause.wait(period)

    threading.Thread(target=run, name="pac-linger-guard", daemon=True).start()

