"""What a message costs in zenoh-python alone, without any of `pac`: one peer session puts a
600-byte payload on a declared publisher to K subscriber processes (peers on explicit loopback
links, gossip and multicast off, zenoh's defaults otherwise), each subscriber's callback only
counting. Printed per K: the CPU of the putting thread per put (median and p90 of 1 000
timed puts), the putting process's CPU per put (every thread: zenoh's tx and others; less the
same pacing loop without puts, measured in the same process), and the K subscriber processes'
CPU per put summed (zenoh's rx threads, the callback thread and the callback), over 1 000 puts
paced 2 ms apart, as a loop at a few hundred ticks a second paces them.

It is the floor under the loop's messages (docs/benchmarks.md, "What a message costs in
zenoh-python"): whatever a service does with a sample, receiving it costs at least this.

    .venv/bin/python bench/bench_put.py --peers 1,2,4,6,8
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import zenoh

from pac.bus import free_tcp_port

KEY = "bench/put"
PAYLOAD = b"x" * 600
PUTS = 1000
PACE_S = 0.002


def config(listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
    c.insert_json5("connect/endpoints", json.dumps([connect] if connect else []))
    return c


def subscriber(port: int) -> None:
    """A subscriber process: counts samples; on each ``mark`` line of stdin prints its CPU
    since the last mark; ends on any other line."""
    session = zenoh.open(config(connect=f"tcp/127.0.0.1:{port}"))
    count = [0]

    def on_sample(_sample: zenoh.Sample) -> None:
        count[0] += 1

    sub = session.declare_subscriber(KEY, on_sample)
    print("ready", flush=True)
    c0 = time.process_time()
    while sys.stdin.readline().strip() == "mark":
        c1 = time.process_time()
        print(c1 - c0, flush=True)
        c0 = c1
    sub.undeclare()
    session.close()


def measure(k: int) -> str:
    port = free_tcp_port()
    session = zenoh.open(config(listen=f"tcp/127.0.0.1:{port}"))
    procs = [subprocess.Popen([sys.executable, __file__, "--_subscriber", str(port)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for _ in range(k)]
    try:
        for p in procs:
            assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        pub = session.declare_publisher(KEY)

        def mark() -> float:
            for p in procs:
                assert p.stdin is not None
                p.stdin.write("mark\n")
                p.stdin.flush()
            return sum(float(p.stdout.readline()) for p in procs if p.stdout is not None)

        time.sleep(1.0)  # every subscriber's declaration has reached the publisher
        for _ in range(200):  # warm-up
            pub.put(PAYLOAD)
            time.sleep(PACE_S)
        own = []
        for _ in range(PUTS):
            t0 = time.thread_time()
            pub.put(PAYLOAD)
            own.append(time.thread_time() - t0)
            time.sleep(PACE_S)
        c0 = time.process_time()
        for _ in range(PUTS):  # the baseline: the pacing alone, in the same process
            time.sleep(PACE_S)
        pacing = (time.process_time() - c0) / PUTS
        mark()
        c0 = time.process_time()
        for _ in range(PUTS):
            pub.put(PAYLOAD)
            time.sleep(PACE_S)
        sender = (time.process_time() - c0) / PUTS - pacing
        receivers = mark() / PUTS
        pub.undeclare()
    finally:
        for p in procs:
            if p.stdin is not None:
                p.stdin.write("end\n")
                p.stdin.flush()
        for p in procs:
            p.wait(10)
        session.close()
    q = statistics.quantiles(own, n=10)
    return (f"{k} subscriber process{'es' if k > 1 else ''}: the putting thread "
            f"{statistics.median(own) * 1e6:.0f} µs (p90 {q[-1] * 1e6:.0f}), the putting "
            f"process {sender * 1e6:.0f} µs, the subscribers "
            f"{receivers * 1e6:.0f} µs in all ({receivers / k * 1e6:.0f} each) per put")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--peers", default="1,2,4,6,8",
                    help="numbers of subscriber processes, comma-separated")
    ap.add_argument("--_subscriber", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._subscriber is not None:
        subscriber(args._subscriber)
        return 0
    for k in (int(x) for x in args.peers.split(",")):
        print(measure(k), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
