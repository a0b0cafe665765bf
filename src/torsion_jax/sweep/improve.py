"""The single-parameter design changes that buy the most resonance margin (the sensitivity report's last table)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..model.drive_unit import get_param, param_names
from ..model.orders import excitation_orders
from .evaluate import SweepConfig, get_evaluator
from .margins import MARGIN_CAP_PCT, margin_score, resonance_margins
from .ranges import parse_rpm

# the scale factors tried on every parameter (docs/sweeps.md: ±10 % and ±20–25 %)
DEFAULT_FACTORS = (0.8, 0.9, 1.1, 1.25)
# ties of the capped score are broken by the margin capped at this multiple of the cap instead
_TIE_CAP_FACTOR = 2.0


def margin_improvements(model, rpm: tuple[float, float] | None = None, *, names: Sequence[str] | None = None,
                        factors: Sequence[float] = DEFAULT_FACTORS, cap_pct: float = MARGIN_CAP_PCT,
                        top: int = 5) -> tuple[dict, list[dict]]:
    """The single-parameter design changes that buy the most resonance margin.

    Method: every parameter p of `names` (default the inertias and stiffnesses) is scaled by every factor a of
    `factors`. The first-order prediction uses the normalised sensitivities, f_i' = f_i a^(∂ln f_i/∂ln p) (exact
    for a power law), the exact value re-solves the modes of the changed design (batched). Each change is scored by
    the capped margin sum J (`margin_score`; ties broken by the margin capped at twice the cap), and the best factor
    of each parameter is kept; the `top` parameters with the largest exact gain ΔJ are returned, together with their
    effect on `min_margin_pct` and the number of crossings.

    **Returns:** `(baseline, changes)`: baseline `{"score_pct", "min_margin_pct", "n_crossings", "mode_margin_pct"}`
    and a list of dicts `{"parameter", "factor", "change", "score_pct", "gain_pct", "predicted_gain_pct",
    "min_margin_pct", "predicted_min_margin_pct", "n_crossings", "mode_margin_pct"}`, best first.
    """
    from ..modal import modes, sensitivity_closed_form

    rpm = parse_rpm(None, model) if rpm is None else rpm
    names = list(param_names(model, ("inertia", "stiffness")) if names is None else names)
    m0 = modes(model)
    f0 = np.asarray(m0.frequency_hz)
    S = np.asarray(sensitivity_closed_form(model, names, m0))
    orders = np.array([o.order for o in excitation_orders(model)])
    lo, hi = rpm[0] / 60.0, rpm[1] / 60.0
    _, mm0, _, min0, nc0 = (np.asarray(x) for x in resonance_margins(f0[None], orders, lo, hi))
    J0 = float(margin_score(mm0)[0]) if cap_pct == MARGIN_CAP_PCT else float(np.minimum(mm0, cap_pct).sum())
    base = {"score_pct": J0, "min_margin_pct": float(min0[0]), "n_crossings": int(nc0[0]),
            "mode_margin_pct": mm0[0].tolist()}
    p0 = np.array([float(get_param(model, n)) for n in names])
    rows, meta = [], []
    for j, n in enumerate(names):
        for a in factors:
            v = p0.copy()
            v[j] *= a
            rows.append(v)
            meta.append((j, n, a))
    ev = get_evaluator(model, SweepConfig(tuple(names), (float(rpm[0]), float(rpm[1])), sensitivities=False,
                                          track=False))
    cols = ev(np.array(rows))
    m = ev.n_modes
    mm = np.stack([cols[f"margin{i + 1}_pct"] for i in range(m)], axis=1)
    J = np.minimum(mm, cap_pct).sum(axis=1)
    fpred = np.stack([f0 * a ** S[:, j] for j, _, a in meta])
    _, mmp, _, minp, _ = (np.asarray(x) for x in resonance_margins(fpred, orders, lo, hi))
    Jp = np.minimum(mmp, cap_pct).sum(axis=1)
    tie = np.minimum(mm, _TIE_CAP_FACTOR * cap_pct).sum(axis=1)
    best: dict[str, int] = {}
    for k, (_, n, _) in enumerate(meta):
        if n not in best or (J[k], tie[k]) > (J[best[n]], tie[best[n]]):
            best[n] = k
    ranked = sorted(best.values(), key=lambda k: (-J[k], -tie[k]))[:top]
    out = []
    for k in ranked:
        j, n, a = meta[k]
        out.append({
            "parameter": n, "factor": a, "change": f"{n} x{a:g} ({100 * (a - 1):+.0f} %)",
            "score_pct": float(J[k]), "gain_pct": float(J[k] - J0), "predicted_gain_pct": float(Jp[k] - J0),
            "min_margin_pct": float(cols["min_margin_pct"][k]), "predicted_min_margin_pct": float(minp[k]),
            "n_crossings": int(cols["n_crossings"][k]), "mode_margin_pct": mm[k].tolist(),
        })
    return base, out
