"""A pac worker written from docs/worker.md and docs/protocol.md alone: zenoh, msgpack and
numpy, no ``pac`` import. It stands in for one hypothesis of a ``pac run --external WID``
loop:

    pac run sim1 --lockstep --external j2 --out out/byow      # prints the run id and keys
    python examples/worker_minimal.py --id j2                 # in another terminal

Per tick it filters z(k) with the control the plant applied (docs/architecture.md §4) and
publishes its report; fusion checks each report exactly against its own copy of this filter
(docs/protocol.md §8.1), so a report that is not the filter's output is refused.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import signal
import sys
import time
from typing import Any

import msgpack
import numpy as np
import zenoh

PROTOCOL_VERSION = 5
HANDOFF_QUERY_S = 0.25  # one state query's timeout (docs/worker.md, "Hand-off")
HANDOFF_ATTEMPTS = 8  # a restarted session needs about 1 s before queries reach a replica


def open_session(endpoint: str) -> zenoh.Session:
    """A client of the run's hub (a zenoh router: it routes the loop's keys to and from its
    clients), with the settings of docs/protocol.md §10."""
    conf = zenoh.Config()
    for path, value in [
        ("mode", "client"), ("connect/endpoints", [endpoint]),
        ("scouting/multicast/enabled", False), ("transport/link/tx/lease", 2000),
        ("connect/timeout_ms", 10000),
    ]:
        conf.insert_json5(path, json.dumps(value))
    return zenoh.open(conf)


def query(session: zenoh.Session, selector: str, timeout: float) -> list[dict[str, Any]]:
    """Every reply to ``selector`` within ``timeout``, decoded."""
    out = []
    for reply in session.get(selector, target=zenoh.QueryTarget.ALL,
                             consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
        if reply.ok is not None:
            msg = msgpack.unpackb(reply.ok.payload.to_bytes())
            if isinstance(msg, dict) and msg.get("v") == PROTOCOL_VERSION:
                out.append(msg)
    return out


class Filter:
    """The Kalman filter and LQ controller of one hypothesis (docs/architecture.md §4), with
    the model of the run's model.npz (docs/worker.md, "The model")."""

    def __init__(self, model: Any, wid: str) -> None:
        i = list(model["ids"]).index(wid)
        self.wid = wid
        self.theta = {str(p): float(v)  # θ by name, as the report names it
                      for p, v in zip(model["parameters"], model["theta"][i], strict=True)}
        self.Phi, self.G = model["Phi"][i], model["G"][i]
        # p measured outputs: H (p, n) and R (p, p); one output's Hm is a row, its R a number
        self.Qd, self.H = model["Qd"], np.atleast_2d(model["Hm"])
        self.R = np.atleast_2d(model["R"])
        self.reference = int(model["reference_index"])  # the state psi_cmd sets
        self.x0, self.P0, self.L = model["x0_hat"], model["P0"], model["gains"][i]
        self.P_offline = [self._update(self.P0)[1]]  # P(k|k) for every tick: no measurement
        for _ in range(1, len(self.L)):
            self.P_offline.append(self._update(self._predict_P(self.P_offline[-1]))[1])
        self.k: int | None = None  # the tick whose x̂(k|k) the filter holds
        self.x, self.P = self.x0.copy(), self.P0.copy()

    def _predict_P(self, P: np.ndarray) -> np.ndarray:
        return self.Phi @ P @ self.Phi.T + self.Qd

    def _update(self, P_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        S = self.H @ P_pred @ self.H.T + self.R  # (p, p), eq. 9
        K = P_pred @ self.H.T @ np.linalg.inv(S)  # (n, p)
        return K, P_pred - K @ self.H @ P_pred, S

    def hand_off(self, k: int, x: list[float]) -> None:
        """Continue from a replica's fused x̂(k|k) with this hypothesis's offline P(k|k)."""
        self.k, self.x, self.P = k, np.array(x, dtype=float), self.P_offline[k].copy()

    def step(self, k: int, z: float | list[float], u_applied: float, psi_cmd: float
             ) -> dict[str, Any]:
        """Filter z(k) (a number, or the p outputs' list) given u(k−1) = u_applied; the
        report's fields."""
        if k == 0:
            x_pred, P_pred = self.x0, self.P0
        else:
            x_pred, P_pred = self.Phi @ self.x + self.G * u_applied, self._predict_P(self.P)
        K, P, S = self._update(P_pred)
        nu = np.atleast_1d(np.asarray(z, dtype=float)) - self.H @ x_pred
        x = x_pred + K @ nu
        # eq. 7: −½ (ln det(2πS) + νᵀ S⁻¹ ν)
        loglik = -0.5 * (math.log(np.linalg.det(2 * math.pi * S))
                         + float(nu @ np.linalg.solve(S, nu)))
        x_ref = np.zeros(x.size)
        x_ref[self.reference] = psi_cmd  # 0 on the other states
        u = -float((x - x_ref) @ self.L[min(k, len(self.L) - 1)])
        self.k, self.x, self.P = k, x, P
        P_sym = 0.5 * (P + P.T)
        return {"loglik": loglik, "u": u, "x": [float(v) for v in x],
                "P": [[float(v) for v in row] for row in P_sym]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--id", required=True, help="the hypothesis (pac run --external ID)")
    ap.add_argument("--endpoint", default="tcp/127.0.0.1:7447", help="the run's hub")
    ap.add_argument("--vehicle", default="auv0")
    ap.add_argument("--wait", type=float, default=60.0, help="seconds to wait for the run")
    args = ap.parse_args()
    wid, pre = args.id, f"pac/{args.vehicle}"
    events: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()

    def on_sample(sample: zenoh.Sample) -> None:  # zenoh's thread: only hand it over
        if sample.kind == zenoh.SampleKind.PUT:
            events.put((str(sample.key_expr), sample.payload.to_bytes()))

    def on_plant_token(sample: zenoh.Sample) -> None:
        events.put(("plant-token", sample.kind == zenoh.SampleKind.PUT))

    with open_session(args.endpoint) as session:
        info: list[dict[str, Any]] = []
        end = time.monotonic() + args.wait
        while not info and time.monotonic() < end:  # the run id, the replicas, the model
            info = query(session, f"{pre}/run", timeout=0.5)
        if not info:
            print(f"worker {wid}: no run answered on {pre}/run within {args.wait:g} s",
                  file=sys.stderr)
            return 1
        run, fusion_ids = info[0]["run"], set(info[0]["fusion_ids"])
        with np.load(info[0]["model"]) as model:
            filt = Filter(model, wid)
        # inputs first, then the token, so whoever sees the token can rely on them (§6.8, §7)
        subs = [session.declare_subscriber(f"{pre}/plant/measurement", on_sample),
                session.declare_subscriber(f"{pre}/plant/probe", on_sample)]
        token = session.liveliness().declare_token(f"{pre}/alive/worker/{wid}")
        plant = session.liveliness().declare_subscriber(
            f"{pre}/alive/plant/plant", on_plant_token, history=True)
        print(f"worker {wid} up, run {run}", flush=True)
        epoch: int | None = None
        plant_up, last_k, steps = False, -1, len(filt.L)
        while True:
            if not plant_up and last_k == steps - 1:  # the end of the run (protocol.md §7)
                print(f"worker {wid}: the plant's token is gone after tick {last_k}, exiting",
                      flush=True)
                for entity in (plant, token, *subs):
                    entity.undeclare()
                return 0
            try:
                batch = [events.get(timeout=0.5)]
            except queue.Empty:
                continue
            while not events.empty():
                batch.append(events.get())
            measurements = []
            for key, value in batch:
                if key == "plant-token":
                    plant_up = value
                    continue
                msg = msgpack.unpackb(value)
                if not isinstance(msg, dict) or msg.get("v") != PROTOCOL_VERSION or \
                        msg.get("run") != run:
                    continue
                if key.endswith("/plant/probe"):  # the readiness round trip (§6.7-6.8)
                    session.put(f"{pre}/ready/worker/{wid}", msgpack.packb({
                        "v": PROTOCOL_VERSION, "run": run, "epoch": msg["epoch"], "n": msg["n"],
                        "role": "worker", "id": wid, "heard": []}))
                else:
                    measurements.append(msg)
            for i, m in enumerate(measurements):
                if m["epoch"] != epoch:  # a new start of the plant: a fresh vehicle
                    epoch, filt.k, last_k = m["epoch"], None, -1
                k = m["k"]
                last_k = max(last_k, k)
                if filt.k is not None and k <= filt.k:
                    continue  # a duplicate or late copy
                if not (k == 0 or filt.k == k - 1):
                    if i < len(measurements) - 1:
                        continue  # a newer one is in: hand off for that one
                    if not hand_off(session, pre, filt, run, epoch, fusion_ids, k, events):
                        continue
                    if filt.k == k:
                        continue  # a state of tick k itself: report from tick k + 1
                out = filt.step(k, m["z"], float(m["u_applied"]), float(m["psi_cmd"]))
                session.put(f"{pre}/worker/{wid}/report", msgpack.packb({
                    "v": PROTOCOL_VERSION, "run": run, "epoch": epoch, "k": k, "wid": wid,
                    "theta": filt.theta, **out}))


def hand_off(session: zenoh.Session, pre: str, filt: Filter, run: str, epoch: int | None,
             fusion_ids: set[str], k: int, events: queue.SimpleQueue[Any]) -> bool:
    """Take a replica's fused state of tick k − 1 or k (the largest), retrying while no newer
    event is waiting; False if none came."""
    for _ in range(HANDOFF_ATTEMPTS):
        states = [s for s in query(session, f"{pre}/fusion/*/state", HANDOFF_QUERY_S)
                  if s.get("run") == run and s.get("epoch") == epoch
                  and s.get("fid") in fusion_ids and k - 1 <= s.get("k", -1) <= k]
        if states:
            best = max(states, key=lambda s: s["k"])
            filt.hand_off(best["k"], best["x"])
            print(f"worker {filt.wid}: hand-off from fusion {best['fid']} at tick "
                  f"{best['k']}", flush=True)
            return True
        if not events.empty():
            return False  # something newer came: decide on that
    return False


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM as Ctrl-C: close
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit(0)
