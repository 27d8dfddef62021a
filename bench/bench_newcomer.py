"""How long a moving bank's newcomer takes from the move to its first report, in lockstep.

    .venv/bin/python bench/bench_newcomer.py            # 5 runs with a spare, 5 without
    .venv/bin/python bench/bench_newcomer.py --runs 1   # a quick look, prints only
    .venv/bin/python bench/bench_newcomer.py --secure   # the same in the security profile

A lockstep ``pac run`` of a moving scenario (sim2's numbers, the truth at 6·J0 from 10 s, the
bank J0·{1, 2, 3, 4}, ``[bank] moving = true``, dwell 1 s, 30 s: about three moves a run — one
near the start (J0, the truth then, leads on the bank's lower edge, so the rule extends below
it) and two after the change). A move decided at tick k holds u(k) until the newcomer is up and
heard (docs/protocol.md §6.9); the plant's latency of tick k (z(k) published → u(k) applied) is
then the newcomer's start-up, and its report of tick k + 1 is its first. *hold* is that latency
minus the run's median tick latency (measured in the same run: the baseline), and the table says
in how many moves the newcomer's first report was the one of tick k + 1 (what lockstep equality
with the engine needs). With ``--spares 1`` (``pac run``'s default) the first move goes to the
ready spare and the second to the replacement spare if it is ready by then, else a cold ``pac
worker --theta``; with no spare every newcomer starts cold — the baseline. A full run rewrites
the section "## Moving bank: newcomers" of ``docs/benchmarks.md``; with ``--secure`` the runs
are in the security profile (``pac certs`` of the scenario: a certificate per slot; the spare
opens its slot's session only once told the slot, docs/security.md §12) and the section is
"## Moving bank: newcomers, secure profile".

Every process is started by ``pac.deploy.run.DistributedRun`` and ended by its supervisor (by
pid); the port comes from ``pac.bus.free_tcp_port``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import report  # bench/ is on sys.path when run as a script

from pac import wire
from pac.bus import free_tcp_port, security
from pac.core import scenario
from pac.deploy.run import RunConfig, run

SCENARIO = """
name = "newcomer"
dt = 0.1
duration = 30.0
[hypotheses]
J_factors = [1.0, 2.0, 3.0, 4.0]
[[truth]]
J = 2560.0
[[truth]]
t_start = 10.0
J = 15360.0
[bank]
moving = true
dwell = 1.0
"""


@dataclass(frozen=True)
class Move:
    spares: int
    k: int
    hold_s: float  # latency of tick k minus the run's median
    median_s: float
    first_report_next_tick: bool


def measure(spares: int, runs: int, work: Path, certs: Path | None = None) -> list[Move]:
    path = work / "newcomer.toml"
    path.write_text(SCENARIO)
    sc = scenario.load(path)
    if certs is not None and not certs.exists():  # one per slot: the moving bank's identities
        security.issue(certs, security.mesh_identities(
            wire.worker_key_ids(sc.hypothesis_ids, True), ["a", "b"]))
    scheme = "tcp" if certs is None else "tls"
    out = []
    for i in range(runs):
        cfg = RunConfig(scenario=sc, out=work / f"s{spares}_{i}", speed=None, seed=i,
                        spares=spares, endpoint=f"{scheme}/127.0.0.1:{free_tcp_port()}",
                        secure=certs)
        sim = run(cfg, timeout=180.0)
        latency = np.asarray(sim["latency_s"], dtype=float)
        moves = sim.summary["bank"]["moves"]
        held = {m["k"] for m in moves}
        median = float(np.nanmedian([v for k, v in enumerate(latency) if k not in held]))
        alive = np.asarray(sim["alive"], dtype=bool).reshape(sc.steps, -1)
        for m in moves:
            k = int(m["k"])
            nxt = k + 1 < sc.steps and bool(alive[k + 1, int(m["index"])])
            out.append(Move(spares, k, float(latency[k]) - median, median, nxt))
        print(f"spares={spares} run {i}: " + ", ".join(
            f"k={mv.k} hold {mv.hold_s * 1e3:.0f} ms" for mv in out[-len(moves):])
            + f" (median tick {median * 1e3:.1f} ms)", flush=True)
    return out


def render(results: dict[int, list[Move]], load: tuple[float, float],
           info: dict[str, str], secure: bool = False) -> str:
    rows = []
    for spares, moves in results.items():
        hold = np.array([m.hold_s for m in moves])
        hold = hold[np.isfinite(hold)]  # a move's tick missed (the hold gave up): no latency
        first = sum(m.first_report_next_tick for m in moves)
        s = report.spread(hold)
        rows.append([f"{spares} spare" + ("" if spares == 1 else "s") if spares else
                     "no spare (every newcomer cold)", str(len(moves)),
                     " / ".join(f"{s[q] * 1e3:.0f}" for q in ("p50", "p90", "max")) + " ms",
                     report.ms(float(np.median([m.median_s for m in moves]))),
                     f"{first} of {len(moves)}"])
    spare = np.nanmedian([m.hold_s for m in results.get(1, [])] or [np.nan])
    cold = np.nanmedian([m.hold_s for m in results.get(0, [])] or [np.nan])
    return "\n".join([
        "## Moving bank: newcomers" + (", secure profile" if secure else ""),
        "",
        *(["In the security profile (`--secure`, `pac certs` of the scenario: a certificate per "
           "slot, docs/security.md §12): the same runs, over TLS; the spare is ready (imports, "
           "offline sequences) without a session and opens its slot's once told the slot.", ""]
          if secure else []),
        "From a move to the newcomer's first report (`bench/bench_newcomer.py`): a lockstep "
        "`pac run` of a moving scenario (the truth at 6·J0 from 10 s, bank J0·{1, 2, 3, 4}, "
        "dwell 1 s; about three moves per run, the first near the start). Fusion holds u(k) of "
        "the move's tick until the newcomer is up and heard (docs/protocol.md §6.9); *hold* is "
        "the plant's latency of that tick minus the run's median tick latency (the baseline, "
        "same run). With a spare the first newcomer is the ready spare (told its id, θ and join"
        " tick on stdin), the second the replacement spare if it is ready by then, else a cold "
        "`pac worker --theta`.",
        "",
        report.table(["workers", "moves", "hold p50 / p90 / max", "median tick",
                      "first report at k + 1"], rows),
        "",
        f"Median hold with a spare / without: {report.ratio(cold, spare):.1f}× faster with "
        f"one. {report.machine_line(info, report.PACKAGES)}; load average "
        f"{load[0]:.2f} → {load[1]:.2f}.",
        "",
    ])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5, help="runs per configuration (5)")
    ap.add_argument("--secure", action="store_true",
                    help="in the security profile (certificates per slot, over TLS)")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="where benchmarks.md goes (default: docs/ for a full run of 5 runs, "
                         "else nothing is written)")
    args = ap.parse_args(argv)
    load0 = report.load1()
    work = Path(tempfile.mkdtemp(prefix="bench_newcomer_"))
    certs = work / "certs" if args.secure else None
    results = {spares: measure(spares, args.runs, work, certs) for spares in (1, 0)}
    section = render(results, (load0, report.load1()), report.machine_info(), args.secure)
    print()
    report.publish(section, args.out_dir or (report.DOCS if args.runs >= 5 else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
