"""A bench-only trace of the loop's processes, on when ``PAC_TRACE_DIR`` is set (bench/
bench_late.py puts this folder first on the children's ``PYTHONPATH``); nothing of ``pac``
imports it.

With ``PAC_TRACE_NO_FREEZE`` set, the services' ``pac.runtime.freeze_heap`` does nothing (the
loop as it was before it, to compare one run after the other); with ``PAC_TRACE_SWITCH_S`` the
processes' GIL switch interval is that (``sys.setswitchinterval``; Python's default 5 ms).

Per process, on the system-wide monotonic clock (``time.monotonic``, comparable across the
processes of one machine), written at exit to ``$PAC_TRACE_DIR/<pid>.json``:

- ``gc``: every garbage collection: start, duration, generation;
- ``arrivals``: for a fusion replica, each measurement and report as zenoh's callback thread
  queues it (time, kind, tick, worker; a worker process's batch: each of its entries); for a
  worker process, each measurement;
- ``steps``: for a worker process, each batch of measurements its main thread filters (the
  newest tick, start, end: its reports are put before the end);
- ``handled``: for a fusion replica, each report its main thread takes (time, tick, worker)
  and each tick it fuses (time, tick, the workers missing);
- ``linger``: each pass of the linger guard (``pac.bus.linger``): start, duration;
- ``threads``: CPU seconds (user + system) per thread name at exit.
"""

from __future__ import annotations

import atexit
import gc
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import msgspec

_DIR = os.environ.get("PAC_TRACE_DIR")


class Tick(msgspec.Struct):
    """A message's tick, the rest of its fields skipped."""

    k: int


class Entry(msgspec.Struct):
    """A batch's entry: its tick and worker."""

    k: int
    wid: str


class Batch(msgspec.Struct):
    """A worker process's batch of reports: its entries."""

    reports: list[Entry]


def _install(out: Path) -> None:
    role = next((a for a in sys.argv if a in ("fusion", "worker", "plant", "router")), None)
    if role is None:
        return
    data: dict[str, Any] = {"argv": sys.argv, "pid": os.getpid(), "role": role, "gc": [],
                            "arrivals": [], "steps": [], "handled": [], "fused": [], "linger": []}
    gc_start = [0.0]
    mono = time.monotonic

    def on_gc(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            gc_start[0] = mono()
        else:
            data["gc"].append((gc_start[0], mono() - gc_start[0], info["generation"],
                               info["collected"]))

    gc.callbacks.append(on_gc)

    decode_k = msgspec.msgpack.Decoder(Tick).decode
    decode_batch = msgspec.msgpack.Decoder(Batch).decode

    if os.environ.get("PAC_TRACE_SWITCH_S"):  # the GIL's switch interval, to compare
        sys.setswitchinterval(float(os.environ["PAC_TRACE_SWITCH_S"]))
    if os.environ.get("PAC_TRACE_NO_FREEZE"):  # the loop as before pac.runtime.freeze_heap
        from pac import runtime

        runtime.freeze_heap = lambda: None
    from pac.bus import base

    put = base.EventQueue.put

    def traced_put(self: Any, item: Any) -> None:
        t = mono()
        try:
            if isinstance(item, tuple) and item[0] in ("m", "r"):
                data["arrivals"].append((t, item[0], decode_k(item[2]).k, item[1]))
            elif isinstance(item, tuple) and item[0] == "b":  # a process's batch: each entry
                data["arrivals"].extend((t, "r", e.k, f"worker/{e.wid}/report")
                                        for e in decode_batch(item[2]).reports)
            elif isinstance(item, base.BusSample) and item.key.endswith("plant/measurement"):
                data["arrivals"].append((t, "m", decode_k(item.payload).k, ""))
        except (msgspec.DecodeError, IndexError, TypeError):
            pass
        put(self, item)

    base.EventQueue.put = traced_put  # type: ignore[method-assign]

    from pac.bus import linger

    clear = linger.clear_tcp_linger

    def traced_clear() -> int:
        t0 = mono()
        changed = clear()
        data["linger"].append((t0, mono() - t0))
        return changed

    linger.clear_tcp_linger = traced_clear

    if role == "worker":
        from pac.workers import service as ws

        steps = ws.WorkerGroup.on_measurements

        def traced_steps(self: Any, valid: list[Any]) -> Any:
            t0 = mono()
            out = steps(self, valid)
            if valid:
                data["steps"].append((max(m.k for m in valid), t0, mono()))
            return out

        ws.WorkerGroup.on_measurements = traced_steps  # type: ignore[method-assign]
    if role == "fusion":
        from pac.fusion import service as fs

        take = fs.Fusion._take
        fuse = fs.Fusion.fuse

        def traced_take(self: Any, rep: Any, key_wid: str | None, key: str) -> None:
            data["handled"].append((mono(), rep.k, f"worker/{rep.wid}/report"))
            take(self, rep, key_wid, key)

        def traced_fuse(self: Any, k: int, early: bool = False) -> Any:
            seen = self.seen_at.get(k)
            c = fuse(self, k, early)
            data["fused"].append((mono(), k, seen, [] if c is None else list(c.missing)))
            return c

        fs.Fusion._take = traced_take  # type: ignore[method-assign]
        fs.Fusion.fuse = traced_fuse  # type: ignore[method-assign]

    def dump() -> None:
        threads: dict[str, float] = {}
        tick = os.sysconf("SC_CLK_TCK")
        for tid in os.listdir("/proc/self/task"):
            try:
                name = Path(f"/proc/self/task/{tid}/comm").read_text().strip()
                stat = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            threads[name] = threads.get(name, 0.0) + (int(stat[11]) + int(stat[12])) / tick
        data["threads"] = threads
        (out / f"{os.getpid()}.json").write_text(json.dumps(data))

    atexit.register(dump)


if _DIR:
    _install(Path(_DIR))
