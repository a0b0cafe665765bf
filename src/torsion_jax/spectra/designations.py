"""What a peak is: the lines a model explains (`model_lines`), designations (`designate`), and the paper's Table 7.

`designate` names a peak after the model's excitation orders at the run's speed (`model/orders.py`), its modes and the
sidebands (mode ± mesh order, order ± shaft order), with tolerances that scale with the bin width (plus the line's own
spread: speed fluctuation for orders, the half-power bandwidth for modes); else "unknown". `table7` pairs measured
and simulated peaks by designation and frequency; `unpaired` and `format_table7` list and print the result
(docs/spectra.md, "How designations work").

Units: frequencies and tolerances [Hz], rotor speeds [rpm], levels [dB].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from ..model.orders import excitation_orders, shaft_speed_ratios

SIDEBAND_MAX_ZETA = 0.1  # Q = 1/(2ζ) ≥ 5: a mode sharp enough for its parametric sidebands to show
TOL_BINS = 1.5  # a line's tolerance for the peak's placement and the bin, in bins of the Welch estimate


class Line(NamedTuple):
    """A frequency the model explains: `name` (the designation), `frequency_hz`, its tolerance `tol_hz`, `rank`
    (0 order, 1 mode, 2 order sideband, 3 mode sideband: the lower wins a tie), `family`, and the `kind` of peak it
    makes: "tonal" (a forced line: orders and their sidebands) or "broad" (a resonance: modes and their sidebands
    under parametric excitation, as wide as the mode)."""

    name: str
    frequency_hz: float
    tol_hz: float
    rank: int
    family: str
    kind: str = "tonal"


def _resonates(zeta: float) -> bool:
    """Whether a mode of damping ratio ζ makes a visible peak: its dynamic amplification 1/(2ζ√(1−ζ²)) reaches √2
    (the top a half-power step above the quasi-static level; ζ ≲ 0.38). Above 1/√2 there is no peak at all."""
    z = abs(float(zeta))
    return z < 1.0 / math.sqrt(2.0) and 1.0 / (2.0 * max(z, 1e-300) * math.sqrt(1.0 - z * z)) >= math.sqrt(2.0)


def model_lines(
    model,
    rotor_speed_rpm: float,
    df_hz: float,
    *,
    modes_hz: Sequence[float] | None = None,
    damping_ratios: Sequence[float] | None = None,
    tol_bins: float = TOL_BINS,
    speed_spread_rel: float = 0.0,
    fmax_hz: float | None = None,
) -> list[Line]:
    """Every line the model explains at a rotor speed, with its tolerance.

    Tolerances: `tol_bins`·`df_hz` (the peak placement and the bin), plus for an order k the spread of the line
    k·f_r·`speed_spread_rel` (the measured speed drift), plus for a mode the half-power half-width ζ_i f_i
    (`damping_ratios`, if known). Sidebands add the tolerances of their parts. Modes too damped to make a peak
    (`_resonates`) are left out.

    **Arguments:**
    - `model`: the design model; `rotor_speed_rpm` [rpm]; `df_hz`: the bin width [Hz].
    - `modes_hz`: mode frequencies [Hz] (default `modal.frequencies_hz(model)`).
    """
    fr = float(rotor_speed_rpm) / 60.0
    base = tol_bins * float(df_hz)
    if modes_hz is None:
        from ..modal import frequencies_hz

        modes_hz = np.asarray(frequencies_hz(model))
    modes_hz = [float(x) for x in modes_hz]
    zetas = [0.0] * len(modes_hz) if damping_ratios is None else [float(z) for z in damping_ratios]
    lines: list[Line] = []
    orders = excitation_orders(model)
    for o in orders:
        fo = o.order * fr
        lines.append(Line(o.name, fo, base + fo * speed_spread_rel, 0, o.family, "tonal"))
    peaked = [(i, fm, z) for i, (fm, z) in enumerate(zip(modes_hz, zetas, strict=True), 1) if _resonates(z)]
    for i, fm, z in peaked:
        lines.append(Line(f"mode {i}", fm, base + abs(z) * fm, 1, "mode", "broad"))
    # order ± order: a mesh (or chain) order modulated by the rotation of either of its shafts
    sp = shaft_speed_ratios(model)
    shafts = {
        "mesh1": [("rotor order 1", 1.0), ("intermediate shaft order 1", sp["intermediate"])],
        "mesh2": [("intermediate shaft order 1", sp["intermediate"]), ("driveshaft order 1", sp["driveshaft"])],
        "chain": [("driveshaft order 1", sp["driveshaft"]), ("sprocket order 1", sp["sprocket"])],
    }
    meshes = [o for o in orders if o.family in shafts]
    for o in meshes:
        for sname, sord in shafts[o.family]:
            for sign, s in (("+", 1.0), ("-", -1.0)):
                fo = (o.order + s * sord) * fr
                if fo > 0:
                    spread = (o.order + sord) * fr * speed_spread_rel
                    name = f"sideband {o.name} {sign} {sname}"
                    lines.append(Line(name, fo, 2 * base + spread, 2, "sideband", "tonal"))
    # mode ± mesh order (parametric excitation by the mesh stiffness variation). Such a sideband is weaker than its
    # mode by the modulation depth (5–30 %), so it stands out only beside a sharp mode: quality factor Q ≥ 5
    # (ζ ≤ 0.1), and only for the first mesh harmonic, whose stiffness variation dominates.
    sharp = [(i, fm, z) for i, fm, z in peaked if abs(z) <= SIDEBAND_MAX_ZETA]
    for o in meshes:
        if o.family == "chain" or o.harmonic > 1:
            continue
        fo = o.order * fr
        for i, fm, z in sharp:
            tol = 2 * base + abs(z) * fm + fo * speed_spread_rel
            lines.append(Line(f"sideband {o.name} + mode {i}", fo + fm, tol, 3, "sideband", "broad"))
            if fo > fm:
                lines.append(Line(f"sideband {o.name} - mode {i}", fo - fm, tol, 3, "sideband", "broad"))
            elif fm > fo:
                lines.append(Line(f"sideband mode {i} - {o.name}", fm - fo, tol, 3, "sideband", "broad"))
    if fmax_hz is not None:
        lines = [ln for ln in lines if ln.frequency_hz - ln.tol_hz <= fmax_hz]
    return lines


def designate_with(frequency_hz: float, lines: Sequence[Line], kind: str | None = None) -> str:
    """The designation of a peak among precomputed `lines`: the best-ranked line whose tolerance holds it (nearest,
    with the smallest distance among equal ranks), else "unknown". With `kind` ("tonal" or "broad", from
    `pick_peaks`) only lines that make that kind of peak: a narrow line is an order or an order sideband, a broad one
    a mode or a mode sideband — a narrow line at a mode that no order explains stays "unknown"."""
    best = None
    for ln in lines:
        if kind is not None and ln.kind != kind:
            continue
        d = abs(frequency_hz - ln.frequency_hz)
        if d <= ln.tol_hz:
            key = (ln.rank, d)
            if best is None or key < best[0]:
                best = (key, ln.name)
    return best[1] if best else "unknown"


def designate(
    frequency_hz: float,
    model,
    rotor_speed_rpm: float,
    modes_hz: Sequence[float] | None = None,
    tol: float | None = None,
    *,
    df_hz: float | None = None,
    tol_bins: float = TOL_BINS,
    damping_ratios: Sequence[float] | None = None,
    speed_spread_rel: float = 0.0,
) -> str:
    """The designation of one peak: "rotor order 1", "mesh1 x2", "chain x1", "EMAG order 24", "mode 2",
    "sideband mesh1 x1 - mode 3", "sideband mesh2 x1 + intermediate shaft order 1", … or "unknown".

    **Arguments:**
    - `frequency_hz`: the peak [Hz]; `model`; `rotor_speed_rpm`: the run's (measured mean) rotor speed [rpm].
    - `modes_hz`: mode frequencies [Hz] (default: the model's).
    - `tol`: an absolute tolerance [Hz] for every line, or None for the bin-width rule of `model_lines`
      (`df_hz` then required: the Welch bin width fs/nperseg).
    """
    if tol is None:
        if df_hz is None:
            raise ValueError("designate needs df_hz (the bin width) or an explicit tol [Hz].")
        lines = model_lines(
            model,
            rotor_speed_rpm,
            df_hz,
            modes_hz=modes_hz,
            damping_ratios=damping_ratios,
            tol_bins=tol_bins,
            speed_spread_rel=speed_spread_rel,
        )
    else:
        lines = [ln._replace(tol_hz=float(tol)) for ln in model_lines(model, rotor_speed_rpm, 1.0, modes_hz=modes_hz)]
    return designate_with(float(frequency_hz), lines)


def _pk(p) -> tuple[float, float, str]:
    """(frequency [Hz], level [dB], designation) of a peak given as a dict or a tuple."""
    if isinstance(p, dict):
        return float(p["frequency_hz"]), float(p.get("level_db", float("nan"))), str(p["designation"])
    return float(p[0]), float(p[1]), str(p[2])


def table7(measured_peaks, simulated_peaks, *, max_shift_rel: float = 0.25) -> list[dict]:
    """The paper's Table 7: measured and simulated peaks paired, with the deviation in %.

    Pairing: (1) equal designations (not "unknown"), nearest in frequency, each peak used once; (2) a remaining
    measured peak with no designation of its own, or designated a mode, is paired with the nearest remaining
    simulated *mode* peak within `max_shift_rel` (a resonance the design model places elsewhere: that shift is what
    the table is for); it takes the simulated designation. A measured peak of kind "tonal" (a narrow line) is never
    paired with a mode this way: a line no order explains is an unknown excitation, not a shifted resonance.

    **Arguments:** peaks as dicts `{frequency_hz, level_db, designation}` or tuples `(f, level_db, designation)`.

    **Returns:** rows `{designation, measured_hz, simulated_hz, deviation_pct, measured_level_db,
    simulated_level_db, paired_by}` sorted by measured frequency; deviation = 100 (simulated − measured)/measured.
    """
    meas = [_pk(p) for p in measured_peaks]
    sim = [_pk(p) for p in simulated_peaks]
    kinds = [p.get("kind", "broad") if isinstance(p, dict) else "broad" for p in measured_peaks]
    used_m: set[int] = set()
    used_s: set[int] = set()
    rows = []

    def row(i, j, des, how):
        fm, lm, _ = meas[i]
        fs_, ls, _ = sim[j]
        used_m.add(i)
        used_s.add(j)
        rows.append(
            dict(
                designation=des,
                measured_hz=fm,
                simulated_hz=fs_,
                deviation_pct=100.0 * (fs_ - fm) / fm,
                measured_level_db=lm,
                simulated_level_db=ls,
                paired_by=how,
            )
        )

    # (1) by designation: all candidate pairs, closest first
    cand = sorted(
        (abs(meas[i][0] - sim[j][0]), i, j)
        for i in range(len(meas))
        for j in range(len(sim))
        if meas[i][2] != "unknown" and meas[i][2] == sim[j][2]
    )
    for _, i, j in cand:
        if i not in used_m and j not in used_s:
            row(i, j, meas[i][2], "designation")
    # (2) shifted resonances
    cand = sorted(
        (abs(meas[i][0] - sim[j][0]) / meas[i][0], i, j)
        for i in range(len(meas))
        for j in range(len(sim))
        if (meas[i][2] == "unknown" or meas[i][2].startswith("mode "))
        and kinds[i] != "tonal"
        and sim[j][2].startswith("mode ")
        and abs(meas[i][0] - sim[j][0]) <= max_shift_rel * meas[i][0]
    )
    for _, i, j in cand:
        if i not in used_m and j not in used_s:
            row(i, j, sim[j][2], "frequency")
    return sorted(rows, key=lambda r: r["measured_hz"])


def unpaired(measured_peaks, simulated_peaks, rows: list[dict]) -> tuple[list[dict], list[dict]]:
    """The peaks that `table7` left unpaired: (measured only, simulated only), as `{frequency_hz, level_db,
    designation}`. Measured-only designated lines are what the model does not excite (e.g. torque-ripple orders)."""
    used_m = {r["measured_hz"] for r in rows}
    used_s = {r["simulated_hz"] for r in rows}

    def rest(peaks, used):
        out = []
        for p in peaks:
            f, lvl, des = _pk(p)
            if f not in used:
                out.append(dict(frequency_hz=f, level_db=lvl, designation=des))
        return out

    return rest(measured_peaks, used_m), rest(simulated_peaks, used_s)


def format_table7(rows: list[dict], title: str = "", measured_only=(), simulated_only=()) -> str:
    """Plain-text Table 7: designation, measured Hz, simulated Hz, deviation %."""
    out = [title] if title else []
    out.append(f"{'designation':<44} {'measured [Hz]':>14} {'simulated [Hz]':>15} {'deviation [%]':>14}")
    for r in rows:
        out.append(
            f"{r['designation']:<44} {r['measured_hz']:>14.2f} {r['simulated_hz']:>15.2f} {r['deviation_pct']:>+14.2f}"
        )
    if not rows:
        out.append("(no peaks paired)")
    for label, peaks in (("measured only", measured_only), ("simulated only", simulated_only)):
        named = [p for p in peaks if p["designation"] != "unknown"]
        n_unknown = len(peaks) - len(named)
        if peaks:
            items = ", ".join(f"{p['designation']} {p['frequency_hz']:.1f} Hz" for p in named)
            extra = f"{n_unknown} unknown" if n_unknown else ""
            out.append(f"{label}: " + "; ".join(x for x in (items, extra) if x))
    return "\n".join(out)
