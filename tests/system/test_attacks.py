"""The attacks of docs/security.md on a real ``pac run`` loop, from outside (tests/attacks.py).

Each test runs sim1 (20 s, 200 ticks, unless the attack needs longer) as separate OS
processes (``pac.deploy.run.DistributedRun``: plant, workers j1-j4, fusion replicas a and b) and one
attacker: a zenoh session of its own on the run's mesh, plain profile, that knows what anyone
on the mesh can see (the run id, the tick, other processes' messages). What every test asserts:

* the run finishes (the plant exits 0 within a bound: an attack that stalls the loop is a
  failure, not a hang of the suite) and no process was restarted (but the one the test kills);
* where the attacker's message must be refused: the lockstep trajectory (z, u, x_true, x_hat,
  posterior) equals the in-process engine ``pac.engine.simulate.simulate(sc, mc=1, seed,
  compare=False)`` for the same seed to 1e-9 (README, "The distributed loop": a fault-free
  lockstep run reproduces it; tests/system/test_hostile.py) and no tick is missed;
* in real time, the loop's own figures: missed ticks, latency, memory.

Every run uses ``pac run``'s deadlines: in lockstep fusion 1 s and plant 2 s, in real time
half a period and 0.9 period. The bench (bench/bench_attacks.py) runs the same cases, with
baselines without attacker, and docs/security.md has its table of what each attack gets
and what it got before its defence.
"""

from __future__ import annotations

from pathlib import Path

import attacks  # tests/attacks.py
import numpy as np
import pytest
from attacks import Outcome

pytestmark = pytest.mark.slow


def run(name: str, tmp_path: Path) -> Outcome:
    out = attacks.run_case(attacks.CASES[name], tmp_path / "run")
    loop = out.loop
    print(f"\n{name}: finished {out.finished} (exit {out.exit_code}) in {out.wall_s:.1f} s, "
          f"{out.ticks} ticks, missed {out.missed}, restarts {out.restarted or 'none'}, "
          f"fusion RSS growth { {k: round(v, 1) for k, v in out.fusion_rss_growth_mb.items()} }"
          f" MB, plant log +{out.plant_log_growth_bytes} B, attacker {out.stats}, loop "
          f"latency {loop.get('latency_s')}, rejected {loop.get('rejected')}")
    return out


def describe(o: Outcome) -> str:
    return (f"{o.case}: finished={o.finished} exit={o.exit_code} error={o.error} "
            f"ticks={o.ticks} missed={o.missed} restarts={o.restarted} attacker={o.stats}")


def assert_finished(o: Outcome, *, restarted: dict[str, int] | None = None) -> None:
    """The attacker did what it meant to, the plant exited 0 within the case's bound, and no
    process was restarted but those in ``restarted`` (name -> count)."""
    assert not o.attack_errors, o.attack_errors
    assert not any("not_started" in s for s in o.stats.values()), describe(o)
    assert o.finished, (f"the run did not finish within {attacks.CASES[o.case].timeout} s "
                        f"of its first tick: {describe(o)}")
    assert o.exit_code == 0, describe(o)
    assert o.sim is not None, describe(o)
    assert o.restarted == (restarted or {}), describe(o)


def assert_refused(o: Outcome) -> None:
    """The attack had no effect on the lockstep trajectory: the engine's (given the operator's
    real command, if the run had one), to 1e-9."""
    assert o.sim is not None and o.lockstep
    loop = o.loop
    assert loop["ticks"] == o.sim["t"].size == round(attacks.CASES[o.case].duration / 0.1)
    ref = o.reference()
    for key in attacks.COMPARED:
        np.testing.assert_allclose(o.sim[key], ref[key], rtol=0, atol=attacks.ENGINE_ATOL,
                                   err_msg=f"{key} ({describe(o)})")
    assert loop["missed_ticks"] == 0 and not o.sim["missed"].any(), describe(o)


# 1. heading commands -----------------------------------------------------------------------

@pytest.mark.parametrize("case", [c.name for c in attacks.TOGETHER])
def test_1_2_4_forged_commands_reports_and_controls_are_refused(case: str, tmp_path: Path
                                                                ) -> None:
    """Three independent forgeries in one lockstep run (attacks.TOGETHER), each refused:

    1. ``{v: 1, psi_cmd: ...}`` on cmd/heading beyond ±180° (the default limit of commands:
       1e308, or +1e6 then -1e6): the schedule's command stays in force;
    2. reports of j1 with this run's id that j1 did not send, for a tick ahead: finite
       extremes (x = 1e308, P = 1e308·I, u = 1e308), or a real report's copy with ℓ = +50
       (impossible: ℓ ≤ -½·ln(2πR)), each re-sent until its tick is fused, so that fusion
       holds the forgery when it fuses (tests/attacks.py, _resend_until_fused);
    4. for every tick from 20, as soon as its measurement is seen, a FusionControl of that
       tick with u = 50: on fusion/a/control saying fid "b" (key and payload disagree), or on
       fusion/evil/control from a replica the run does not have, with attack 12's forged Banks
       of fusion/evil (at ticks 5 and 30): the plant applies none, a fixed bank does not move;
    2. (the first loop) from tick 20, at each z(k), batches of reports on worker/<id>/reports
       (docs/protocol.md §6.3.1): junk bytes, entries of j2 (tick k) and j3 (k + 1) every
       offline rule accepts but no filter made, a batch of ids not in the bank, one of 65
       entries: each replica refuses them, counting each entry by its reason (the forged
       ones ``implausible``), and every worker is fused on every tick.
    """
    o = run(case, tmp_path)
    assert_finished(o)
    assert_refused(o)
    batches = o.stats.get("report-batches")
    if batches is not None:
        assert batches["sent"] >= 4 * 20, batches
        assert_every_worker_fused_every_tick(o)
        for fid in ("a", "b"):
            refused = o.loop["services_rejected"][f"fusion-{fid}"]
            # the junk is refused whatever the tick; a forged entry only when it is not late
            assert refused.get("msgpack", 0) >= 20 and refused.get("implausible", 0) >= 1, (
                fid, refused)


def test_1_heading_command_flood_keeps_the_plant_log_small(tmp_path: Path) -> None:
    """20 000 out-of-range commands, as fast as the attacker's session takes them: refused,
    and the plant's log (logs/plant.log of the run) grows by less than 50 kB (a plant that logs
    every command it drains at INFO, 78 bytes a line, grows it by 267-408 kB: docs/security.md)."""
    o = run("heading flood 20000 x ±1e6", tmp_path)
    flood = o.stats["heading-flood"]
    assert flood["sent"] == 20_000, flood
    assert_finished(o)
    assert o.plant_log_growth_bytes < attacks.FLOOD_LOG_BOUND_BYTES, o.plant_log_growth_bytes
    assert_refused(o)


# 2. worker reports -------------------------------------------------------------------------

def test_2_forged_future_worker_reports_are_refused(tmp_path: Path) -> None:
    """Copies of j1's real report for its future ticks k+1 … k+50 with ℓ = +50, published
    once, ahead of time (the other forged reports: test_1_2_4)."""
    o = run("report j1 future k+1..k+50 loglik +50", tmp_path)
    assert_finished(o)
    assert_refused(o)


# 3. measurements ---------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["measurement k+999999 lockstep", "measurement k+500 lockstep"])
def test_3_far_ahead_measurement_is_refused_in_lockstep(case: str, tmp_path: Path) -> None:
    """A real measurement re-published once with k + 999 999 (within MAX_TICK_JUMP) or
    k + 500: not a tick of this loop (a fusion that took it would fuse the forged tick at its
    deadline and count every real report late afterwards: the loop stalls). Every worker and replica
    counts the forgery in the summary's ``refused_measurements`` (``tick``)."""
    o = run(case, tmp_path)
    assert_finished(o)
    assert_refused(o)
    refused = o.loop["refused_measurements"]
    services = [n for n in o.names if n.startswith(("worker-", "fusion-"))]
    assert sorted(refused) == sorted(services), refused  # every one wrote its statistics
    for name in services:
        assert refused[name].get("tick", 0) >= 1, (name, refused)


@pytest.mark.parametrize("case", ["measurement k+999999 real time x2",
                                  "measurement k+500 real time x2"])
@pytest.mark.serial
def test_3_far_ahead_measurement_costs_at_most_two_ticks_in_real_time(case: str,
                                                                      tmp_path: Path) -> None:
    """The same in real time at speed 2 (the paced tests' deadlines, attacks.RT) over 10 s:
    at most 2 missed ticks of the 80 after the forgery (a loaded machine can miss one
    anywhere; a loop that took the forged tick would miss every one)."""
    o = run(case, tmp_path)
    assert_finished(o)
    assert o.missed <= 2, describe(o)


def test_3_two_forged_consecutive_measurements_change_nothing_in_lockstep(
        tmp_path: Path) -> None:
    """Two copies of a real measurement with k + 500 and k + 501 (a jump that its next tick
    would confirm): neither carries a control a replica published for its previous tick, so
    no clock moves; lockstep equals the engine, nothing missed."""
    o = run("measurements k+500, k+501 lockstep", tmp_path)
    assert_finished(o)
    assert_refused(o)


@pytest.mark.serial
def test_3_two_forged_consecutive_measurements_in_real_time(tmp_path: Path) -> None:
    """The same in real time at speed 2: at most 2 missed ticks (a loaded machine can miss
    one anywhere), and every worker fused on every tick from the attack on."""
    o = run("measurements k+500, k+501 real time x2", tmp_path)
    assert_finished(o)
    assert o.missed <= 2, describe(o)
    assert o.sim is not None
    start = int(o.stats["measurement+500,+501"]["copied_tick"])
    assert np.asarray(o.sim["alive"])[start:].all(), describe(o)


@pytest.mark.serial
def test_3_replay_of_a_previous_run_under_the_same_run_id_is_refused(tmp_path: Path) -> None:
    """A previous run's measurements, reports and controls (recorded by an outsider, same
    fixed run id, as manifests require) replayed into a fresh run, each at its tick: refused
    as ``epoch`` (the plant counts every replayed control), lockstep equals the engine."""
    o = run("replay of a previous run, same run id", tmp_path)
    assert_finished(o)
    assert_refused(o)
    sent = o.stats["replay"]["sent"]
    assert sent.get("fusion_control", 0) > 0 and sent.get("worker_report", 0) > 0, sent
    assert o.loop["rejected"].get("epoch", 0) >= sent["fusion_control"], describe(o)


# 4. controls -------------------------------------------------------------------------------

def test_4_conflicting_control_of_one_replica_is_counted(tmp_path: Path) -> None:
    """A forged control on fusion/a/control with fid "a" for the right tick: indistinguishable
    from a's own on the plain profile (docs/protocol.md §8.1; the secure profile's access
    control refuses it), so the trajectory is not asserted; but two different controls of one
    replica for one tick must be counted: ``summary["loop"]["conflicts"] > 0``."""
    o = run("control on fusion/a, fid a (conflict)", tmp_path)
    assert_finished(o)
    assert o.loop.get("conflicts", 0) > 0, (
        f"no conflicts counted (loop keys {sorted(o.loop)}): {describe(o)}")
    # with two replicas the first valid control is applied (the forgery, which comes first,
    # drives the lockstep loop ahead of the real replicas), and the real controls that reach
    # the plant before its last tick are compared with it, however late: disagreements
    assert o.sim is not None and int(np.sum(o.sim["u"] == 50.0)) > 0
    assert o.loop["disagreements"] > 0, describe(o) + str(o.loop)


# 5. hand-off state -------------------------------------------------------------------------

@pytest.mark.serial
def test_5_forged_handoff_state_does_not_send_a_restarted_worker_away(tmp_path: Path) -> None:
    """Queryables on fusion/zz/state (a replica the run does not have) and fusion/a/state
    (beside the real one) reply a well-formed FusionState of this run for the tick 10 000
    ahead; the test SIGKILLs worker j2 at tick 30 (lockstep, sim1 over 200 s: its restart
    takes seconds, see attacks.HANDOFF_DURATION_S); the supervisor restarts it, it hands off
    and must be back in the bank: in ``alive`` for the last 50 ticks (a worker that adopted the
    forged tick would never report again, and fusion would wait out its deadline for it on
    every tick: the run would not finish)."""
    o = run("state k+10000 on fusion/zz, fusion/a + kill j2", tmp_path)
    kill = o.stats["kill-worker-j2"]
    assert kill.get("pid"), kill
    assert o.stats["state"].get("declared_at_tick", 10**9) < kill["tick"], o.stats
    assert_finished(o, restarted={"worker-j2": 1})
    assert o.sim is not None
    back = kill.get("back_at_tick")
    assert back is not None and back < o.ticks - 100, (
        f"inconclusive: the restarted j2 was not up 100 ticks before the end (token back at "
        f"tick {back}); the machine is slower than attacks.HANDOFF_DURATION_S allows for")
    alive_j2 = o.sim["alive"][:, 1]
    assert alive_j2[-50:].all(), (
        f"j2 (token back at tick {back}) not in the posterior in the last 50 ticks; in it at "
        f"{int(alive_j2[kill['tick']:].sum())} ticks after the kill: {describe(o)}")


# 6. tokens ---------------------------------------------------------------------------------

def test_6_phantom_tokens_before_the_loop_starts_change_nothing(tmp_path: Path) -> None:
    """Tokens alive/worker/j9, alive/worker/j10, alive/fusion/x, declared as soon as the run's
    processes are launched (before the plant's tick 0): the plant must still wait for the
    real bank, every worker is in the posterior from tick 0, the trajectory is the engine's."""
    o = run("tokens worker/j9, worker/j10, fusion/x before tick 0", tmp_path)
    assert_finished(o)
    assert o.sim is not None
    alive = np.asarray(o.sim["alive"], dtype=bool)
    assert alive.all(), f"(tick, worker) not alive: {np.argwhere(~alive)[:10].tolist()}"
    assert_refused(o)


@pytest.mark.serial
def test_6_duplicate_token_does_not_keep_a_dead_worker_awaited(tmp_path: Path) -> None:
    """A duplicate token alive/worker/j1 from tick 20, then worker-j1:kill-for-good at 4 s, in
    real time at speed 2 (fusion's deadline 40 ms, attacks.RT): once j1's own token is
    gone fusion must stop waiting for it, so at most 3 ticks after the kill have a latency
    above 0.8 x the fusion deadline (a fusion that heeds the duplicate waits out its deadline
    on every tick), and
    no tick is missed."""
    o = run("duplicate token worker/j1 + j1 kill-for-good", tmp_path)
    assert_finished(o)
    assert o.sim is not None
    sent = attacks.fault_sent(o.sim, "worker-j1")
    assert sent is not None, o.loop["faults"]
    assert o.stats["tokens"]["declared_at_tick"] < attacks.KILL_J1_AT_S / 0.1
    threshold = attacks.SLOW_FRACTION * float(o.loop["fusion_deadline_s"])
    slow = attacks.slow_ticks_after(o.sim, sent, threshold)
    after = int(attacks.ticks_after(o.sim, sent).sum())
    print(f"{slow} of {after} ticks after the kill with latency > {threshold * 1e3:.1f} ms")
    assert o.missed == 0, describe(o)
    assert slow <= 3, f"{slow} of {after} ticks after the kill waited out fusion's deadline"


# 7. state queries --------------------------------------------------------------------------

@pytest.mark.serial
def test_7_state_query_flood_leaves_the_loop_and_fusion_memory_alone(tmp_path: Path) -> None:
    """4 threads querying fusion/*/state back to back for 5 s, in real time at speed 2 (sim1
    over 20 s: 10 s of wall time): at most 2 missed ticks, and neither fusion process grows by
    10 MB or more (VmRSS from /proc, sampled every 0.2 s from tick 1)."""
    o = run("state query flood 4 threads x 5 s", tmp_path)
    flood = o.stats["state-query-flood"]
    assert flood.get("queries", 0) > 100, flood
    assert flood["ended_at_tick"] < round(attacks.QUERY_FLOOD_DURATION_S / 0.1) - 1, flood
    assert_finished(o)
    assert o.missed <= 2, describe(o)
    assert max(o.fusion_rss_growth_mb.values()) < 10.0, o.fusion_rss_growth_mb


# 8. plant burst ----------------------------------------------------------------------------

@pytest.mark.serial
def test_8_loop_recovers_after_a_plant_burst(tmp_path: Path) -> None:
    """SIGSTOP the plant for 1.5 s of wall time at tick 30 in real time at speed 2 (30 ticks
    come due; 1.5 s stays inside the 2 s link lease, so no link is dropped), SIGCONT: the
    plant catches up in a burst. The loop must recover: no missed tick among the last 50."""
    o = run("plant SIGSTOP 1 s, burst", tmp_path)
    stall = o.stats["stall-plant"]
    period = 0.1 / attacks.CASES[o.case].speed  # sim1: dt = 0.1 s
    assert stall["stopped_s"] / period >= 20, stall  # at least 20 ticks came due
    assert_finished(o)
    assert o.sim is not None
    assert attacks.missed_in_last(o.sim, 50) == 0, np.flatnonzero(o.sim["missed"]).tolist()


# 9. a babbling or lying worker -------------------------------------------------------------

def assert_every_worker_fused_every_tick(o: Outcome) -> None:
    assert o.sim is not None
    assert o.loop["fallback_ticks"] == 0 and not np.asarray(o.sim["fallback"]).any(), describe(o)
    alive = np.asarray(o.sim["alive"], dtype=bool)
    assert alive.all(), f"(tick, worker) left out: {np.argwhere(~alive)[:10].tolist()}"
    assert o.missed == 0, describe(o)


@pytest.mark.serial  # the in-process babbler must keep pace with the lockstep loop: alone
def test_9_babbling_j1_and_a_drifting_j2_forger_change_nothing(tmp_path: Path) -> None:
    """From tick 20, as soon as z(k) is seen: four reports of j1 for k + 1 that every
    measurement-free rule accepts (they filled fusion's candidate slots, four then, and the real
    report was dropped: j1 quarantined; one alone opened tick k + 1 before z(k + 1) existed
    and every tick fell back to u = 0), and j2's own filter with a heading bias growing
    0.05° a tick, exact P, ℓ at its bound and a consistent u (it steered the heading 9.9°
    off). Lockstep: the engine's trajectory to 1e-9, every worker fused on every tick, no
    fallback, no restart."""
    o = run("j1 babbles 4 reports of k+1 at z(k), j2 forged with a drift", tmp_path)
    assert o.stats["babble-j1"]["sent"] > 100 and o.stats["forger-j2"]["sent"] > 100, o.stats
    assert_finished(o)
    assert_refused(o)
    assert_every_worker_fused_every_tick(o)


@pytest.mark.serial
def test_9_in_real_time_babbling_and_forging_leave_every_worker_fused(tmp_path: Path) -> None:
    """The same (one babbled report a tick) in real time at speed 2: no tick opens before
    its measurement, so every worker is fused on every tick, no fallback, none missed."""
    o = run("j1 babbles 1 report of k+1 at z(k), j2 forged, real time x2", tmp_path)
    assert o.stats["babble-j1"]["sent"] > 50 and o.stats["forger-j2"]["sent"] > 50, o.stats
    assert_finished(o)
    assert_every_worker_fused_every_tick(o)


# 10. the heading schedule and 11. liveliness tokens: bounded resources ----------------------

@pytest.mark.serial  # the in-process attacker must keep pace with the lockstep loop: alone
def test_10_11_far_future_commands_and_a_token_flood_leave_the_loop_alone(tmp_path: Path) -> None:
    """In one lockstep run of sim1 over 400 s, two independent attacks: 66 heading commands
    for far-future ticks (10⁹, 10⁹ − 1, …; 66 > the 64 slots a schedule without a horizon
    had, which they then filled for good), paced under the plant's rate limit, then the
    operator's real command for 500 ticks ahead; then a flood of liveliness tokens
    ``alive/worker/f<i>`` (up to 20 000, as fast as the attacker's session declares them)
    for the rest of the run. The operator's command is applied at its tick, and the
    trajectory is the engine's given that command (``Outcome.reference``) to 1e-9: nothing
    else changed it; no tick missed, no restart. Every process's RSS growth is printed (the
    bench's table in docs/security.md: zenoh keeps a routing entry per foreign token in every
    peer of the mesh, which no setting of the loop's own interests avoids)."""
    o = run("schedule and tokens, one loop", tmp_path)
    assert_finished(o)
    assert o.stats["heading-flood"]["sent"] == attacks.FAR_FUTURE_COMMANDS, o.stats
    # refused for their tick, beyond the horizon (not for anything else about them)
    assert o.loop["rejected"].get("tick", 0) >= attacks.FAR_FUTURE_COMMANDS, o.loop["rejected"]
    assert o.stats["token-flood"]["declared"] > 0, o.stats
    print(attacks._note_resources(o))
    assert o.command is not None and o.sim is not None
    k, psi = o.command
    assert k < o.ticks, f"the operator's command for tick {k} came after the run: {describe(o)}"
    assert o.sim["psi_cmd"][k] == psi and o.sim["psi_cmd"][k - 1] != psi, describe(o)
    assert_refused(o)


# 12. bank moves ----------------------------------------------------------------------------

def test_12_forged_bank_moves_move_nothing(tmp_path: Path) -> None:
    """sim3 (a moving bank) over 4 s in lockstep: the replicas move the bank once (tick 16,
    j4 -> m1, as the engine does); an outsider publishes, at tick 5 and again at 30, on the
    replicas' Bank keys: the true worker retired, an unknown added id, an unknown retired id,
    an added id that exists, key fid a with payload fid b, a bank whose θ names another
    model's parameters, ten moves in a row. Nothing
    crashes or restarts, the trajectory, posterior per slot and bank are the engine's to
    1e-9, no tick is missed, pac run started the engine's newcomer and no other process, and
    every forgery was refused and counted by its reason, by pac run's follower and by the
    plant alike."""
    o = run("forged bank moves (sim3, moving bank, 4 s)", tmp_path)
    assert_finished(o)
    assert_refused(o)
    assert len(o.stats["banks"]["forged_ticks"]) == 2, o.stats
    newcomers = [m["added"]["id"] for m in attacks.engine_moves(attacks.BANK_DURATION_S)]
    assert newcomers == ["m1"] and o.bank_moves == newcomers, o.bank_moves
    ref = attacks.engine_reference(attacks.BANK_DURATION_S, name="sim3")
    np.testing.assert_array_equal(o.sim["bank_J"], ref["bank_J"])
    # the run's processes: plant, j1-j4, a, b, the spare, and the newcomer m1: none that a
    # forgery named
    started = set(o.names) - {"plant", "worker-j1", "worker-j2", "worker-j3", "worker-j4",
                              "fusion-a", "fusion-b", "spare-1"}
    assert started == {"worker-m1"}, o.names
    # per batch: retired true worker and the first of the ten: rule; unknown and existing
    # added ids and the other nine: id; unknown retired id: slot; key fid != payload fid:
    # mismatch; θ naming J and b, not the model's J and C: range (docs/protocol.md §4.5)
    expected = {"mismatch": 2, "range": 2, "rule": 4, "id": 22, "slot": 2}
    assert o.bank_refused == expected, o.bank_refused
    # (the plant's other refusals are the baseline's: the replicas' Banks of tick 0, sent
    # before they know the plant's epoch)
    plant = {k.removeprefix("bank_"): v for k, v in o.loop["rejected"].items()
             if k.startswith("bank_") or k in ("mismatch", "range")}
    assert plant == expected, o.loop["rejected"]


def test_12_a_slot_certificate_speaks_only_for_its_slot_s_occupant(tmp_path: Path) -> None:
    """sim3 (a moving bank) over 4 s in lockstep in the security profile, with real
    certificates: one per slot (``worker-s0`` ... ``worker-s3``), which the newcomer m1 takes
    over from the worker it replaces (j4, slot 3, from tick 17). A session holding
    worker-s3's certificate publishes on slot 3's report key, for ticks 3-30, a copy of every
    real report of j2 (another slot's hypothesis) and, until the move, the same report as m1's
    (the newcomer before the move). Fusion refuses them (``mismatch``: the slot holds another
    hypothesis, counted in the summary's ``services_rejected``), so the trajectory, posterior
    per slot and bank equal the engine's to 1e-9 with no missed tick, no restart and the
    engine's move only."""
    o = run("secure sim3: worker-s3's certificate speaks for j2 and for m1 early", tmp_path)
    assert_finished(o)
    assert_refused(o)
    sent = o.stats["slots"]
    move_k = attacks.engine_moves(attacks.BANK_DURATION_S)[0]["k"]
    assert min(sent["other"]) <= move_k < max(sent["other"]), sent  # before and after
    assert sent["newcomer"] and max(sent["newcomer"]) <= move_k, sent
    newcomers = [m["added"]["id"] for m in attacks.engine_moves(attacks.BANK_DURATION_S)]
    assert newcomers == ["m1"] and o.bank_moves == newcomers, o.bank_moves
    ref = attacks.engine_reference(attacks.BANK_DURATION_S, name="sim3")
    np.testing.assert_array_equal(o.sim["bank_J"], ref["bank_J"])
    # each replica refuses every report for another slot's hypothesis as a mismatch of its
    # slot, and the newcomer's before the move (only one of its move's own tick, sent as the
    # move is being made, could find the slot moved already and count as late)
    for fid in ("a", "b"):
        refused = o.loop["services_rejected"][f"fusion-{fid}"]
        assert refused.get("mismatch", 0) > len(sent["other"]), (fid, refused, sent)


# 13. replicas that lie -----------------------------------------------------------------------

@pytest.mark.parametrize("case", ["control on fusion/c, fid c, 3 replicas (vote)",
                                  "secure: fusion-c's certificate lies, 3 replicas (vote)"])
def test_13_a_lying_replica_is_outvoted(case: str, tmp_path: Path) -> None:
    """Three replicas a, b, c (``--fusion 3``: the plant applies a control two of them agree
    on, docs/protocol.md §3). From tick 20, for every tick as soon as its measurement is seen,
    a FusionControl with u = 50 on fusion/c/control saying fid c: from an outsider's session
    on the plain profile, and in the secure profile from a process holding replica c's own
    certificate (``pac certs``; the access control lets it speak as c). The liar is outvoted:
    the lockstep trajectory is the engine's to 1e-9, no tick is missed, and the ticks c's
    control disagreed with the one applied are counted against c."""
    o = run(case, tmp_path)
    assert_finished(o)
    assert o.stats["control-c-c"].get("sent", 0) > 100, o.stats
    assert_refused(o)
    loop = o.loop
    assert loop["fusion_replicas"] == 3 and loop["no_quorum_ticks"] == 0, loop
    # a forgery that reaches the plant before c's own control is compared and counted against
    # c; one that comes after it is a conflict of c (two controls of one replica for a tick)
    assert loop["disagreements"] > 0 and set(loop["disagreements_by_replica"]) == {"c"}, loop
    assert loop["conflicts"] > 0, loop


# 14. a replica that wakes up stale ----------------------------------------------------------

@pytest.mark.serial
def test_14_a_stopped_replica_readopts_before_its_controls_count(tmp_path: Path) -> None:
    """SIGSTOP fusion-a for 3 s of wall time at tick 40 (real time x2, attacks.RT: 60 ticks
    come due, past the 2 s link lease), SIGCONT. While it is stopped b's controls are
    applied; when it resumes it has fallen behind and re-adopts b's state — following b
    until its links to every worker are back — before it publishes again, so its controls
    never differ from b's: every tick has a control, the trajectory is the engine's to 1e-9
    (a fault-free real-time loop at x2 with a 1 s plant deadline equals it: docs/security.md),
    no disagreement is counted, and the summary counts a's re-adoption. (In lockstep a
    replica catches up from its backlog exactly, without re-adopting: bench_attacks.py's
    lockstep row.)"""
    o = run("fusion-a SIGSTOP 3 s (real time x2)", tmp_path)
    stall = o.stats["stall-fusion-a"]
    assert stall["stopped_s"] >= attacks.STALE_S, stall
    assert_finished(o)
    assert o.sim is not None
    assert stall["resumed_at_tick"] < o.ticks - 30, (
        f"inconclusive: fusion-a resumed at tick {stall['resumed_at_tick']} of {o.ticks}")
    loop = o.loop
    assert o.missed == 0, describe(o)
    assert loop["readoptions"].get("a", 0) >= 1, loop
    assert loop["disagreements"] == 0, loop
    ref = attacks.engine_reference(attacks.CASES[o.case].duration)
    for key in attacks.COMPARED:
        np.testing.assert_allclose(o.sim[key], ref[key], rtol=0, atol=attacks.ENGINE_ATOL,
                                   err_msg=f"{key} ({describe(o)})")
