"""What fusion knows of a worker's report: the offline bank, and the worker's chain (paper §V).

The covariance P_i(k|k), the innovation variance S_i(k) and the LQ gain L_i(k) of hypothesis i
depend on no measurement: they are computed offline, once (``pac.core.bank``), and a worker's
filter follows them exactly — from the prior at tick 0, and after a hand-off too, since a
hand-off takes only the fused estimate and keeps the hypothesis's own covariance
(``pac.workers.hypothesis``). Those *offline* rules need no measurement, so they are checked
as a report arrives (:meth:`ReportCheck.problem`): its P equals P_i(k|k), its log-likelihood
respects the Gaussian bound ℓ_i ≤ −½ ln 2πS_i(k) (eq. 7), and its control is the separation
control of its own estimate, u_i = −L_i(k)(x̂_i − x_ref(k)).

The estimate is determined too (:class:`Chains`): from the worker's x̂_i(k−1|k−1), z(k), u(k−1)
and the offline quantities, x̂_i(k|k), ℓ_i(k) and u_i(k) follow (``pac.core.chain``). Fusion keeps
each worker's chain — the estimate of its last verified report, carried forward from the
measurements over a tick whose report this replica did not get — and accepts a report only if
it is the output of that chain, or, when the worker may have restarted (no verified report of
tick k−1 here, or its liveliness token vanished since: restarted, a spare, a moving bank's
newcomer, back from a stall), of a chain that restarts from an origin a hand-off can take: the
prior at tick 0, or a fused x̂(j|j) of one of the run's replicas stepped forward to k−1.
Anything else is ``implausible``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Final

import numpy as np

from pac import wire
from pac.core import bank, chain, kalman
from pac.core.moving import Slot
from pac.core.scenario import Hypothesis, Scenario
from pac.wire.ticks import MAX_GAP

#: Relative tolerance on P (rounding of the worker's own recursion, symmetrized on the wire).
P_RTOL: Final = 1e-9
#: Tolerance on u_i, relative to max(1, |u_i|).
U_RTOL: Final = 1e-9
#: Slack on the log-likelihood bound [nats] (rounding of ln S).
LOGLIK_ATOL: Final = 1e-9
#: Tolerance of the exact check, per entry of x̂_i(k|k), relative to the tick's scale
#: max(1, |z(k)|, max |x̂_i(k−1|k−1)|): the worker's gain comes from its online covariance and
#: fusion's from the offline one, equal to about 1e-15 relative; both filters then round each
#: product on the scale of the largest value in play (observed differences: ≤ 1e-13).
X_RTOL: Final = 1e-9
#: ℓ_i(k) of the exact check, relative to max(1, |ℓ|) (ν²/S rounds like x̂).
EXACT_LOGLIK_RTOL: Final = 1e-9
#: Fused states kept as hand-off origins: the ticks before the newest one this replica fused
#: (its own progress, not its peers': a replica behind its peer still checks the restarts of
#: the ticks it has yet to fuse against the peer's states of those ticks).
ORIGIN_TICKS: Final = 4
#: Fused states kept per replica and tick (a replica's own, and forged ones under its id on
#: the plain profile: each restart is checked against every one of them).
ORIGINS_PER_REPLICA: Final = 4


class _Sequences:
    """One hypothesis's offline quantities as plain floats, per tick (a check is a handful of
    scalar operations: cheaper than numpy's per-call overhead on small arrays), and its model
    for the exact check."""

    def __init__(self, sc: Scenario, h: Hypothesis, seq: bank.HypothesisSequences) -> None:
        self.seq = seq
        #: P_i(k|k) of each tick as the worker reports it (symmetrized)
        self.P = seq.reported_covariances()
        self.scale = np.max(np.abs(seq.P), axis=(1, 2)).tolist()
        self.bound: list[float] = kalman.loglik_offset(seq.S).tolist()  # −½ ln det(2π S_i)
        self.model = chain.hypothesis_model(sc, h.theta, seq)


class ReportCheck:
    """The rules of one scenario's bank."""

    def __init__(self, sc: Scenario) -> None:
        self.scenario = sc
        self.x0: chain.Vec = tuple(float(v) for v in sc.x0_hat)
        self.offline = {h.id: _Sequences(sc, h, seq) for h, seq in
                        zip(sc.hypotheses, bank.hypothesis_sequences(sc), strict=True)}

    def admit(self, slot: Slot) -> None:
        """A moving bank's newcomer: its offline sequences, θ's own from tick 0 (the same
        functions as the scenario's hypotheses: ``pac.core.bank``)."""
        h = self.scenario.hypothesis(slot.id, slot.theta)
        self.offline[slot.id] = _Sequences(self.scenario, h,
                                           bank.sequences_of(self.scenario, (h,))[0])

    def retire(self, wid: str) -> None:
        self.offline.pop(wid, None)

    def problem(self, rep: wire.WorkerReport, psi_cmd: float | None) -> str | None:
        """None if ``rep`` passes the offline rules for its tick, else what is wrong with it.
        ``psi_cmd`` is ψ_cmd(k) of the plant's measurement of the tick; without it (the
        measurement has not reached this replica) u cannot be checked."""
        seq = self.offline.get(rep.wid)
        if seq is None:
            return f"{rep.wid!r} is not a hypothesis of the bank"
        k = rep.k
        j = min(k, len(seq.bound) - 1)  # past the horizon the recursion has converged
        ref = seq.P[j]
        # a worker's offline P equals this replica's bit for bit (pac.core.bank): compared
        # whole first, entry by entry only when it differs
        err = 0.0 if rep.P == ref else max(
            abs(a - b) for row, row_ref in zip(rep.P, ref, strict=True)
            for a, b in zip(row, row_ref, strict=True))
        if not err <= P_RTOL * seq.scale[j]:
            return (f"P differs from P_i({k}|{k}) by {err!r} (allowed "
                    f"{P_RTOL * seq.scale[j]!r})")
        if not rep.loglik <= seq.bound[j] + LOGLIK_ATOL:
            return (f"loglik {rep.loglik!r} above the bound {seq.bound[j]!r} of S_i({k}) "
                    f"(by {rep.loglik - seq.bound[j]:.3g})")
        if psi_cmd is None:
            return None
        x, m = rep.x, seq.model
        L = m.gain(k)
        if m.heading_model:  # u_i = −L_i(k)(x̂ − x_ref)
            u = -((x[0] - psi_cmd) * L[0] + x[1] * L[1] + x[2] * L[2])
        else:
            u = chain.control(m, L, x, psi_cmd)
        if not abs(rep.u - u) <= U_RTOL * max(1.0, abs(u)):
            return (f"u {rep.u!r} is not -L_i({k})(x - x_ref) = {u!r} (differs by "
                    f"{rep.u - u:.3g})")
        return None

    def expected(self, wid: str, m: wire.Measurement, x_prev: Sequence[float]
                 ) -> tuple[chain.Vec, float, float]:
        """(x̂_i(k|k), ℓ_i(k), u_i(k)) of tick m.k from ``x_prev`` = x̂_i(k−1|k−1) (the prior
        at k = 0)."""
        return chain.expected_report(self.offline[wid].model, m.k, x_prev, m.outputs, m.u_applied,
                                     m.psi_cmd)


def exact_problem(rep: wire.WorkerReport, exp: tuple[chain.Vec, float, float], scale: float
                  ) -> str | None:
    """None if ``rep`` is ``exp`` = (x̂, ℓ, u) within the tolerances of the exact check (x̂
    per entry :data:`X_RTOL` · ``scale``, ℓ :data:`EXACT_LOGLIK_RTOL`, u :data:`U_RTOL`), else
    the first field that differs, with both values and their difference."""
    x, loglik, u = exp
    for n in range(len(x)):
        if not abs(rep.x[n] - x[n]) <= X_RTOL * scale:
            return (f"x[{n}] {rep.x[n]!r} is not the filter's {x[n]!r} "
                    f"(differs by {rep.x[n] - x[n]:.3g}, tolerance {X_RTOL * scale:.3g})")
    if not abs(rep.loglik - loglik) <= EXACT_LOGLIK_RTOL * max(1.0, abs(loglik)):
        return (f"loglik {rep.loglik!r} is not the filter's {loglik!r} (differs by "
                f"{rep.loglik - loglik:.3g})")
    if not abs(rep.u - u) <= U_RTOL * max(1.0, abs(u)):
        return f"u {rep.u!r} is not the filter's {u!r} (differs by {rep.u - u:.3g})"
    return None


class Chains:
    """Every worker's x̂_i(k|k) as this replica knows it, and the reports it accepts.

    ``x[wid] = (k, x̂)``: the estimate of the worker's filter after tick k — its last verified
    report, or carried forward from the measurements. A worker the replica cannot know the
    chain of (``unchained``: the replica adopted a running loop's state, or missed a tick's
    measurement) is accepted once on the offline rules alone, and its chain starts there.
    """

    def __init__(self, check: ReportCheck, ids: Iterable[str]) -> None:
        self.check = check
        self.x: dict[str, tuple[int, chain.Vec]] = {w: (-1, check.x0) for w in ids}
        self.verified_k: dict[str, int] = {}  # wid -> newest tick of a verified report
        self.unchained: set[str] = set()
        self.lost: set[str] = set()  # workers whose token vanished since their last report
        self.origins: dict[int, dict[str, list[chain.Vec]]] = {}  # tick -> fid -> x̂(k|k)
        self.fused_k = -1  # the newest tick this replica fused
        #: wid -> its newest refused report that could have been a restart (no verified report
        #: of the tick before): a peer's fused state of that tick may reach this replica after
        #: the report that started from it
        self.claims: dict[str, tuple[wire.WorkerReport, wire.Measurement]] = {}
        #: the plant's measurements by tick, as the replica holds them: a restart from a fused
        #: state of an earlier tick is stepped forward through them
        self.measurements: Mapping[int, wire.Measurement] = {}

    def add_origin(self, k: int, x: Iterable[float], fid: str = "") -> list[wire.WorkerReport]:
        """A fused x̂(k|k) of replica ``fid`` of the run (this one's, or a peer's control).
        Returns the refused restarts of tick k + 1 that it proves, for a tick not fused yet;
        one of a tick already fused restarts the worker's chain there."""
        if k < self.fused_k - ORIGIN_TICKS:
            return []
        vec = tuple(float(v) for v in x)
        by_fid = self.origins.setdefault(k, {})
        if fid not in by_fid and len(by_fid) >= wire.MAX_ENTRIES:
            return []
        got = by_fid.setdefault(fid, [])
        if vec in got or len(got) >= ORIGINS_PER_REPLICA:
            return []
        got.append(vec)
        for old in [j for j in self.origins if j < k - MAX_GAP]:
            del self.origins[old]  # a replica left that far behind re-adopts (MAX_GAP)
        proved = []
        for wid, (rep, m) in list(self.claims.items()):
            if rep.k != k + 1 or wid not in self.check.offline:
                continue
            scale = max(1.0, *map(abs, m.outputs), *map(abs, vec))
            if exact_problem(rep, self.check.expected(wid, m, vec), scale) is not None:
                continue
            del self.claims[wid]
            self.lost.discard(wid)
            own = self.x.get(wid)
            if own is not None and own[0] >= rep.k:  # its tick is fused: restart the chain
                self.x[wid] = (rep.k, rep.x)
                self.verified_k[wid] = rep.k
                self.unchained.discard(wid)
            else:
                proved.append(rep)
        return proved

    def fused(self, k: int) -> None:
        """This replica fused tick k (or adopted a state of it): origins of ticks before
        k − ORIGIN_TICKS can serve no restart it has yet to check."""
        self.fused_k = k
        for old in [j for j in self.origins if j < k - ORIGIN_TICKS]:
            del self.origins[old]

    def forget_all(self, ids: Iterable[str]) -> None:
        """A replica that adopted a peer's state mid-run knows none of the chains."""
        self.x.clear()
        self.unchained = set(ids)

    def verified_at(self, k: int) -> dict[str, chain.Vec]:
        """The estimates of the workers whose report of tick k this replica verified."""
        return {w: x for w, (j, x) in self.x.items() if j == k and self.verified_k.get(w) == k}

    def adopt(self, k: int, estimates: Mapping[str, Sequence[float]]) -> None:
        """Chains of tick k from an adopted state (``FusionState.chains``: the estimates of
        the reports of k its replica verified), for the workers of the bank: their next
        reports are checked exactly again, as if this replica had verified them."""
        for wid, x in estimates.items():
            if wid in self.check.offline and len(x) == len(self.check.x0):
                self.x[wid] = (k, tuple(float(v) for v in x))
                self.verified_k[wid] = k
                self.unchained.discard(wid)
                self.lost.discard(wid)

    def join(self, wid: str) -> None:
        """A moving bank's newcomer: no chain, it starts from a fused state."""
        self.x.pop(wid, None)
        self.claims.pop(wid, None)
        self.unchained.discard(wid)
        self.verified_k.pop(wid, None)

    def retire(self, wid: str) -> None:
        self.join(wid)

    def candidates(self, wid: str, k: int) -> list[chain.Vec] | None:
        """The previous estimates a report of ``wid`` for tick k may come from: its chain
        first, then (:meth:`may_restart`) the hand-off origins; None if unchained."""
        if wid in self.unchained:
            return None
        rows = self.chain_rows(wid, k)
        if self.may_restart(wid, k):
            rows += [x for x in self.origin_rows(wid, k) if x not in rows]
        return rows

    def chain_rows(self, wid: str, k: int) -> list[chain.Vec]:
        """The worker's own estimate of tick k − 1 here, if the chain holds that tick."""
        own = self.x.get(wid)
        return [own[1]] if own is not None and own[0] == k - 1 else []

    def origin_rows(self, wid: str, k: int) -> list[chain.Vec]:
        """The estimates of tick k − 1 a hand-off may give: a fused state x̂(j|j) of the last
        ORIGIN_TICKS ticks stepped forward through z(j + 1) … z(k − 1) (the worker filters
        every measurement after j)."""
        rows: list[chain.Vec] = []
        for j in range(k - 1, max(k - 2 - ORIGIN_TICKS, -1), -1):
            steps = [self.measurements.get(i) for i in range(j + 1, k)]
            if any(m is None for m in steps):
                break
            for got in self.origins.get(j, {}).values():
                for x in got:
                    for m in steps:
                        assert m is not None
                        x = self.check.expected(wid, m, x)[0]
                    if x not in rows:
                        rows.append(x)
        return rows

    def verify(self, rep: wire.WorkerReport, m: wire.Measurement,
               psi_problem: str | None) -> str | None:
        """None if ``rep`` (tick m.k) is the output of the worker's chain or of an origin it
        may restart from, else why not (the difference from the first candidate: its chain
        if it has one at k − 1). The chain is tried first; the origins only for a worker
        that may have restarted (:meth:`may_restart`)."""
        if psi_problem is not None:
            return psi_problem
        wid = rep.wid
        if wid in self.unchained:
            return None  # unchained: the offline rules alone (checked by the caller)
        first = None
        n_rows = 0
        chained = self.chain_rows(wid, m.k)
        restart = self.may_restart(wid, m.k)
        for rows in (chained, None):
            if rows is None:
                if not restart:
                    break
                rows = [x for x in self.origin_rows(wid, m.k) if x not in chained]
            for row in rows:
                n_rows += 1
                scale = max(1.0, *map(abs, m.outputs), *map(abs, row))
                why = exact_problem(rep, self.check.expected(wid, m, row), scale)
                if why is None:
                    self.lost.discard(wid)
                    return None
                first = first or why
        if not n_rows:
            return (f"no chain to check it against ({wid!r} has no estimate of tick "
                    f"{m.k - 1} here and no fused state of that tick is known)")
        if restart:
            self.claims[wid] = (rep, m)  # a restart from a state not known here yet
        return (f"not the output of its filter ({n_rows} candidate origins; from the "
                f"first, {'its chain' if chained else 'a fused state'}: {first})")

    def may_restart(self, wid: str, k: int) -> bool:
        """Whether a report of tick k may come from a hand-off: the worker has no verified
        report of k − 1 here, or its token vanished since (a spare that takes over a worker
        killed just after its report of k − 1 starts from the fused x̂(k − 1|k − 1)). A
        worker whose token never went keeps its chain: nobody can restart it for it."""
        return k > 0 and (self.verified_k.get(wid) != k - 1 or wid in self.lost)

    def token_lost(self, wid: str) -> None:
        """The worker's liveliness token vanished: its next report may be a restart."""
        self.lost.add(wid)

    def follows(self, rep: wire.WorkerReport, m: wire.Measurement,
                prev: wire.WorkerReport) -> bool:
        """Whether ``rep`` (tick m.k) is the output of the worker's filter from ``prev``, its
        verified report of tick m.k − 1: a check that needs no fused tick, so a report can be
        verified while this replica still fuses the tick before it."""
        if rep.wid in self.unchained or rep.wid not in self.check.offline:
            return False
        scale = max(1.0, *map(abs, m.outputs), *(abs(v) for v in prev.x))
        return exact_problem(rep, self.check.expected(rep.wid, m, prev.x), scale) is None

    def advance(self, k: int, m: wire.Measurement, accepted: dict[str, wire.WorkerReport],
                bank_ids: Iterable[str]) -> None:
        """After tick k: the chain of each worker of the bank is its verified report's
        estimate, else carried forward from z(k) (a report this replica did not get); a chain
        older than k − 1 (a tick this replica never saw) is lost."""
        for wid in [w for w, (rep, _) in self.claims.items() if rep.k < k]:
            del self.claims[wid]
        for wid in bank_ids:
            rep = accepted.get(wid)
            if rep is not None:
                self.x[wid] = (k, rep.x)
                self.verified_k[wid] = k
                self.unchained.discard(wid)
                continue
            own = self.x.get(wid)
            if own is None:
                continue
            if own[0] != k - 1:
                del self.x[wid]
                self.unchained.add(wid)
                continue
            self.x[wid] = (k, self.check.expected(wid, m, own[1])[0])
