"""The end-of-run summary shared by `pac simulate`, `pac run` and `pac demo`
(pac.cli.summary), and the demo's table of claims measured on a run (pac.cli.demo), on
synthetic results shaped as ``summary.json`` and ``runs.npz`` (docs/architecture.md §6)."""

from __future__ import annotations

import io
import re
from typing import Any

import numpy as np
import pytest
from rich.console import Console

from pac.cli import demo, summary

IDS = ["j1", "j2", "j3", "j4"]
DT = 0.1


def text(renderable: Any, width: int = 160) -> str:
    console = Console(width=width, record=True, color_system=None, file=io.StringIO())
    console.print(renderable)
    return console.export_text()


def summary_json(*, loop: dict[str, Any] | None = None, to_09: float | None = 4.8,
                 mc: int = 1) -> dict[str, Any]:
    s: dict[str, Any] = {
        "scenario": "sim2", "engine": "distributed" if loop else "inprocess", "mc": mc,
        "steps": 900, "dt_s": DT, "seed": 0, "wall_s": 31.25,
        "hypotheses": [{"id": w, "J": 2560.0 * (i + 1), "C": 150.0}
                       for i, w in enumerate(IDS)],
        "segments": [
            {"t_start_s": 0.0, "J_true": 2560.0, "C_true": 150.0, "true_index": 0,
             "true_id": "j1", "time_to_largest_s": 0.1, "time_to_p90_s": 0.6},
            {"t_start_s": 30.0, "J_true": 10240.0, "C_true": 150.0, "true_index": 3,
             "true_id": "j4", "time_to_largest_s": None if to_09 is None else 0.7,
             "time_to_p90_s": to_09},
        ],
        "ticks_without_control": 0, "heading_estimate_mse_deg2": 0.0311,
        "control_rms_error_vs_known_J_V": 1.064,
        "cost": {"adaptive": {"mean": 79310.0, "std": 0.0}},
    }
    if loop is not None:
        s["loop"] = loop
    return s


def loop_json(*, missed: int = 0, fault_tick: int = 400) -> dict[str, Any]:
    return {"ticks": 900, "missed_ticks": missed, "fallback_ticks": 0,
            "mode": "realtime x4", "plant_deadline_s": 0.0225,
            "latency_s": {"p50": 0.0105, "p99": 0.0216},
            "faults": [{"target": "worker-j4", "action": "kill", "at_s": 40.0,
                        "tick": fault_tick, "pid": 1609,
                        "sent_monotonic": 1000.0 + fault_tick * 0.025 + 0.01}],
            "restarts": {"worker-j4": 1, "worker-j1": 0}}


# ---------------------------------------------------------------------------------------------
# the summary


def test_one_run_is_singular_and_never_reads_never_reached() -> None:
    s = summary_json(to_09=None)
    assert summary.headline(s, "out/x") == (
        "sim2: inprocess engine, 1 run × 900 ticks in 31.250 s (seed 0) -> out/x")
    body = text(summary.summary_table(s))
    assert "from 30 s: J = 10240 (j4)" in body
    assert "never the largest, never reached 0.9" in body
    assert "after never" not in body
    assert "largest after 0.1 s, ≥ 0.9 after 0.6 s" in body
    assert summary.plural(2, "run") == "2 runs" and summary.plural(0, "tick") == "0 ticks"


def test_the_engine_summary_has_no_loop_rows() -> None:
    body = text(summary.summary_table(summary_json(mc=100)))
    assert "heading MSE (eq. 10), deg²" in body and "0.0311" in body
    assert "adaptive 7.931e+04" in body
    assert "missed control ticks" not in body and "restarts" not in body


def test_the_distributed_summary_adds_the_loop() -> None:
    s = summary_json(loop=loop_json(missed=3))
    body = text(summary.summary_table(s))
    assert "900 ticks (realtime x4)" in body
    assert re.search(r"missed control ticks +3 ", body)
    assert "p50 10.50 ms / p99 21.60 ms" in body
    assert "kill worker-j4 (pid 1609) at tick 400" in body
    assert "worker-j4 ×1" in body and "worker-j1" not in body


def test_print_summary_keeps_the_headline_on_one_line() -> None:
    out = io.StringIO()
    console = Console(width=40, file=out, color_system=None)
    long_dir = "out/" + "d" * 60
    summary.print_summary(summary_json(), long_dir, console)
    first = out.getvalue().splitlines()[0]
    assert first.startswith("sim2: inprocess engine") and first.endswith(long_dir)


def test_simulate_run_and_demo_print_the_one_summary() -> None:
    from pac.cli import run, simulate

    assert simulate.print_summary is summary.print_summary
    assert run.print_summary is summary.print_summary
    assert demo.print_summary is summary.print_summary


# ---------------------------------------------------------------------------------------------
# the demo's claims


def run_arrays(*, kill: int = 400, out_ticks: int = 1, back_ticks: int | None = 4,
               won_at: int | None = 458) -> dict[str, np.ndarray]:
    """900 ticks at x4 (25 ms a tick): j4 killed at tick ``kill``, out of the posterior from
    ``kill + out_ticks``, back ``back_ticks`` later (None: never), ≥ 0.9 from ``won_at``."""
    S, H = 900, 4
    t = np.round(np.arange(S) * DT, 10)
    alive = np.ones((S, H), dtype=bool)
    post = np.full((S, H), 0.25)
    post[300:, :] = [0.001, 0.001, 0.003, 0.995]
    left = kill + out_ticks
    if back_ticks is None:
        alive[left:, 3] = False
    else:
        alive[left:left + back_ticks, 3] = False
    post[left:, :] = [0.001, 0.001, 0.997, 0.001]
    if won_at is not None:
        post[won_at:, :] = [0.001, 0.001, 0.003, 0.995]
    post[~alive] = 0.0
    return {"t": t, "alive": alive, "posterior": post[None],
            "published_monotonic": 1000.0 + np.arange(S) * 0.025}


def test_every_claim_held() -> None:
    claims = demo.fault_claims(run_arrays(), summary_json(loop=loop_json()), spares=1)
    assert [c.held for c in claims] == [True, True, True, True]
    by = {c.claim: c.measured for c in claims}
    assert by["no control tick missed"] == "0 missed of 900 ticks"
    assert by["j4 leaves the posterior within 2 ticks"] == "excluded after 1 tick"
    # back at tick 405: 5 ticks after the kill, 0.115 s after the signal (sent 10 ms into 400)
    assert by["a ready spare takes the id j4: back within 1 s"] == (
        "back after 0.12 s (5 ticks, 0.5 s of simulated time)")
    assert by["it wins the posterior back: ≥ 0.9 again before the end"] == (
        "at t = 45.8 s, 5.8 s after the kill")
    assert demo.verdict(claims, summary_json(loop=loop_json())) == "every claim held (4 of 4)."
    table = text(demo.claims_table(claims))
    assert table.count("yes") == 4 and "NO" not in table


def test_claims_that_did_not_hold_are_said_plainly() -> None:
    s = summary_json(loop=loop_json(missed=49))
    claims = demo.fault_claims(run_arrays(out_ticks=5, back_ticks=360, won_at=None), s,
                               spares=1)
    held = {c.claim: c.held for c in claims}
    assert held == {"no control tick missed": False,
                    "j4 leaves the posterior within 2 ticks": False,
                    "a ready spare takes the id j4: back within 1 s": False,
                    "it wins the posterior back: ≥ 0.9 again before the end": False}
    by = {c.claim: c.measured for c in claims}
    assert by["no control tick missed"] == "49 missed of 900 ticks"
    assert by["j4 leaves the posterior within 2 ticks"] == "excluded after 5 ticks"
    assert by["a ready spare takes the id j4: back within 1 s"].startswith("back after 9.1")
    assert by["it wins the posterior back: ≥ 0.9 again before the end"] == (
        "never reached 0.9 again; 0.001 at the end")
    table = text(demo.claims_table(claims))
    assert table.count("NO") == 4
    words = demo.verdict(claims, s)
    assert words.startswith("4 claims of 4 did not hold: no control tick missed (49 missed")
    assert "deadline (22.5 ms here, realtime x4)" in words


def test_a_worker_never_back_and_a_fresh_restart() -> None:
    s = summary_json(loop=loop_json())
    never = demo.fault_claims(run_arrays(back_ticks=None, won_at=None), s, spares=1)
    assert [(c.measured, c.held) for c in never[2:]] == [
        ("never back", False), ("never reached 0.9 again; 0.000 at the end", False)]
    fresh = demo.fault_claims(run_arrays(back_ticks=360, won_at=800), s, spares=0)
    assert fresh[2].claim == "restarted afresh, j4 is back before the end" and fresh[2].held
    assert fresh[3].held and fresh[3].measured == "at t = 80.0 s, 40.0 s after the kill"


def test_a_spare_in_time_means_the_worker_never_left() -> None:
    claims = demo.fault_claims(run_arrays(out_ticks=900, won_at=None),
                               summary_json(loop=loop_json()), spares=1)
    assert [(c.measured, c.held) for c in claims[1:3]] == [
        ("never left: its reports went on", True), ("never out of the posterior", True)]


def test_without_a_worker_kill_only_the_missed_ticks_are_claimed() -> None:
    loop = {**loop_json(), "faults": []}
    claims = demo.fault_claims(run_arrays(), summary_json(loop=loop), spares=1)
    assert [c.claim for c in claims] == ["no control tick missed"]


@pytest.mark.parametrize(("t", "true_id"), [(0.0, "j1"), (29.9, "j1"), (30.0, "j4"),
                                            (89.9, "j4")])
def test_true_model_at_a_time(t: float, true_id: str) -> None:
    assert demo.true_id_at(summary_json(), t) == true_id


def test_the_default_fault_leaves_time_to_win_the_posterior_back() -> None:
    """The kill comes after the change of J (30 s) and at least 40 s before the end (90 s):
    a fresh restart took 36 s of simulated time on a loaded machine, identification ~5 s."""
    fault = demo.Fault.parse(demo.DEFAULT_FAULT)
    assert fault.target == "worker-j4" and fault.action == "kill"
    assert 30.0 < fault.at_s <= 90.0 - 40.0
