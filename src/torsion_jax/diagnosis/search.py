"""Extend, fit, measure: the diagnosis loop and the statistics of its gain test.

For every candidate: extend the current model (switch the extension on), fit its parameters (plus the noise-level
nuisance, which every model refits) and measure the gain on bins the fit did not see: two interleaved folds of
frequency bins (`likelihood.fold_weights`), fit on one, score on the other, and swap.

**The test.** With the held-out negative Whittle log-likelihoods ℓ of the current model and of the candidate,

    Λ = 2 Σ_folds (ℓ_current − ℓ_candidate) / (c_bins · φ)

where c_bins corrects for the correlation of neighbouring Welch bins (`spectra.window_statistics`) and φ ≥ 1 is
the dispersion of the candidate's held-out residuals: their mean square over the ψ₁(K) a perfect model leaves,
times their neighbouring-bin autocorrelation beyond the window's own (`_dispersion`; quasi-likelihood: a model that
does not explain the data to within Welch statistics has its likelihood ratio deflated accordingly). Under the hypothesis that the candidate adds nothing, Λ is at most a
χ²_p variable (p the candidate's added parameters; held out, fitting noise lowers Λ). The candidate is significant
when Λ exceeds the χ²_p quantile at 1 − α/m (Bonferroni over the m candidates measured), its Diebold–Mariano z the
model-error guard's level (`ALPHA_DM`), and its size — the held-out squared log misfit it removes per measured
series — `MIN_SIZE_DB2`. The best significant
candidate — ranked by Λ minus its threshold, so that every added parameter costs — is accepted, and the loop repeats
with the extended model until no candidate is significant. A significant candidate that another cause of its step
beat, and that is not measured again afterwards, is marked `superseded_by` that cause (`supersede`). Nothing here
depends on a particular campaign.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import jax.numpy as jnp
import numpy as np
import scipy.stats

from .. import stats
from ..stats import dm_statistic
from . import estimates as _est
from . import likelihood as lk
from . import parameters as dp
from . import simulated as _sim
from .candidates import Candidate, build_candidates

ALPHA = 1e-3  # family-wise false-acceptance probability per step of the loop (likelihood-ratio test)
# level of the model-error-robust guard (Diebold–Mariano, Wald form, HAC variance), Bonferroni over the candidates of
# a step as the likelihood-ratio test: set on the reference-bench calibration units (docs/diagnose.md): among their
# candidates that pass the likelihood-ratio test, the true causes reached z ≥ 4.8 and the false ones z ≤ 3.6; α =
# 1e-4/m (z ≈ 4.1 for m = 5) lay between. Re-checked with converged fits (2026-12-24, calibration units and synthetic
# seeds 1–3): the weakest accepted true cause sits at z 4.77 (bearing unit), one false candidate at z 4.80 (a
# bearing in the rotor-shaft unit, outranked at its step by the true cause): the level alone does not separate them
# (docs/diagnose.md, "Margins"). The demeaned form (classical DM) is recorded too: its variance holds the gain of a
# concentrated effect and caps z near √(runs × channels) (it missed the freewheel unit at z 2.31 < 2.33).
ALPHA_DM = 1e-4
DM_FORM = "wald"  # the variance form the accept decision uses (see `hac_statistic`)
# the smallest size an accepted cause must have: the held-out squared log misfit it removes, per measured series
# (a run's channel) [dB²] — Σ over the held-out bins of (r_current² − r_candidate²), r = 10 log10 of the
# measured-to-model ratio, ÷ the number of series (`likelihood.held_out_misfit`, `n_series`). Bins where neither model
# changes add nothing, so the size is the same for a campaign with a wider band, a finer or coarser resolution of
# the bins around a line, or another number of runs or channels that each show the effect (the RMS gain over all
# bins, the former rule, shrank with each of them: the ripple unit gained 0.061 dB at 20,480 Hz and 0.118 dB
# re-recorded at 10,240 Hz; 248 and 249 dB² per series). First principles: 100 dB² is one Hann main lobe
# (4 bins) per run and channel brought 5 dB closer to the measurement — an error a person reading the spectrum
# would act on; smaller corrections are the model error of the surrogate. Checked on the calibration units (2 s):
# the true causes remove 248 (ripple) … 11,137 dB² per series, the false candidates 17–1,586 (stopped by the
# model-error guard); no decision differs from the former 0.05 dB rule (docs/diagnose.md, "The size of a cause").
MIN_SIZE_DB2 = 100.0
# a candidate acts on a bin where it changes the log model by more than this many standard deviations of one Welch
# bin's log estimate (√ψ₁(K)): half the scatter of one bin (first principles, not fitted; see `local_evidence`)
LOCAL_CHANGE = 0.5
N_SHORTLIST = 5  # candidates measured by cross-validation per step (ranked by their in-sample grid profile)
MAX_STEPS = 4
N_FULL_STARTS = 3  # grid starts of the accepted candidate's fit to the whole campaign (the lowest optimum is kept)


@dataclass
class Finding:
    cause: str
    location: str
    gain_db: float
    statistic: float
    threshold: float
    n_params: int
    significant: bool
    parameters: dict
    evidence: str
    z: dp.Theta | None = None  # the fitted parameters (the mean of the two fold fits, or the accepted model's)
    step: int = 0
    seconds: float = 0.0
    excess: list | None = None  # a simulated candidate's power added to the model PSD, per run
    local: dict | None = None  # `local_evidence`: what it explains where it acts
    dm_z: float = 0.0  # campaign-wide Diebold–Mariano z (the accept decision's form)
    dm_threshold: float = float("nan")  # its threshold (the model-error guard, at ALPHA_DM over the step's tests)
    superseded_by: str | None = None  # significant at its step, but another cause was accepted there (`supersede`)
    estimates: list | None = None  # an accepted cause's sizes with standard errors (`diagnosis.estimates`)
    size_db2: float = 0.0  # the held-out squared misfit it removes per series [dB²] (the size test, `MIN_SIZE_DB2`)
    size_by_run: Any = None  # the same per run (n_runs,), per channel of the run [dB²] (`size_by_run`)
    candidate: Any = None  # the candidate it measured (a Theta candidate; None for a simulated one)
    refine: Any = None  # a significant simulated candidate: () ↦ (estimate, size, excess), run on acceptance
    optima: list | None = None  # an accepted Theta cause: its fit from each of its best grid starts (`_full_fit`)
    optima_phi: float = 1.0  # the dispersion of its best optimum (the scale of the optima's likelihood ratios)

    def as_json(self) -> dict:
        out = {
            "cause": self.cause, "location": self.location, "gain_db": round(self.gain_db, 3),
            "size_db2_per_series": round(self.size_db2, 1),
            "parameters": self.parameters, "evidence": self.evidence,
            "statistic": round(self.statistic, 2), "threshold": round(self.threshold, 2),
            "n_params": self.n_params, "significant": self.significant, "step": self.step,
            "dm_z": round(self.dm_z, 2), "dm_threshold": round(self.dm_threshold, 2),
            # how far each test of the acceptance sits from its threshold (all three > 0: significant)
            "margins": {"likelihood_ratio": round(self.statistic - self.threshold, 2),
                        "dm_z": round(self.dm_z - self.dm_threshold, 2),
                        "size_db2": round(self.size_db2 - MIN_SIZE_DB2, 1)},
        }
        if self.local is not None:
            out["local"] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in self.local.items()}
        if self.superseded_by is not None:
            out["superseded_by"] = self.superseded_by
        if self.estimates is not None:
            out["estimates"] = self.estimates
        return out


def size_by_run(prob, removed: np.ndarray) -> np.ndarray:
    """(n_runs,) the held-out squared misfit [dB²] a candidate removes in each run (`removed`, both folds), per
    channel of the run: where it gains — for a run-up, which of its segments (the report and `diagnosis.json`)."""
    n_ch = np.asarray([np.asarray(r.P).shape[1] for r in prob.runs], dtype=float)
    return np.asarray(removed, dtype=float) / n_ch


def supersede(latest: dict, accepted_at: dict, screened: dict, shortlisted: dict, last_step: int) -> None:
    """Mark each finding that passed the tests at its last measurement but was not accepted: another candidate of
    the same step explained more and was accepted (`accepted_at[step]`); `latest` holds each candidate's last
    measurement, so it was not measured again after that step. Its `superseded_by` names the accepted cause and its
    evidence says why it was not measured again: at the next step it no longer lowered the likelihood at any start
    (`screened[step]`: screened keys → whether they did), it was not among the `N_SHORTLIST` cross-validated
    (`shortlisted[step]`), or the search ended. A superseded finding is not a cause of the unit."""
    for key, f in latest.items():
        acc = accepted_at.get(f.step)
        if not f.significant or acc is None or key == (acc.cause, acc.location):
            continue
        f.superseded_by = f"{acc.cause} {acc.location}"
        nxt = f.step + 1
        if nxt > last_step or nxt not in screened:
            why = f"the search ended at step {f.step}"
        elif key in screened[nxt] and not screened[nxt][key]:
            why = f"at step {nxt}, with it in the model, this candidate no longer lowered the likelihood at any start"
        elif key in screened[nxt] and key not in shortlisted.get(nxt, ()):
            why = f"at step {nxt} it was not among the {N_SHORTLIST} candidates cross-validated"
        else:  # not screened (a simulated candidate whose run could not be simulated, or no candidate any more)
            why = f"it was not measured at step {nxt}"
        f.evidence += (f"; passed the tests at step {f.step}, but {f.superseded_by} explained more and was accepted, "
                       f"and {why}: not a cause found")


@dataclass
class SearchResult:
    z_design: dp.Theta
    z_final: dp.Theta
    findings: list[Finding]
    accepted: list[Finding]
    timing: dict = field(default_factory=dict)
    log: list[str] = field(default_factory=list)
    problem: object = None  # the final problem (with the power that accepted simulated extensions add)


def _fit(prob, Z0, M, Ws, steps: int = lk.CV_STEPS) -> list:
    """`likelihood.fit` of each start `Theta` of `Z0` over its mask `M[k]` on the bin weights `Ws[k]` (one compiled
    program serves every call), `steps` Adam steps (`likelihood.CV_STEPS` for the cross-validation fits,
    `FIT_STEPS` for a reported one), each converged by the polish (`likelihood.polish_fit`). **Returns:** the fitted
    `Theta`s."""
    return [lk.fit(z0, m, prob, w, steps)[0] for z0, m, w in zip(Z0, M, Ws)]


def _eval(prob, Z, W) -> np.ndarray:
    """Negative log-likelihood of each `Theta` of `Z` under the weights `W` (`likelihood.nll_each`)."""
    return lk.nll_each(Z, prob, W)


def _eval_w(prob, Z, Ws) -> np.ndarray:
    """Negative log-likelihood of each `Z[k]` under its own weights `Ws[k]` (`likelihood.nll_paired`)."""
    return lk.nll_paired(Z, prob, Ws)


def _held_out_residuals(z, prob: lk.Problem):
    """log(P̂ + floor) − log(S + floor) − β_K per run, (n_f, n_ch): the standardised-mean residual of a model."""
    S = lk.psd_all(z, prob)
    return [stats.log_residual(np.asarray(r.P), np.asarray(S[i]), np.asarray(prob.floors[i]), stats.log_bias(float(r.k_eff)))
            for i, r in enumerate(prob.runs)]


def hac_statistic(z_cur: tuple, z_c: tuple, prob, weights: tuple, n_params: int, form: str = "wald", *,
                  prob_c: tuple | None = None, return_residuals: bool = False):
    """Diebold–Mariano test of equal held-out predictive loss, with a Newey–West (Bartlett) long-run variance.

    r_k = ℓ_current,k − ℓ_candidate,k per held-out bin (fold B bins scored by the fold-A fits and vice versa), in
    frequency order per run and channel. With the residuals e = log P̂ − log S − β_K of both models and
    Δ_k = e_current,k − e_candidate,k (the log change the candidate makes), r_k = (2 e_candidate,k Δ_k + Δ_k²)/(2ψ₁)
    exactly: a deterministic part Δ²/(2ψ₁) (the gain) and a fluctuating part a_k = e_candidate,k Δ_k/ψ₁. The
    statistic is (Σ r − p) / √(Σ_runs,channels n · σ²_HAC(a)) with the candidate's parameter count p as an AIC
    penalty; σ²_HAC = γ₀ + 2 Σ_{m≤M} (1 − m/(M+1)) γ_m of a (Wald form: the candidate's residuals carry the noise)
    with M = ⌊√n⌋ bins, so that a gain made of smooth, correlated residual structure (model error spread over many
    neighbouring bins) counts as the few independent observations it is. Under H0 it is ≈ N(0, 1).

    The variance is that of a, not of r demeaned over all bins: a true effect's gain sits at a few resonances, and
    the demeaned r then carries the gain itself into its own variance, which caps the statistic near
    √(number of runs × channels) however large the gain (the freewheel case failed so with Λ ≈ 585).
    **The accept decision uses the Wald form** (`DM_FORM`) at α = `ALPHA_DM`/m: at the former level 0.01 it also
    accepted second-step damping corrections of the frequency-domain model's own error (φ ≈ 4); on the
    reference-bench calibration units those reach z ≤ 3.6 and the true causes z ≥ 4.8. Both forms are recorded in
    each finding's evidence.

    **Arguments:** `z_cur`, `z_c`: the (fold-A, fold-B) fits of the current model and of the candidate; `weights`:
    the (fold-A, fold-B) bin weights; `prob_c`: a simulated candidate's (fold-A, fold-B) problems (the power they
    add changes the problem instead of z; default: `prob`).

    **Returns:** (z statistic, held-out gain Σ r [nats]); with `return_residuals` also the held-out residuals
    `(e_current, e_candidate, ψ₁)` per run (for `local_evidence`).
    """
    (z_cur_A, z_cur_B), (z_c_A, z_c_B), (WA, WB) = z_cur, z_c, weights
    prob_c_A, prob_c_B = (None, None) if prob_c is None else prob_c

    # fold-A bins are scored by the fold-B fits and vice versa
    e_cur_A, e_cur_B = _held_out_residuals(z_cur_B, prob), _held_out_residuals(z_cur_A, prob)
    # a simulated candidate changes the problem (the power it adds) instead of z: `prob_c_A`/`prob_c_B` are the
    # candidate's problems of the fold-A and fold-B choices
    pA = prob if prob_c_A is None else prob_c_A
    pB = prob if prob_c_B is None else prob_c_B
    e_c_A, e_c_B = _held_out_residuals(z_c_B, pB), _held_out_residuals(z_c_A, pA)
    e_cur_all, e_c_all, psi1s = [], [], []
    for i, run in enumerate(prob.runs):
        psi1s.append(stats.log_variance(float(run.k_eff)))
        wa = (np.asarray(WA[i]) > 0)[:, None]
        wb = (np.asarray(WB[i]) > 0)[:, None]
        e_cur_all.append(np.where(wa, e_cur_A[i], np.where(wb, e_cur_B[i], 0.0)))
        e_c_all.append(np.where(wa, e_c_A[i], np.where(wb, e_c_B[i], 0.0)))
    if return_residuals:
        return dm_statistic(e_cur_all, e_c_all, psi1s, n_params, form), (e_cur_all, e_c_all, psi1s)
    return dm_statistic(e_cur_all, e_c_all, psi1s, n_params, form)


def local_evidence(e_cur, e_c, psi1, n_params: int) -> dict:
    """What a candidate explains where it acts, from the held-out residuals of `hac_statistic` (current model and
    candidate, (n_f, n_ch) per run, frequency order).

    The candidate *acts* on the bins where it changes the model by more than half the Welch scatter of one bin,
    |Δ| = |log S_candidate − log S_current| > ½√ψ₁(K) (`LOCAL_CHANGE`; first principles: a smaller change is
    invisible in one bin). On those bins: the RMS misfit before and after [dB] and the Diebold–Mariano z of the
    held-out gain there (Wald form, HAC over neighbouring bins, the candidate's parameters as penalty); on the other
    bins the z of the change (negative: the candidate makes the model worse elsewhere — it explains a discrepancy by
    moving something else). A 20 dB line over a few bins has a large local gain; a 0.02 dB change spread over every
    bin acts nowhere.

    **Returns:** dict `bins` (count), `misfit_before_db`, `misfit_after_db`, `gain_db`, `z`, `elsewhere_z`.
    """
    inside, outside = [], []  # (e_current, e_candidate, ψ₁) per run and channel
    for ecur, ec, p1 in zip(e_cur, e_c, psi1):
        ecur, ec = np.asarray(ecur, dtype=np.float64), np.asarray(ec, dtype=np.float64)
        act = np.abs(ecur - ec) > LOCAL_CHANGE * math.sqrt(p1)
        held = ecur != 0.0  # bins outside both folds carry zeros
        for c in range(ecur.shape[1]):
            sel = act[:, c] & held[:, c]
            rest = ~act[:, c] & held[:, c]
            inside.append((ecur[sel, c], ec[sel, c], p1))
            outside.append((ecur[rest, c], ec[rest, c], p1))
    n_in = int(sum(x[0].size for x in inside))
    if n_in == 0:
        return dict(bins=0, misfit_before_db=0.0, misfit_after_db=0.0, gain_db=0.0, z=0.0, elsewhere_z=0.0)

    def z_of(parts, n_p):
        parts = [t for t in parts if t[0].size > 1]
        if not parts:
            return 0.0
        return float(dm_statistic([t[0] for t in parts], [t[1] for t in parts], [t[2] for t in parts], n_p,
                                  "wald")[0])

    before = stats.DB_PER_NEPER * math.sqrt(sum(float(np.sum(t[0] ** 2)) for t in inside) / n_in)
    after = stats.DB_PER_NEPER * math.sqrt(sum(float(np.sum(t[1] ** 2)) for t in inside) / n_in)
    z_in, z_out = z_of(inside, n_params), z_of(outside, 0)
    return dict(bins=n_in, misfit_before_db=before, misfit_after_db=after, gain_db=before - after, z=z_in,
                elsewhere_z=z_out)


def _local_text(loc: dict) -> str:
    if not loc["bins"]:
        return "it changes no bin by more than half a bin's Welch scatter"
    return (f"where it acts ({loc['bins']} bins) misfit {loc['misfit_before_db']:.2f} → {loc['misfit_after_db']:.2f} dB, "
            f"z = {loc['z']:.1f}; elsewhere z = {loc['elsewhere_z']:.1f}")


def dispersion(z, prob: lk.Problem, weights: tuple) -> float:
    """φ ≥ 1: the dispersion of the model's residuals on the weighted bins, φ = c_res · mean(d²)/ψ₁(K), with
    d = log P̂ − log S − β_K and c_res = 1 + 2 Σ_{m≤8} (1 − m/9) ρ_m / c_window, the Bartlett-weighted
    autocorrelation of d over neighbouring bins relative to what the window alone causes: a model whose errors are
    smooth across bins has fewer independent residuals than bins (quasi-likelihood with a HAC correction)."""
    S_all = lk.psd_all(z, prob)
    num, den, c_res = 0.0, 0.0, []
    for i, r in enumerate(prob.runs):
        k = float(r.k_eff)
        d = stats.log_residual(np.asarray(r.P), np.asarray(S_all[i]), np.asarray(prob.floors[i]), stats.log_bias(k))
        w = np.asarray(weights[i]) > 0
        num += float(np.sum(d[w] ** 2 / stats.log_variance(k)))
        den += float(np.sum(w) * d.shape[1])
        # residual autocorrelation (all bins: the fold pattern is 2 bins, the lags of interest are longer)
        for c in range(d.shape[1]):
            x = d[:, c] - d[:, c].mean()
            c_res.append(stats.bartlett_factor(stats.autocorrelation(x, 8), 8))
    # the Hann window's own neighbouring-bin correlation at 50 % overlap (ρ₁ = 4/9·½, ρ₂ = 1/36·½)
    c_window = stats.bartlett_factor([4 / 9 * 0.5, 1 / 36 * 0.5], 8)
    phi = (num / max(den, 1.0)) * max(1.0, float(np.mean(c_res)) / c_window)
    return max(1.0, phi)


def parameters_of(cand: Candidate, th: dp.Theta, design_model, emag_orders) -> dict:
    """The candidate's fitted parameters in physical units (`parameters` in docs/formats.md), from the `Theta` `th`."""
    from ..model.drive_unit import get_param

    if cand.cause == "parameter_error":
        ratio = math.exp(dp.get(th, cand.free[0]))
        design = float(get_param(design_model, cand.location))
        return {"ratio": ratio, "design": design, "fitted": design * ratio}
    if cand.cause == "motor_torque_ripple":
        rip = np.asarray(th.ripple)
        mags = [math.hypot(float(rip[k, 0]), float(rip[k, 1])) for k in range(len(emag_orders))]
        out = {"orders": [float(o) for o in emag_orders]}
        if float(th.ripple_law) > 0.5:
            return out | {"law": "proportional_to_torque", "amplitude_rel": [dp.RIPPLE_REL_UNIT * a for a in mags]}
        rms = float(design_model.excitation.motor_torque_noise_Nm)
        return out | {"law": "load_independent", "amplitude_Nm": [a * rms for a in mags]}
    if cand.cause == "mesh_stiffness_variation":
        from .. import freqresp as fr

        s = 0 if cand.location == "mesh1" else 1
        p = np.asarray(th.msv[s], dtype=np.float64)
        alphas = np.asarray(fr.msv_harmonics(jnp.asarray(p), 3))
        duty = 1.0 / (1.0 + math.exp(-float(p[1])))
        # the line amplitudes |α_h| ∝ |sin(πhε₁)|/h are the same for ε₁ and 1 − ε₁: only their phases against the
        # transmission-error lines tell the two apart, so both contact ratios are reported
        return {"depth_rel": abs(float(p[0])), "contact_ratio": 1.0 + duty, "contact_ratio_mirror": 2.0 - duty,
                "edge_width_cycles": math.exp(float(p[2])),
                "harmonic_amplitude_rel": [float(a) for a in np.abs(alphas)]}
    if cand.cause == "freewheel_nonlinear_stiffness":
        from ..model.drive_unit import ELEMENTS

        k0 = float(design_model.stiffness.freewheel) * math.exp(float(th.log_stiffness[ELEMENTS.index("freewheel")]))
        return {"k0_Nm_per_rad": k0, "torque_ref_Nm": math.exp(float(th.log_fw_ts)),
                "law": "tangent stiffness k(T) = k0 (1 + |T|/T_ref)"}
    if cand.cause == "bearing_compliance":
        s = 0 if cand.location == "mesh1" else 1
        return {"bearing_stiffness_N_per_m": math.exp(float(th.log_bearing[s])),
                "bearing_damping_ratio": math.exp(float(th.log_bearing_zeta[s]))}
    return {}


@dataclass(frozen=True)
class _Step:
    """The current model of one step of the search: its whole-campaign and fold fits, the fold weights, its held-out
    likelihood and misfit, and how many candidates the step tests (the Bonferroni count)."""

    step: int
    z_cur: Any
    z_cur_A: Any
    z_cur_B: Any
    WA: Any
    WB: Any
    W_all: Any
    cur_held: float
    mis_cur: float
    sq_cur: float  # the current model's held-out squared misfit [dB²], both folds (`likelihood.held_out_misfit`)
    m_tests: int
    sq_cur_runs: Any = None  # the same per run (n_runs,)


def _simulated_findings(prob, design_model, infos, st: _Step, *, c_bins, accepted_keys, say,
                        sim_cache) -> list[Finding]:
    """Measure the gear-backlash candidate of each mesh with the transient simulator (`diagnosis.simulated`), with
    the same held-out test as the other candidates: the clearance is chosen on one fold of bins (at the current
    model's fold fit) and scored on the other. Meshes whose teeth cannot lose contact in any run are skipped."""
    step, z_cur = st.step, st.z_cur
    out: list[Finding] = []
    meshes = [m for m in dp.MESHES if ("gear_backlash", m) not in accepted_keys]
    if not meshes:
        return out
    sep = _sim.separation_fraction(prob, z_cur)  # (runs, 2)
    sim = None
    thr = float(scipy.stats.chi2.ppf(1.0 - ALPHA / (st.m_tests + len(meshes)), 1))
    thr_dm = float(scipy.stats.norm.ppf(1.0 - ALPHA_DM / (st.m_tests + len(meshes))))
    for mesh in meshes:
        s_idx = dp.MESHES.index(mesh)
        runs = [i for i in range(len(prob.runs)) if sep[i, s_idx] >= _sim.SEPARATION_MIN]
        if not runs:
            say(f"step {step}: gear_backlash {mesh}: the teeth stay in contact in every run (linear-model contact-loss "
                f"fraction ≤ {float(np.max(sep[:, s_idx])):.1e} < {_sim.SEPARATION_MIN:g}); not simulated")
            continue
        if sim is None:
            key = tuple(np.round(np.concatenate([z_cur.log_inertia, z_cur.log_stiffness, z_cur.log_damping]), 10))
            sim = sim_cache.get("sim")
            if sim is None or sim.key != key:
                sim = _sim.BacklashSimulator(_sim.model_at(design_model, z_cur), infos, key=key)
                sim_cache["sim"] = sim
        probs, ok_b = _backlash_problems(prob, sim, mesh, runs, _sim.backlash_grid_m(design_model, mesh))
        if not probs:
            say(f"step {step}: gear_backlash {mesh}: simulation failed ({'; '.join(sim.failures[-2:])}); not measured")
            continue
        f, line = _backlash_finding(prob, probs, ok_b, st, mesh=mesh, runs=runs, infos=infos,
                                    contact_loss=sep[:, s_idx], thresholds=(thr, thr_dm), c_bins=c_bins, sim=sim)
        out.append(f)
        say(f"step {step}: gear_backlash {mesh} {line}; {sim.seconds:.0f} s simulated")
    return out


def _backlash_problems(prob, sim, mesh: str, runs: list, clearances) -> tuple[list, list]:
    """The problem of each clearance of `clearances` [m] (the grid: `simulated.backlash_grid_m`) whose runs all simulated:
    the power the clearance of `mesh` adds, on top of what accepted simulated extensions add already.
    **Returns:** (problems, clearances)."""
    base_excess = _sim.current_excess(prob)
    probs, ok_b = [], []
    for b in clearances:
        excess = [m.copy() for m in base_excess]
        good = True
        for i in runs:
            dP = sim.excess_power(i, mesh, float(b))
            if dP is None:
                good = False
                break
            excess[i] = excess[i] + dP
        if good:
            probs.append(_sim.with_excess(prob, excess))
            ok_b.append(float(b))
    return probs, ok_b


def _backlash_finding(prob, probs, ok_b, st: _Step, *, mesh, runs, infos, contact_loss, thresholds,
                      c_bins, sim) -> tuple[Finding, str]:
    """The held-out test of the clearance of `mesh` from the problems of its grid (`_backlash_problems`), against the
    current model of the step `st`. **Returns:** (the finding, its line for the log)."""
    z_cur, z_cur_A, z_cur_B = st.z_cur, st.z_cur_A, st.z_cur_B
    WA, WB, W_all = st.WA, st.WB, st.W_all
    thr, thr_dm = thresholds
    noise_mask = dp.nuisance_mask(z_cur)
    # the clearance of each fold: the best of the grid on that fold's bins at the current model's fold fit
    nA = [float(_eval(p, [z_cur_A], WA)[0]) for p in probs]
    nB = [float(_eval(p, [z_cur_B], WB)[0]) for p in probs]
    nAll = [float(_eval(p, [z_cur], W_all)[0]) for p in probs]
    kA, kB, kAll = int(np.argmin(nA)), int(np.argmin(nB)), int(np.argmin(nAll))
    pA, pB = probs[kA], probs[kB]
    # every model refits its measurement chain, this one too: with the clearance's power in place, the
    # nuisances are fitted on each fold (from the campaign's floor start: the current model's floors may have
    # risen to cover the very rattle the clearance explains)
    z_c_A = _fit_nuisances(pA, _chain_start(z_cur_A, prob), noise_mask, WA)
    z_c_B = _fit_nuisances(pB, _chain_start(z_cur_B, prob), noise_mask, WB)
    cand_held = float(_eval(pA, [z_c_A], WB)[0]) + float(_eval(pB, [z_c_B], WA)[0])
    phi = 0.5 * (dispersion(z_c_A, pA, WB) + dispersion(z_c_B, pB, WA))
    lam = 2.0 * (st.cur_held - cand_held) / (c_bins * phi)
    (z_dem, _), res = hac_statistic((z_cur_A, z_cur_B), (z_c_A, z_c_B), prob, (WA, WB), 1, "demeaned",
                                    prob_c=(pA, pB), return_residuals=True)
    zdm = float(dm_statistic(*res, 1, DM_FORM)[0])
    loc = local_evidence(*res, 1)
    (m_A, sq_A, ra), (m_B, sq_B, rb) = lk.held_out_misfit(z_c_A, pA, WB), lk.held_out_misfit(z_c_B, pB, WA)
    mis_c = 0.5 * (m_A + m_B)
    gain = st.mis_cur - mis_c
    size = (st.sq_cur - sq_A - sq_B) / lk.n_series(prob)
    by_run = size_by_run(prob, st.sq_cur_runs - ra - rb)
    b_best = ok_b[kAll]
    significant = bool(lam > thr and zdm > thr_dm and size >= MIN_SIZE_DB2)
    z_f = z_cur
    refine = None
    if significant:  # the accepted model: its measurement chain fitted to the whole campaign with the clearance
        z_f = _fit_nuisances(probs[kAll], _chain_start(z_cur, prob), noise_mask, W_all)

        def refine():
            """(the clearance's estimate, its clearance, the power it adds per run): the whole-campaign likelihood
            profile at the accepted model's measurement chain (`estimates.refine_clearance`), run on acceptance."""
            made: dict = {}

            def nll_at(b):
                p, _ = _backlash_problems(prob, sim, mesh, runs, [b])
                if not p:
                    return float("inf")
                made[b] = p[0]
                return float(_eval(p[0], [z_f], W_all)[0])

            est, b_est = _est.refine_clearance(nll_at, ok_b, c_bins=c_bins,
                                               phi=dispersion(z_f, probs[kAll], W_all))
            return est, b_est, _sim.current_excess(made.get(b_est, probs[kAll]))
    f = Finding(
        cause="gear_backlash", location=mesh, gain_db=float(gain), size_db2=float(size), size_by_run=by_run,
        statistic=float(lam),
        threshold=thr, n_params=1,
        significant=significant, z=z_f, step=st.step,
        parameters={"half_clearance_m": b_best,
                    "contact_loss_fraction_linear": {infos[i].name: float(contact_loss[i]) for i in runs}},
        evidence=(
            f"clearance in {mesh}: contact loss and impacts at light load, simulated (diffrax transient, runs "
            f"{', '.join(infos[i].name for i in runs)}); held-out misfit {st.mis_cur:.2f} → {mis_c:.2f} dB "
            f"({size:.0f} dB² per series); held-out "
            f"likelihood ratio {lam:.1f} (quasi-likelihood dispersion {phi:.2f}) vs χ²_1 quantile {thr:.1f}; "
            f"Diebold–Mariano z = {zdm:.1f} vs {thr_dm:.2f} ({DM_FORM} form; demeaned form z = {z_dem:.1f}); "
            f"{_local_text(loc)}"),
        excess=_sim.current_excess(probs[kAll]), local=loc, dm_z=float(zdm), dm_threshold=thr_dm, refine=refine,
    )
    line = (f"(simulated, b = {b_best * 1e6:.1f} µm): gain {gain:.2f} dB ({size:.0f} dB²/series), Λ = {lam:.1f} "
            f"(threshold {thr:.1f}), "
            f"φ = {phi:.2f}, DM z = {zdm:.2f} (demeaned {z_dem:.2f})")
    return f, line


def _chain_start(th: dp.Theta, prob) -> dp.Theta:
    """`th` with its sensor floors reset to the campaign's start (`Problem.log_floor0`, the lowest running medians)."""
    return dp.replace(th, log_floor=np.asarray(prob.log_floor0))


def _full_fit(prob, cand: Candidate, starts: list, z_cur: dp.Theta, W_all) -> tuple[dp.Theta, list]:
    """The accepted candidate fitted to the whole campaign from each of its best `N_FULL_STARTS` grid starts (the
    screening's order), the lowest optimum kept. A likelihood with more than one optimum (a freewheel law's k0 and
    T_ref on RDU-1) is otherwise settled by which start wins the screening, which a 1e-9 perturbation carried through
    the earlier steps can change. **Returns:** (the lowest optimum, [{"nll", "theta"} of every start, lowest first])."""
    m = cand.mask(z_cur)
    fits = [lk.fit(z0, m, prob, W_all, lk.FIT_STEPS) for z0 in starts[:N_FULL_STARTS]]
    order = sorted(range(len(fits)), key=lambda k: fits[k][1] if np.isfinite(fits[k][1]) else np.inf)
    optima = [{"nll": float(fits[k][1]), "theta": fits[k][0]} for k in order]
    return optima[0]["theta"], optima


def _fit_nuisances(prob_c, th0: dp.Theta, noise_mask: dp.Theta, W) -> dp.Theta:
    """The measurement chain of `th0` fitted under the problem `prob_c` on the bin weights `W` (the unit fixed)."""
    return _fit(prob_c, [th0], [noise_mask], [W])[0]


def _screen(prob, cands, z_cur, W_all):
    """The in-sample profile of every candidate on its start grid (forward evaluations only). **Returns:**
    ({candidate: its starts, best first}, {candidate: its best negative log-likelihood}, the current model's, number
    of starts)."""
    starts, owner = [], []
    for ci, c in enumerate(cands):
        for st in c.starts:
            starts.append(c.start(z_cur, st))
            owner.append(ci)
    vals = _eval(prob, starts + [z_cur], W_all)
    nll_cur = float(vals[-1])
    vals = vals[:-1]
    owner = np.asarray(owner)
    best_start, best_val = {}, {}
    for ci in range(len(cands)):
        sel = np.where(owner == ci)[0]
        v = vals[sel]
        v = np.where(np.isfinite(v), v, np.inf)
        order = sel[np.argsort(v, kind="stable")]
        best_start[ci] = [starts[j] for j in order if np.isfinite(vals[j])] or [starts[order[0]]]
        best_val[ci] = float(vals[order[0]])
    return best_start, best_val, nll_cur, len(starts)


def _shortlist(cands, best_val, nll_cur) -> list[int]:
    """The candidates to cross-validate: those that lower the likelihood at a start, best first, at most
    `N_SHORTLIST`; the best candidate of each cause first, so one cause cannot crowd out the others."""
    order = sorted(range(len(cands)), key=lambda ci: best_val[ci] - nll_cur)
    short, seen = [], set()
    for ci in order:
        if cands[ci].cause not in seen and best_val[ci] < nll_cur:
            short.append(ci)
            seen.add(cands[ci].cause)
    for ci in order:
        if len(short) >= N_SHORTLIST:
            break
        if ci not in short and best_val[ci] < nll_cur:
            short.append(ci)
    return short[:N_SHORTLIST]


def _candidate_finding(prob, c: Candidate, z_c: tuple, cand_held: float, st: _Step, *, c_bins: float,
                       design_model) -> tuple[Finding, str]:
    """The held-out test of one candidate from its (fold-A, fold-B) fits `z_c` and held-out score `cand_held`,
    against the current model of the step `st`. **Returns:** (the finding, its line for the log)."""
    WA, WB, mis_cur, m_tests = st.WA, st.WB, st.mis_cur, st.m_tests
    ctx = prob.ctx
    phi = 0.5 * (dispersion(z_c[0], prob, WB) + dispersion(z_c[1], prob, WA))
    lam = 2.0 * (st.cur_held - cand_held) / (c_bins * phi)  # the likelihood-ratio statistic, for the record
    (z_dem, _), res = hac_statistic((st.z_cur_A, st.z_cur_B), z_c, prob, (WA, WB), c.n_params, "demeaned",
                                    return_residuals=True)
    zdm = float(dm_statistic(*res, c.n_params, DM_FORM)[0])
    loc = local_evidence(*res, c.n_params)
    thr = float(scipy.stats.chi2.ppf(1.0 - ALPHA / m_tests, c.n_params))
    thr_dm = float(scipy.stats.norm.ppf(1.0 - ALPHA_DM / m_tests))
    (m_A, sq_A, ra), (m_B, sq_B, rb) = lk.held_out_misfit(z_c[0], prob, WB), lk.held_out_misfit(z_c[1], prob, WA)
    mis_c = 0.5 * (m_A + m_B)
    gain = mis_cur - mis_c
    size = (st.sq_cur - sq_A - sq_B) / lk.n_series(prob)
    by_run = size_by_run(prob, st.sq_cur_runs - ra - rb)
    # the parameters of a candidate that is not accepted: the mean of its two fold fits
    z_full = dp.mean(z_c[0], z_c[1])
    f = Finding(
        cause=c.cause, location=c.location, gain_db=float(gain), size_db2=float(size), size_by_run=by_run,
        statistic=float(lam),
        threshold=thr, n_params=c.n_params, significant=bool(lam > thr and zdm > thr_dm and size >= MIN_SIZE_DB2),
        z=z_full,
        step=st.step, parameters=parameters_of(c, z_full, design_model, ctx.emag),
        evidence=(
            f"{c.describe}; held-out misfit {mis_cur:.2f} → {mis_c:.2f} dB ({size:.0f} dB² per series); held-out "
            "likelihood ratio "
            f"{lam:.1f} (quasi-likelihood dispersion {phi:.2f}) vs χ²_{c.n_params} quantile {thr:.1f} "
            f"(α = {ALPHA:g}/{m_tests}); Diebold–Mariano z = {zdm:.1f} vs {thr_dm:.2f} (α = {ALPHA_DM:g}/{m_tests}, "
            f"{DM_FORM} form; demeaned form z = {z_dem:.1f}); "
            + _local_text(loc)
        ),
        local=loc, dm_z=float(zdm), dm_threshold=thr_dm,
    )
    line = (f"gain {gain:.2f} dB ({size:.0f} dB²/series), Λ = {lam:.1f} (threshold {thr:.1f}), φ = {phi:.2f}, "
            f"DM z = {zdm:.2f} "
            f"(demeaned {z_dem:.2f}); {_local_text(loc)}")
    return f, line


def _cross_validate(prob, cands, short, best_start, z_cur, *, step, noise_mask, weights, c_bins, design_model, say):
    """The cross-validated fits of the shortlisted candidates and of the current model (fold A → scored on B, fold B
    → scored on A) and each candidate's held-out test. **Returns:** (the step's `_Step`, its findings)."""
    W_all, WA, WB = weights
    Z0, M, Wfit = [], [], []
    for ci in short:
        m = cands[ci].mask(z_cur)
        for w in (WA, WB):  # the full-campaign fit is made for the accepted candidate only
            Z0.append(best_start[ci][0])
            M.append(m)
            Wfit.append(w)
    # the current model refitted (noise only) on each fold
    for w in (WA, WB):
        Z0.append(z_cur)
        M.append(noise_mask)
        Wfit.append(w)
    zf = _fit(prob, Z0, M, Wfit)
    z_cur_A, z_cur_B = zf[-2], zf[-1]
    # held-out scores
    Zs, Ws = [], []
    for k, ci in enumerate(short):
        Zs += [zf[2 * k], zf[2 * k + 1]]
        Ws += [WB, WA]
    Zs += [z_cur_A, z_cur_B]
    Ws += [WB, WA]
    held = _eval_w(prob, Zs, Ws)
    cur_held = held[-2] + held[-1]
    (m_A, sq_A, ra), (m_B, sq_B, rb) = lk.held_out_misfit(z_cur_A, prob, WB), lk.held_out_misfit(z_cur_B, prob, WA)
    mis_cur, sq_cur = 0.5 * (m_A + m_B), sq_A + sq_B
    st = _Step(step=step, z_cur=z_cur, z_cur_A=z_cur_A, z_cur_B=z_cur_B, WA=WA, WB=WB, W_all=W_all,
               cur_held=cur_held, mis_cur=mis_cur, sq_cur=sq_cur, m_tests=len(short), sq_cur_runs=ra + rb)
    out = []
    for k, ci in enumerate(short):
        f, line = _candidate_finding(prob, cands[ci], (zf[2 * k], zf[2 * k + 1]), held[2 * k] + held[2 * k + 1],
                                     st, c_bins=c_bins, design_model=design_model)
        out.append(f)
        say(f"step {step}: {f.cause} {f.location}: {line}")
    return st, out


@dataclass
class _Record:
    """What the search remembers across its steps: every finding, the accepted ones (and at which step), and per
    step the screened and shortlisted candidates (for `supersede`)."""

    findings: list = field(default_factory=list)
    accepted: list = field(default_factory=list)
    accepted_at: dict = field(default_factory=dict)  # step → the finding accepted there
    screened: dict = field(default_factory=dict)  # step → {candidate key: whether it lowered the likelihood at a start}
    shortlisted: dict = field(default_factory=dict)  # step → keys cross-validated
    last_step: int = 0

    @property
    def accepted_keys(self) -> set:
        return {(f.cause, f.location) for f in self.accepted}

    def ranked(self) -> list:
        """Each candidate once, its latest measurement, ranked by gain (superseded ones marked)."""
        latest: dict = {}
        for f in self.findings:
            latest[(f.cause, f.location)] = f
        supersede(latest, self.accepted_at, self.screened, self.shortlisted, self.last_step)
        return sorted(latest.values(), key=lambda f: -f.gain_db)


def run_search(prob: lk.Problem, design_model, *, c_bins: float, progress=None, log=None, infos=None,
               start_jitter: float = 0.0) -> SearchResult:
    """The extend–fit–measure loop on a prepared campaign (see the module docstring). `start_jitter`: the
    measurement chain's start perturbed by that much (N(0, 1) times it, in its log units), for reproducibility
    checks; 0 (the default) starts where the nuisance-only fit put it."""
    ctx = prob.ctx
    n_emag = len(ctx.emag)
    z0 = dp.host(dp.neutral_theta(n_emag, prob.log_floor0, prob.noise0))
    noise_mask = dp.nuisance_mask(z0)  # the measurement chain: refitted in every fit
    if start_jitter:
        z0 = dp.jitter(z0, noise_mask, start_jitter)
    W_all = lk.all_weights(prob)
    weights = (W_all, *lk.fold_weights(prob))
    timing: dict[str, float] = {}
    messages: list[str] = []

    def say(msg):
        messages.append(msg)
        if log:
            log(msg)

    # the design model with its measurement chain fitted (noise level and edge, sensor floors: the nuisances every
    # model refits)
    t0 = time.time()
    z_cur = _fit(prob, [z0], [noise_mask], [W_all])[0]
    z_base = z_cur  # the design model with its measurement chain: the baseline of every gain
    timing["baseline"] = time.time() - t0
    say(f"baseline (design model, measurement chain refitted) in {timing['baseline']:.1f} s")
    rec = _Record()
    sim_cache: dict = {}  # the transient simulator of the simulated candidates, reused while the base model holds

    for step in range(1, MAX_STEPS + 1):
        cands = build_candidates(n_emag, ctx.emag, accepted=rec.accepted_keys, z_current=z_cur)
        # --- screening: the in-sample profile on each candidate's start grid (forward evaluations only)
        t0 = time.time()
        best_start, best_val, nll_cur, n_starts = _screen(prob, cands, z_cur, W_all)
        timing[f"step{step}_screen"] = time.time() - t0
        say(f"step {step}: screened {n_starts} starts of {len(cands)} candidates in {timing[f'step{step}_screen']:.1f} s "
            f"(the current model's negative log-likelihood {nll_cur:.3f})")
        short = _shortlist(cands, best_val, nll_cur)
        rec.last_step = step
        rec.screened[step] = {c.key: bool(best_val[ci] < nll_cur) for ci, c in enumerate(cands)}
        rec.shortlisted[step] = {cands[ci].key for ci in short}
        if progress:
            progress(f"step {step}: {len(cands)} candidates screened, {len(short)} cross-validated")
        if not short:
            say(f"step {step}: no candidate lowers the likelihood at any start; stop")
            break
        # --- cross-validated fits: fold A → score on B, fold B → score on A
        t0 = time.time()
        st, step_findings = _cross_validate(prob, cands, short, best_start, z_cur, step=step, noise_mask=noise_mask,
                                            weights=weights, c_bins=c_bins, design_model=design_model, say=say)
        timing[f"step{step}_crossval"] = time.time() - t0
        # --- simulated candidates (gear backlash): the clearance changes the transient, not z
        if infos is not None:
            t0 = time.time()
            step_findings += _simulated_findings(prob, design_model, infos, st, c_bins=c_bins,
                                                 accepted_keys=rec.accepted_keys, say=say, sim_cache=sim_cache)
            timing[f"step{step}_simulated"] = time.time() - t0
        rec.findings += step_findings
        sig = [f for f in step_findings if f.significant]
        if not sig:
            say(f"step {step}: nothing significant; stop")
            break
        best = max(sig, key=lambda f: f.statistic - f.threshold)
        if best.excess is None:  # the accepted extension fitted to the whole campaign
            ci = next(ci for ci in short if cands[ci].key == (best.cause, best.location))
            t0 = time.time()
            best.z, best.optima = _full_fit(prob, cands[ci], best_start[ci], z_cur, W_all)
            best.optima_phi = dispersion(best.z, prob, W_all)
            say(f"step {step}: {best.cause} {best.location} fitted to the campaign from its best "
                f"{len(best.optima)} grid starts: negative log-likelihoods "
                + ", ".join(f"{o['nll']:.3f}" for o in best.optima))
            best.parameters = parameters_of(cands[ci], best.z, design_model, ctx.emag)
            best.candidate = cands[ci]
            timing[f"step{step}_full_fit"] = time.time() - t0
        if best.refine is not None:  # a simulated cause: its size refined on the likelihood profile
            t0 = time.time()
            est, b_est, best.excess = best.refine()
            best.estimates = [est]
            best.parameters = best.parameters | {"half_clearance_m": b_est}
            timing[f"step{step}_refine"] = time.time() - t0
            say(f"step {step}: {best.cause} {best.location} refined on its likelihood profile in "
                f"{timing[f'step{step}_refine']:.1f} s: {_est.estimate_text(est)}")
        rec.accepted.append(best)
        rec.accepted_at[step] = best
        z_cur = best.z
        if best.excess is not None:
            prob = _sim.with_excess(prob, best.excess)
        say(f"step {step}: accepted {best.cause} {best.location}")
    if rec.accepted:
        t0 = time.time()
        add_estimates(rec.accepted, z_cur, prob, W_all, c_bins=c_bins, design_model=design_model)
        timing["estimates"] = time.time() - t0
        say(f"estimates with standard errors in {timing['estimates']:.1f} s")
    return SearchResult(z_design=z_base, z_final=z_cur, findings=rec.ranked(), accepted=rec.accepted, timing=timing,
                        log=messages, problem=prob)


def add_estimates(accepted: list, z, prob: lk.Problem, weights: tuple, *, c_bins: float, design_model) -> None:
    """Set `estimates` of each accepted Theta cause (a simulated cause has its own, from its profile): one joint
    quasi-likelihood covariance of every entry the final model `z` frees — the accepted causes' parameters and the
    measurement chain — at the final model's dispersion (`diagnosis.estimates`)."""
    fitted = [f for f in accepted if f.candidate is not None]
    if not fitted:
        return
    mask = dp.nuisance_mask(z)
    for f in fitted:
        mask = dp.union(mask, f.candidate.mask(z))
    phi = dispersion(z, prob, weights)
    index, cov = _est.covariance(z, mask, prob, weights, c_bins=c_bins, phi=phi)
    for f in fitted:
        f.estimates = _est.cause_estimates(f.candidate, z, index, cov, design_model, prob.ctx.emag)
        if f.optima and len(f.optima) > 1:  # other optima the data do not reject widen the intervals
            others = []
            for o in f.optima[1:]:
                lr = 2.0 * (o["nll"] - f.optima[0]["nll"]) / (c_bins * f.optima_phi)
                if np.isfinite(lr) and lr < _est.other_optimum_threshold(f.candidate.n_params):
                    others.append(_est.cause_estimates(f.candidate, o["theta"], index, cov, design_model,
                                                       prob.ctx.emag))
            _est.cover_other_optima(f.estimates, others)
