"""The fusion service's logic, free of any transport: Lainiotis fusion over the live bank.

For tick k with A(k) the hypotheses that are alive and reported (docs/architecture.md §4):

    log p_i(k) = log p_i(k−1) + ℓ_i − logsumexp_{j∈A(k)} (log p_j(k−1) + ℓ_j)   (eq. 6)
    then the floor; u(k) = Σ p_i u_i(k) (eq. 5); x̂, P blended over A(k).

A hypothesis missing from A(k) carries no probability in the control of tick k. If its
liveliness token is still up (a late report, a hung worker) it keeps its probability for when
it reports again; if its token is gone (killed, cut off past the lease) it leaves the bank and
re-enters at the floor ε when it is back. With no report at all the control is the safe
fallback ``u = 0`` (no rudder command: the heading dynamics are damped, the vehicle holds
still rather than acting on a stale estimate), flagged ``fallback``; the posterior is kept for
when workers return, and the last fused estimate is held as the tick's state for their
hand-off.

A moving bank (the scenario's ``[bank] moving``, :mod:`pac.core.moving`): the slots are a
:class:`~pac.core.moving.BankState`. After fusing tick k the rule looks at the tracked
posterior p(k) over the slots in slot order; on a move decided at k the newcomer takes the
retired slot's index from k + 1, and its slot's log p is set to −inf at once, so that its first
report enters it at the floor ε and the others share 1 − ε (``partition.enter_at_floor``: the
path of any worker that (re)joins).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass

import numpy as np

from pac import wire
from pac.core import moving, partition
from pac.core.scenario import Scenario

#: The control published when no hypothesis reported for a tick.
FALLBACK_CONTROL = 0.0


#: A report's θ equals its slot's within this relative tolerance.
THETA_RTOL = 1e-9


@dataclass(frozen=True)
class FusedTick:
    control: wire.FusionControl
    state: wire.FusionState | None
    move: moving.Move | None = None  # decided at this tick: effective from the next


class FusionCore:
    """Posterior over the bank's hypotheses (the scenario's, or a moving bank's slots), fused
    one tick at a time."""

    def __init__(self, sc: Scenario, fid: str, run: str, epoch: int = 1) -> None:
        self.rule, self.dt = sc.bank, sc.dt
        self.parameters = sc.model.parameters
        self.bank = moving.BankState.initial(sc.hypotheses)
        self._slots_changed()
        self.fid, self.run = fid, run
        self.epoch = epoch  # of the ticks fused: the plant's, as the service's clock holds it
        self.floor, self.switch = sc.floor, sc.switch_probability
        self.logp = partition.uniform_log_prior(len(self.ids))
        self.last_k: int | None = None
        self.state: wire.FusionState | None = None
        self.fallbacks = 0
        self.n = sc.model.n
        self.prior_x = tuple(float(v) for v in sc.x0_hat)
        self.prior_P = tuple(tuple(float(v) for v in row) for row in sc.P0)

    @property
    def bank_moves(self) -> bool:
        return self.rule.moving

    def _slots_changed(self) -> None:
        self.ids = self.bank.ids
        self.index = {wid: i for i, wid in enumerate(self.ids)}

    def slot(self, wid: str) -> moving.Slot | None:
        i = self.index.get(wid)
        return None if i is None else self.bank.slots[i]

    def theta_matches(self, wid: str, theta: Mapping[str, float]) -> bool:
        """Whether a report's θ is its slot's, parameter by parameter (any θ of a fixed
        bank's id: the plausibility check covers it)."""
        slot = self.slot(wid)
        if slot is None or not self.bank_moves:
            return slot is not None
        if len(theta) != len(self.parameters):
            return False
        for name, want in zip(self.parameters, slot.theta, strict=True):
            got = theta.get(name)
            if got is None or not abs(got - want) <= THETA_RTOL * want:
                return False
        return True

    def bank_message(self, k: int, move: moving.Move | None = None) -> wire.Bank:
        """The bank as published on ``fusion/<fid>/bank``, from tick ``k`` on."""
        snap = wire.bank_snapshot(self.bank, self.parameters)
        return wire.Bank(run=self.run, epoch=self.epoch, k=k, fid=self.fid, slots=snap.slots,
                         leader=snap.leader, streak=snap.streak, added=snap.added,
                         move=None if move is None else wire.bank_move(move, self.parameters))

    def adopt(self, state: wire.FusionState) -> None:
        """Continue from another replica's fused state (its posterior, estimate, tick, and
        a moving bank's slots and rule memory: a slot that is new in it enters at the
        floor)."""
        if self.bank_moves and state.bank is not None:
            self.bank = wire.bank_state(state.bank, self.parameters)
            self._slots_changed()
        logp = np.full(len(self.ids), -np.inf)
        for wid, p in state.posterior.items():
            if wid in self.index and p > 0.0:
                logp[self.index[wid]] = np.log(p)
        if np.isfinite(logp).any():
            self.logp = logp
        self.last_k = state.k
        self.state = wire.FusionState(run=self.run, epoch=self.epoch, k=state.k, fid=self.fid,
                                      x=state.x, P=state.P, posterior=state.posterior,
                                      bank=self._snapshot(), chains=state.chains)

    def _snapshot(self) -> wire.BankSnapshot | None:
        return wire.bank_snapshot(self.bank, self.parameters) if self.bank_moves else None

    def leave(self, wid: str) -> None:
        """Take a worker out of the bank (quarantined): it re-enters at the floor."""
        i = self.index.get(wid)
        if i is not None:
            self.logp = self.logp.copy()
            self.logp[i] = -np.inf

    def fuse(self, k: int, reports: Mapping[str, wire.WorkerReport], *, rejected: int = 0,
             present: Collection[str] = (), implausible: Mapping[str, int] | None = None,
             quarantined: Collection[str] = (), readopted: int = 0) -> FusedTick:
        """Fuse the reports of tick k (wid → report; unknown wids are ignored).

        ``present``: the workers whose liveliness token is up. One of them without a report
        for k (late: excluded by the deadline) keeps its probability for when it is back; a
        worker without a token is gone, and re-enters at the floor. ``implausible`` (reports
        rejected per worker so far), ``quarantined`` and ``readopted`` go into the control as
        they are."""
        H = len(self.ids)
        alive = [False] * H
        ll, u = [0.0] * H, [0.0] * H
        x: list[tuple[float, ...]] = [()] * H
        P: list[tuple[tuple[float, ...], ...]] = [()] * H
        for wid, rep in reports.items():
            i = self.index.get(wid)
            if i is None or rep.k != k:
                continue
            alive[i] = True
            ll[i], u[i], x[i], P[i] = rep.loglik, rep.u, rep.x, rep.P
        live_ids = tuple(wid for wid, a in zip(self.ids, alive, strict=True) if a)
        missing = tuple(wid for wid, a in zip(self.ids, alive, strict=True) if not a)
        self.last_k = k
        if not live_ids:
            self.fallbacks += 1
            # Hold the last fused estimate (the prior before any) as the tick's state, so that
            # workers coming back after a total outage can hand off from it.
            x_held = self.state.x if self.state else self.prior_x
            P_held = self.state.P if self.state else self.prior_P
            control = wire.FusionControl(
                run=self.run, epoch=self.epoch, k=k, fid=self.fid, u=FALLBACK_CONTROL, posterior={},
                x=x_held, alive=(), missing=missing, fallback=True, rejected=rejected,
                implausible=dict(implausible or {}), quarantined=tuple(quarantined),
                readopted=readopted,
            )
            self.state = wire.FusionState(run=self.run, epoch=self.epoch, k=k, fid=self.fid,
                                          x=x_held, P=P_held, posterior={}, bank=self._snapshot())
            return FusedTick(control, self.state)
        prev = self.logp
        for joining in [i for i, (a, v) in enumerate(zip(alive, prev.tolist(), strict=True))
                        if a and not math.isfinite(v)]:
            prev = partition.enter_at_floor(prev, joining, self.floor)  # a (re)joining worker
        prev_f = prev.tolist()
        held = [wid in present and not a and math.isfinite(v)
                for wid, a, v in zip(self.ids, alive, prev_f, strict=True)]
        logp = partition.posterior_update_floats(
            prev_f, ll, floor=self.floor, switch_probability=self.switch, alive=alive, held=held)
        self.logp = np.array(logp)
        # The control and the published posterior are over the hypotheses that reported.
        p, u_fused, xf, Psym = partition.fuse_floats(logp, alive, u, x, P)
        posterior = {wid: p[i] for i, wid in enumerate(self.ids) if alive[i]}
        tracked = [math.exp(v) for v in logp]
        state_posterior = {wid: tracked[i] for i, wid in enumerate(self.ids)
                           if logp[i] != -math.inf}
        x_t = tuple(xf)
        control = wire.FusionControl(
            run=self.run, epoch=self.epoch, k=k, fid=self.fid, u=u_fused, posterior=posterior,
            x=x_t, alive=live_ids, missing=missing, fallback=False, rejected=rejected,
            implausible=dict(implausible or {}), quarantined=tuple(quarantined),
            readopted=readopted,
        )
        move = self._decide(k, tracked) if self.bank_moves else None
        P_t = tuple(tuple(row) for row in Psym)
        chains = {wid: x[i] for i, wid in enumerate(self.ids) if alive[i]}
        try:
            self.state = wire.FusionState(
                run=self.run, epoch=self.epoch, k=k, fid=self.fid, x=x_t, P=P_t,
                posterior=state_posterior, bank=self._snapshot(), chains=chains)
        except wire.WireError:  # over a message's size with the chains (n × N large)
            self.state = wire.FusionState(
                run=self.run, epoch=self.epoch, k=k, fid=self.fid, x=x_t, P=P_t,
                posterior=state_posterior, bank=self._snapshot())
        return FusedTick(control, self.state, move)

    def _decide(self, k: int, p: list[float]) -> moving.Move | None:
        """The rule after p(k) (eq. 6 + floor, every slot in slot order; a slot without
        probability 0): on a move the newcomer's slot leaves the posterior now and enters at
        the floor with its first report (docs/protocol.md §6.9)."""
        self.bank, move = moving.decide(self.bank, k, p, self.rule, self.dt)
        if move is not None:
            self.logp = self.logp.copy()
            self.logp[move.index] = -np.inf
            self._slots_changed()
        return move
