"""The spectral fit (issue 4) against a synthetic campaign made with the *transient simulator* (not the
frequency-domain model the fit uses, so the test is not an inverse crime): a perturbed unit (not RDU-1 itself) whose
stiffnesses are moved by up to ±40 % and dampings by up to ×2, three steady runs at rated, part and light load, each
recorded with a white sensor floor like the reference bench's (the fit models it as a nuisance).

What must hold: every stiffness whose mode is visible in the channels is recovered to 2 %, every such damping to 25 %,
starting from the design values; a parameter whose mode lies above the excitation band is reported not identifiable;
the loss gradient agrees with finite differences. "Visible" is decided here from the truth model alone (modal
strain-energy and dissipation shares, mode below the noise band), not by the fit's own identifiability report."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from torsion_jax import fit as F
from torsion_jax import modal
from torsion_jax.design import load_design
from torsion_jax.model.drive_unit import ELEMENTS, coupling_matrix, get_param, set_params
from torsion_jax.simulate import simulate
from torsion_jax.synthetic import perturbed_design

SEED = 1
RUNS = (("rated", 4.0), ("part_load", 1.0), ("light_load", 0.03))
DURATION_S = 2.0
NAMES = [f"stiffness.{e}" for e in ELEMENTS] + [f"damping.{e}" for e in ELEMENTS]


def _truth_factors(rng):
    out = {}
    for n in NAMES:
        if n.startswith("stiffness."):
            out[n] = rng.uniform(0.6, 1.4)  # ±40 %
        else:
            out[n] = math.exp(rng.uniform(-math.log(2.0), math.log(2.0)))  # ×1/2 … ×2
    return out


@pytest.fixture(scope="module")
def campaign():
    start = perturbed_design(load_design("rdu1"), SEED, 0.15)  # another unit than RDU-1
    rng = np.random.default_rng(SEED + 77)
    factors = _truth_factors(rng)
    truth_vals = {n: float(get_param(start, n)) * factors[n] for n in NAMES}
    truth = set_params(start, truth_vals)
    meas = [
        _with_sensor_floor(simulate(truth, T, 1680.0, DURATION_S, sample_rate_hz=20480.0, seed=SEED * 10 + k,
                                    name=name), rng)
        for k, (name, T) in enumerate(RUNS)
    ]
    return start, truth, truth_vals, meas


SENSOR_FLOOR = 3.5e-11  # (rad/s)²/Hz, one-sided: the reference bench's vibrometer floor (white)


def _with_sensor_floor(meas, rng):
    """The simulated run as a bench records it: plus white sensor noise of one-sided PSD `SENSOR_FLOOR` per channel
    (σ² = N f_s / 2). Without it the record above the excitation band is numerical noise at ~1e-18, which no bench
    shows and which a log-spectral loss weighs like signal."""
    import dataclasses

    sigma = math.sqrt(SENSOR_FLOOR * float(meas.sample_rate_hz) / 2.0)
    return dataclasses.replace(meas, data=meas.data + sigma * rng.standard_normal(meas.data.shape))


@pytest.fixture(scope="module")
def fitted(campaign):
    start, truth, truth_vals, meas = campaign
    return F.fit(start, meas, ["stiffness.*", "damping.*"], F.FitOptions(progress=False))


def _visible(truth):
    """Elements whose stiffness / damping a visible mode carries: the mode lies below 0.8 × the noise bandwidth and
    the element holds ≥ 30 % of its strain energy (stiffness) or ≥ 50 % of its dissipation (damping)."""
    m = modal.modes(truth)
    f = np.asarray(m.frequency_hz)
    ok = f < 0.8 * float(truth.excitation.noise_bandwidth_hz)
    strain = np.asarray(modal.energy_fractions(truth, m))  # (E, m)
    gv = np.asarray(coupling_matrix(truth)) @ np.asarray(m.shapes)  # (E, m)
    d = np.asarray([float(getattr(truth.damping, e)) for e in ELEMENTS])
    diss = d[:, None] * gv**2
    diss = diss / diss.sum(axis=0, keepdims=True)
    k_vis = {e for i, e in enumerate(ELEMENTS) if np.any(ok & (strain[i] >= 0.3))}
    d_vis = {e for i, e in enumerate(ELEMENTS) if np.any(ok & (diss[i] >= 0.5))}
    k_hidden = {e for i, e in enumerate(ELEMENTS) if not np.any(ok & (strain[i] >= 0.05))}
    return k_vis, d_vis, k_hidden


def test_fit_recovers_visible_stiffness_and_damping(campaign, fitted):
    start, truth, truth_vals, _ = campaign
    res = fitted
    k_vis, d_vis, _ = _visible(truth)
    assert len(k_vis) >= 5 and len(d_vis) >= 2, (k_vis, d_vis)  # the check is not vacuous
    got = dict(zip(res.names, res.fitted, strict=True))
    ident = dict(zip(res.names, res.identifiable, strict=True))
    report = {n: (truth_vals[n], got[n], got[n] / truth_vals[n] - 1, ident[n]) for n in NAMES}
    for e in k_vis:
        n = f"stiffness.{e}"
        assert ident[n], (n, report[n])
        assert abs(got[n] / truth_vals[n] - 1) < 0.02, (n, report)
    for e in d_vis:
        n = f"damping.{e}"
        # (its identifiability flag may be conservative: two dampings of one mode are strongly correlated)
        assert abs(got[n] / truth_vals[n] - 1) < 0.25, (n, report)
    # a parameter the fit calls identifiable is not given a confident wrong value either
    for n in NAMES:
        if ident[n]:
            tol = 0.02 if n.startswith("stiffness.") else 0.25
            assert abs(got[n] / truth_vals[n] - 1) < max(tol, 4.0 * float(res.rel_std_error[res.names.index(n)])), (
                n, report[n])
    assert res.misfit_after_db < res.misfit_before_db


def test_start_was_off_by_more_than_the_tolerance(campaign):
    start, truth, truth_vals, _ = campaign
    k_vis, _, _ = _visible(truth)
    off = [abs(float(get_param(start, f"stiffness.{e}")) / truth_vals[f"stiffness.{e}"] - 1) for e in k_vis]
    assert max(off) > 0.1  # at least one visible stiffness starts more than 10 % away


def test_parameter_of_a_mode_above_the_band_is_not_identifiable(campaign, fitted):
    _, truth, _, _ = campaign
    _, _, k_hidden = _visible(truth)
    assert k_hidden, "the unit has a mode above the excitation band (mesh2 in RDU-1 derivatives)"
    ident = dict(zip(fitted.names, fitted.identifiable, strict=True))
    for e in k_hidden:
        assert not ident[f"stiffness.{e}"], (e, fitted.format_table())
    js = fitted.to_json()
    assert {n for n, p in js["parameters"].items() if not p["identifiable"]} >= {f"stiffness.{e}" for e in k_hidden}


def test_loss_gradient_matches_finite_differences(campaign):
    start, _, _, meas = campaign
    opts = F.FitOptions(progress=False, nperseg=2048, prior_tolerance=0.3)
    runs, _ = F.prepare_runs(start, meas[:2], opts)
    names = F.expand_params(start, ["stiffness.*", "damping.mesh1", "damping.freewheel"])
    obj = F.Objective(start, names, runs, F._theta0(start, names), opts)
    chain = F.fit_measurement_chain(start, runs, opts)  # the loss is a function of the unit and the nuisances
    x0 = obj.join(obj.theta0, chain)
    # the vector is the raveled parameter pytree: θ, the excitation shape, the floors of each run, by name
    p0 = obj.parameters(jnp.asarray(x0))
    assert isinstance(p0, F.FitParameters) and p0.names == tuple(names)
    np.testing.assert_array_equal(np.asarray(p0.ravel()), x0)
    np.testing.assert_array_equal(np.asarray(p0.noise), np.asarray(chain[0]))
    assert [v.shape for v in p0.log_floor] == [(len(r.channels),) for r in runs]
    assert p0.values() == pytest.approx({n: float(F.get_param(start, n)) for n in names}, rel=1e-12)
    theta = jnp.asarray(x0) + 0.05 * jnp.asarray(np.random.default_rng(0).standard_normal(x0.shape[0]))
    total = jax.jit(obj.total)
    g = np.asarray(jax.jit(jax.grad(obj.total))(theta))
    h = 1e-5
    fd = np.asarray([
        (float(total(theta.at[i].add(h))) - float(total(theta.at[i].add(-h)))) / (2 * h) for i in range(x0.shape[0])
    ])
    scale = np.max(np.abs(fd))
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6 * scale)
