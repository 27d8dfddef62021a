"""A run's arrays (docs/architecture.md §6) as tidy pandas data frames, for notebooks and
`pac export`. pandas is the optional ``dataframes`` extra (``pip install 'pac[dataframes]'``),
imported only here and only when a frame is built.

* :func:`posterior_frame`: one row per (run, tick, hypothesis): the posterior p_i(k) after z(k)
  (eq. 6) of hypothesis θ_i = (J_i, C_i);
* :func:`ticks_frame`: one row per (run, tick): the applied and desired controls, the true,
  estimated and commanded heading and the true J.

Units as in the scenario: t in s, u in V, heading in deg, J in lb·ft², C in lb·ft²/s
(:data:`pac.core.scenario.UNITS`); another model's in its units (u in its ``control_unit``).
A tick without a control (a distributed run's gap) keeps its row, with NaN estimate and
posterior.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from pac.engine import outputs

if TYPE_CHECKING:
    import pandas as pd

#: What to install when pandas (or pyarrow, for parquet) is missing.
EXTRA = "pip install 'pac[dataframes]'"

#: Per-tick arrays of a distributed run (docs/architecture.md §6) that :func:`ticks_frame`
#: carries as columns when a run directory has them.
TICK_EXTRAS = ("missed", "fallback", "latency_s")


def require_pandas() -> ModuleType:
    """The pandas module, or an ImportError that names the extra to install."""
    try:
        import pandas
    except ImportError as exc:
        raise ImportError(f"data frames need pandas: {EXTRA}") from exc
    return pandas


def posterior_frame(arrays: Mapping[str, NDArray[Any]], summary: Mapping[str, Any]
                    ) -> pd.DataFrame:
    """Columns run, k, t, hypothesis (its id, categorical in the bank's order), J, C,
    posterior; and alive (bool) when the arrays have a distributed run's ``alive (S, H)``.
    Rows ordered by run, tick, hypothesis: row (m·S + k)·H + i is ``posterior[m, k, i]``.
    Without the bank in the summary the ids are 0…H−1 and J, C are NaN."""
    pd = require_pandas()
    post = np.asarray(arrays["posterior"], dtype=float)
    M, S, H = post.shape
    bank = outputs.bank_parameters(summary, H)
    ids, J, C = bank if bank is not None else ([str(i) for i in range(H)],
                                               np.full(H, np.nan), np.full(H, np.nan))
    i = np.tile(np.arange(H), M * S)
    k = np.tile(np.repeat(np.arange(S), H), M)
    columns: dict[str, Any] = {
        "run": np.repeat(np.arange(M), S * H),
        "k": k,
        "t": np.asarray(arrays["t"], dtype=float)[k],
        "hypothesis": pd.Categorical.from_codes(i, categories=ids),
        "J": J[i],
        "C": C[i],
        "posterior": post.reshape(-1),
    }
    alive = arrays.get("alive")
    if alive is not None and np.shape(alive)[-2:] == (S, H):
        columns["alive"] = np.broadcast_to(np.asarray(alive, dtype=bool), post.shape).reshape(-1)
    return pd.DataFrame(columns)


def ticks_frame(arrays: Mapping[str, NDArray[Any]]) -> pd.DataFrame:
    """Columns run, k, t, z (the heading measurement; z0 … z{p−1} for a model of p > 1
    outputs), u (the applied control), u_desired,
    heading_true, heading_estimate, heading_command, J_true; and a distributed run's
    :data:`TICK_EXTRAS`. Rows ordered by run, tick: row m·S + k is tick k of run m."""
    pd = require_pandas()
    u = np.asarray(arrays["u"], dtype=float)
    M, S = u.shape

    def per_tick(a: NDArray[Any]) -> NDArray[Any]:  # (S,) or (M, S) -> (M·S,)
        return np.broadcast_to(np.asarray(a), (M, S)).reshape(-1)

    z = np.asarray(arrays["z"], dtype=float)
    columns: dict[str, Any] = {
        "run": np.repeat(np.arange(M), S),
        "k": np.tile(np.arange(S), M),
        "t": per_tick(arrays["t"]),
        **({"z": per_tick(z)} if z.ndim < 3 else
           {f"z{j}": per_tick(z[..., j]) for j in range(z.shape[-1])}),
        "u": u.reshape(-1),
        "u_desired": per_tick(arrays["u_desired"]),
        "heading_true": per_tick(np.asarray(arrays["x_true"])[..., 0]),
        "heading_estimate": per_tick(np.asarray(arrays["x_hat"])[..., 0]),
        "heading_command": per_tick(arrays["psi_cmd"]),
        "J_true": per_tick(arrays["J_true"]),
    }
    for name in TICK_EXTRAS:
        if name in arrays and np.shape(arrays[name])[-1:] == (S,):
            columns[name] = per_tick(arrays[name])
    return pd.DataFrame(columns)
