"""The outcome of a fit (`FitResult`): its numbers, the `torsion-jax/fit/1` object and the printed table."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import stats
from ..measurement_chain import chain_entry
from ..problem import RunSpectra, chain_arrays, model_psd, runs_program


@dataclass
class FitResult:
    """Outcome of `fit`.

    **Fields:** `model` (fitted), `initial_model`, `names`, `initial`, `fitted`, `ratio`, `std_error` (parameter
    units, Laplace), `rel_std_error` (std of ln p), `identifiable`, `correlated_with` (name or None), `correlation`
    (P, P), `misfit_before_db`, `misfit_after_db`, per-run/channel misfits, `n_loss_evals`, `wall_s`, `converged`,
    `history` (loss per iteration), `skipped` (runs left out and why), `peak_targets`, `visibility`, `runs`,
    `loss_trace` ((seconds since the fit began, loss) after the adam phase, at every L-BFGS chunk and after the
    Gauss–Newton finish: the loss without the robust-start terms, for time-to-loss comparisons), `phases` (seconds of
    prepare, peaks, adam, lbfgs, gauss_newton, uncertainty), `parameters` (the fitted `fit.FitParameters`: θ, the
    measurement chain, `values()` by name). `converged`: the Gauss–Newton finish predicts less than
    `ftol` nats left (with `loss="whittle"`: L-BFGS's own test).
    """

    model: Any
    initial_model: Any
    names: list[str]
    initial: np.ndarray
    fitted: np.ndarray
    std_error: np.ndarray
    rel_std_error: np.ndarray
    identifiable: list[bool]
    correlated_with: list[str | None]
    correlation: np.ndarray
    misfit_before_db: float
    misfit_after_db: float
    misfit_before_runs: dict
    misfit_after_runs: dict
    n_loss_evals: int
    wall_s: float
    converged: bool
    history: list[float]
    skipped: list[str]
    peak_targets: dict
    visibility: dict
    runs: list[RunSpectra] = field(repr=False, default_factory=list)
    sigma2: float = float("nan")
    phases: dict = field(default_factory=dict)
    chain: tuple | None = None
    chain_before: tuple | None = None
    chain_rel_std_error: np.ndarray | None = None
    expected_misfit_db: float = float("nan")
    noise_bandwidth_hz: float = float("nan")
    loss_trace: list = field(default_factory=list)
    parameters: Any = None

    def run_psds(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per run, the expected Welch PSDs (n_b, n_ch) of the design model and of the fitted model on the fit's bins,
        each with its measurement chain (the design's fitted with the unit fixed), as the misfits are computed."""
        def psds(model, runs, chain):
            return [model_psd(model, r, True, None, chain, i) for i, r in enumerate(runs)]

        before, after = (
            runs_program("run-psds", m, self.runs, psds, args=(None if c is None else chain_arrays(c),))
            for m, c in ((self.initial_model, self.chain_before), (self.model, self.chain))
        )
        return [(np.asarray(a), np.asarray(b)) for a, b in zip(before, after, strict=True)]

    def measurement_chain(self) -> dict:
        """The fitted nuisance parameters: `{run: {channel: {noise_floor, noise_floor_db, std_error_db, resolved}}}`
        [unit²/Hz, dB re 1 unit²/Hz]. `resolved`: the floor is seen in the band (standard error below 1 dB). A floor
        hidden under the unit's response everywhere is not resolved: `noise_floor` is then an upper bound, the
        channel's lowest measured level (its running median, as a mean), and `fitted_floor` the value the fit left
        — empty without the measurement chain."""
        if self.chain is None:
            return {}
        out, k = {}, 3
        se = self.chain_rel_std_error
        for i, r in enumerate(self.runs):
            out[r.name] = {}
            for c, ch in enumerate(r.channels):
                lf = float(self.chain[1][i][c])
                sdb = stats.DB_PER_NEPER * float(se[k])
                resolved = bool(sdb < 1.0)
                if resolved or r.sensor_floor0 is None:
                    entry = {"noise_floor": math.exp(lf), "noise_floor_db": stats.DB_PER_NEPER * lf}
                else:
                    ub = float(r.sensor_floor0[c])
                    entry = {"noise_floor": ub, "noise_floor_db": stats.DB_PER_NEPER * math.log(ub), "upper_bound": True,
                             "fitted_floor": math.exp(lf)}
                entry = entry | {"std_error_db": sdb, "resolved": resolved}
                if r.chain is not None:
                    entry = entry | chain_entry(r.chain[c], float(r.sample_rate_hz), float(r.freqs_hz[-1]),
                                                entry["noise_floor"], r.quantities[c])
                out[r.name][ch] = entry
                k += 1
        return out

    def excitation_nuisance(self) -> dict:
        """The fitted shape of the known motor-noise excitation: level factor g, corner f_c [Hz] and order n of its
        upper edge (with standard errors of their logs) — empty without the measurement chain."""
        if self.chain is None:
            return {}
        nz = self.chain[0]
        se = self.chain_rel_std_error
        B = self.noise_bandwidth_hz
        return {
            "noise_level_factor": math.exp(float(nz[0])), "noise_level_rel_std_error": float(se[0]),
            "noise_corner_hz": B * math.exp(float(nz[1])), "noise_corner_rel_std_error": float(se[1]),
            "noise_order": math.exp(float(nz[2])), "noise_order_rel_std_error": float(se[2]),
            "design_noise_bandwidth_hz": B,
        }

    @property
    def ratio(self) -> np.ndarray:
        return self.fitted / self.initial

    def table(self) -> list[dict]:
        """One row per parameter: name, design, fitted, ratio, std_error, rel_std_error, identifiable, correlated_with."""
        rows = []
        for i, n in enumerate(self.names):
            rows.append(
                dict(
                    name=n,
                    design=float(self.initial[i]),
                    fitted=float(self.fitted[i]),
                    ratio=float(self.ratio[i]),
                    std_error=float(self.std_error[i]),
                    rel_std_error=float(self.rel_std_error[i]),
                    identifiable=bool(self.identifiable[i]),
                    correlated_with=self.correlated_with[i],
                )
            )
        return rows

    def to_json(self) -> dict:
        """The `torsion-jax/fit/1` object (docs/formats.md), with informative extra keys."""
        params = {}
        for row in self.table():
            entry = {k: row[k] for k in ("design", "fitted", "ratio", "std_error", "identifiable")}
            entry["rel_std_error"] = row["rel_std_error"]
            if row["correlated_with"] is not None:
                entry["correlated_with"] = row["correlated_with"]
            params[row["name"]] = entry
        return {
            "schema": "torsion-jax/fit/1",
            "parameters": params,
            "misfit_before_db": float(self.misfit_before_db),
            "misfit_after_db": float(self.misfit_after_db),
            "runs": [
                {
                    "measurement": r.name,
                    "motor_torque_Nm": r.motor_torque_Nm,
                    "rotor_speed_rpm": r.rotor_speed_rpm,
                    "df_hz": r.df_hz,
                    "band_hz": [float(r.freqs_hz[0]), float(r.freqs_hz[-1])],
                    "misfit_before_db": self.misfit_before_runs.get(r.name, {}),
                    "misfit_after_db": self.misfit_after_runs.get(r.name, {}),
                }
                for r in self.runs
            ],
            "skipped": list(self.skipped),
            "loss_evaluations": int(self.n_loss_evals),
            "converged": bool(self.converged),
            "expected_misfit_db": float(self.expected_misfit_db),
            "measurement_chain": self.measurement_chain(),
            "excitation_nuisance": self.excitation_nuisance(),
        }

    def format_table(self) -> str:
        """Printed table: parameter, design, fitted, ratio, std error, identifiable."""
        lines = [f"{'parameter':<28} {'design':>11} {'fitted':>11} {'ratio':>7} {'std error':>10}  identifiable"]
        for r in self.table():
            ident = "yes" if r["identifiable"] else (
                f"no (corr. with {r['correlated_with']})" if r["correlated_with"] else "no"
            )
            lines.append(
                f"{r['name']:<28} {r['design']:>11.4g} {r['fitted']:>11.4g} {r['ratio']:>7.3f} {r['std_error']:>10.3g}  {ident}"
            )
        lines.append(f"misfit: {self.misfit_before_db:.2f} dB before, {self.misfit_after_db:.2f} dB after "
                     f"({self.n_loss_evals} loss evaluations, {self.wall_s:.1f} s); Welch noise of these records "
                     f"{self.expected_misfit_db:.2f} dB")
        if self.chain is not None:
            ex = self.excitation_nuisance()
            lines.append(
                f"measurement chain (nuisance, not causes): motor noise x{ex['noise_level_factor']:.3f}, edge at "
                f"{ex['noise_corner_hz']:.0f} Hz, order {ex['noise_order']:.2f}; sensor floors:"
            )
            for run, chans in self.measurement_chain().items():
                parts = [
                    f"{ch} {v['noise_floor']:.3g}" if v["resolved"] else
                    f"{ch} under the response (≤ {v['noise_floor']:.2g}, not resolved)"
                    for ch, v in chans.items()
                ]
                lines.append(f"  {run}: " + ", ".join(parts))
        for s in self.skipped:
            lines.append(s)
        return "\n".join(lines)


def expected_misfit_of(runs) -> float:
    """The misfit [dB] a right model reaches on these records: the Welch noise of each run's estimate, RMS over all
    band bins of all runs (`stats.expected_misfit_db`)."""
    n = np.asarray([r.psd.size for r in runs], float)
    e = np.asarray([stats.expected_misfit_db(r.k_eff) for r in runs])
    return float(np.sqrt(np.sum(n * e**2) / np.sum(n)))
