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
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pac import wire
from pac.core import partition
from pac.core.scenario import Scenario

Array = NDArray[np.float64]

#: The control published when no hypothesis reported for a tick.
FALLBACK_CONTROL = 0.0


@dataclass(frozen=True)
class FusedTick:
    control: wire.FusionControl
    state: wire.FusionState | None


class FusionCore:
    """Posterior over the scenario's hypotheses, fused one tick at a time."""

    def __init__(self, sc: Scenario, fid: str, run: str) -> None:
        self.ids = sc.hypothesis_ids
        self.index = {wid: i for i, wid in enumerate(self.ids)}
        self.fid, self.run = fid, run
        self.floor, self.switch = sc.floor, sc.switch_probability
        self.logp = partition.uniform_log_prior(len(self.ids))
        self.last_k: int | None = None
        self.state: wire.FusionState | None = None
        self.fallbacks = 0
        self.prior_x = (float(sc.x0_hat[0]), float(sc.x0_hat[1]), float(sc.x0_hat[2]))
        self.prior_P: wire.Mat3 = tuple(  # type: ignore[assignment]
            tuple(float(v) for v in row) for row in sc.P0)

    def adopt(self, state: wire.FusionState) -> None:
        """Continue from another replica's fused state (its posterior, estimate, tick)."""
        logp = np.full(len(self.ids), -np.inf)
        for wid, p in state.posterior.items():
            if wid in self.index and p > 0.0:
                logp[self.index[wid]] = np.log(p)
        if np.isfinite(logp).any():
            self.logp = logp
        self.last_k = state.k
        self.state = wire.FusionState(run=self.run, k=state.k, fid=self.fid, x=state.x,
                                      P=state.P, posterior=state.posterior)

    def leave(self, wid: str) -> None:
        """Take a worker out of the bank (quarantined): it re-enters at the floor."""
        i = self.index.get(wid)
        if i is not None:
            self.logp = self.logp.copy()
            self.logp[i] = -np.inf

    def fuse(self, k: int, reports: Mapping[str, wire.WorkerReport], *, rejected: int = 0,
             present: Collection[str] = (), implausible: Mapping[str, int] | None = None,
             quarantined: Collection[str] = ()) -> FusedTick:
        """Fuse the reports of tick k (wid → report; unknown wids are ignored).

        ``present``: the workers whose liveliness token is up. One of them without a report
        for k (late: excluded by the deadline) keeps its probability for when it is back; a
        worker without a token is gone, and re-enters at the floor. ``implausible`` (reports
        rejected per worker so far) and ``quarantined`` go into the control as they are."""
        H = len(self.ids)
        alive = np.zeros(H, dtype=bool)
        ll, u, x, P = np.zeros(H), np.zeros(H), np.zeros((H, 3)), np.zeros((H, 3, 3))
        for wid, rep in reports.items():
            i = self.index.get(wid)
            if i is None or rep.k != k:
                continue
            alive[i] = True
            ll[i], u[i], x[i], P[i] = rep.loglik, rep.u, rep.x, rep.P
        live_ids = tuple(self.ids[i] for i in np.flatnonzero(alive))
        missing = tuple(self.ids[i] for i in np.flatnonzero(~alive))
        self.last_k = k
        if not alive.any():
            self.fallbacks += 1
            # Hold the last fused estimate (the prior before any) as the tick's state, so that
            # workers coming back after a total outage can hand off from it.
            x_held = self.state.x if self.state else self.prior_x
            P_held = self.state.P if self.state else self.prior_P
            control = wire.FusionControl(
                run=self.run, k=k, fid=self.fid, u=FALLBACK_CONTROL, posterior={},
                x=x_held, alive=(), missing=missing, fallback=True, rejected=rejected,
                implausible=implausible or {}, quarantined=tuple(quarantined),
            )
            self.state = wire.FusionState(run=self.run, k=k, fid=self.fid, x=x_held, P=P_held,
                                          posterior={})
            return FusedTick(control, self.state)
        prev = self.logp
        for joining in np.flatnonzero(alive & ~np.isfinite(prev)).tolist():
            prev = partition.enter_at_floor(prev, joining, self.floor)  # a (re)joining worker
        held = np.array([wid in present for wid in self.ids]) & ~alive & np.isfinite(prev)
        self.logp = partition.posterior_update(
            prev, ll, floor=self.floor, switch_probability=self.switch, alive=alive, held=held
        )
        # The control and the published posterior are over the hypotheses that reported.
        p = np.exp(partition.normalize_log(self.logp, alive))
        u_fused = float(partition.fuse_control(p, u))
        xf, Pf = partition.fuse_estimate(p, x, P)
        posterior = {self.ids[i]: float(p[i]) for i in np.flatnonzero(alive)}
        tracked = np.exp(self.logp)
        state_posterior = {self.ids[i]: float(tracked[i])
                           for i in np.flatnonzero(np.isfinite(self.logp))}
        x_t = (float(xf[0]), float(xf[1]), float(xf[2]))
        control = wire.FusionControl(
            run=self.run, k=k, fid=self.fid, u=u_fused, posterior=posterior, x=x_t,
            alive=live_ids, missing=missing, fallback=False, rejected=rejected,
            implausible=implausible or {}, quarantined=tuple(quarantined),
        )
        Psym = 0.5 * (Pf + Pf.T)
        self.state = wire.FusionState(
            run=self.run, k=k, fid=self.fid, x=x_t,
            P=tuple(tuple(float(v) for v in row) for row in Psym),  # type: ignore[arg-type]
            posterior=state_posterior,
        )
        return FusedTick(control, self.state)
