"""Tests of the diagnosis: the frequency-domain model against independent references, the statistics of the gain
test, bad input, and the hidden-effect campaigns (data made with an effect the test knows and the code does not)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
import scipy.stats

import torsion_jax as tj
from torsion_jax.diagnosis import campaign as cp
from torsion_jax.spectra import window_statistics
from torsion_jax import freqresp as fr
from torsion_jax.diagnosis import parameters as dp

# --- the window kernel and the Welch statistics ---------------------------------------------------------------------


def test_hann_kernel_equals_scipy_welch_of_a_sinusoid():
    fs, L, f0, a = 2048.0, 512, 123.37, 0.7
    t = np.arange(16 * L) / fs
    x = a * np.cos(2 * np.pi * f0 * t + 0.3)
    f, P = scipy.signal.welch(x, fs=fs, window="hann", nperseg=L, noverlap=L // 2, detrend=False)
    model = 0.5 * a**2 * (np.asarray(fr.welch_line_kernel(jnp.asarray(f - f0), L, fs))
                          + np.asarray(fr.welch_line_kernel(jnp.asarray(f + f0), L, fs)))
    near = np.abs(f - f0) < 3 * fs / L
    np.testing.assert_allclose(model[near], P[near], rtol=2e-3)
    # the total power of the line is a²/2 (Parseval over the kernel)
    assert abs(np.sum(model) * fs / L / (0.5 * a**2) - 1) < 1e-3


def _line_shape(f, f0, order, Dth, T):
    """The diagnosis's Welch-expected line shape (both images) of unit-power lines, on the uniform bins `f`: the
    function `freqresp.welch_psd_model` calls (`freqresp.windowed_line_psd_uniform`), (n_f, n_lines)."""
    from torsion_jax.freqresp import windowed_line_psd_uniform

    f0 = jnp.atleast_1d(jnp.asarray(f0))
    order = jnp.broadcast_to(jnp.atleast_1d(jnp.asarray(order, dtype=jnp.float64)), f0.shape)
    cols = [windowed_line_psd_uniform(f[0], f.shape[0], f0[k:k + 1], order[k:k + 1], Dth, T, jnp.ones((1, 1)))[:, 0]
            for k in range(f0.shape[0])]
    return jnp.stack(cols, axis=1)


def test_wandering_line_shape_without_wander_is_the_hann_kernel():
    """D_θ = 0: the lag-domain line shape (freqresp's Hann autocorrelation) is the DTFT Hann kernel over ±m/2 bins,
    for the diagnosis's m (`freqresp.LINE_LAGS`)."""
    m = fr.LINE_LAGS
    fs, L = 10240.0, 2048
    T = L / fs
    fk = jnp.asarray([1234.567, 300.3, 37.0])
    f = jnp.arange(0.0, 4000.0, fs / L)
    o = jnp.asarray([1.0, 11.0, 66.0])
    k_w = _line_shape(f, fk, o, jnp.zeros(m + 1), T)
    k_h = fr.welch_line_kernel(f[:, None] - fk[None, :], L, fs) + fr.welch_line_kernel(f[:, None] + fk[None, :], L, fs)
    peak = float(jnp.max(k_h))
    # the Hann tail beyond ±m/2 bins, cut off, is below 1e-11 of the peak
    assert float(jnp.max(jnp.abs(k_w - k_h))) < 1e-9 * peak


def test_wandering_line_shape_of_a_wandering_speed_matches_welch():
    """A sinusoid whose frequency wanders as an Ornstein–Uhlenbeck process (the rigid-body mode driven by white torque
    noise and held by a viscous load), D(τ) = 2σ²τ_c²(τ/τ_c − 1 + e^{−τ/τ_c}): the Welch average of a long record
    against the diagnosis's line shape, and its power. (Measured over seeds 5–7: bin ratios within 13 %, their mean
    within 1.7 %; a Wiener phase, D ∝ |τ|, would show the lag sampling's aliasing, +6–10 % at ±12 bins, but is not
    the model's case.)"""
    m = fr.LINE_LAGS
    rng = np.random.default_rng(5)
    fs, L, f0, a, sw, tc = 2048.0, 512, 400.3, 1.0, 40.0, 0.05
    n = 600 * L
    rho = math.exp(-1.0 / (fs * tc))
    w = scipy.signal.lfilter([1.0], [1.0, -rho], rng.normal(0.0, sw * math.sqrt(1 - rho**2), n))
    x = a * np.cos(2 * np.pi * f0 * np.arange(n) / fs + np.cumsum(w) / fs)
    f, P = scipy.signal.welch(x, fs=fs, window="hann", nperseg=L, noverlap=L // 2, detrend=False)
    T = L / fs
    tau = np.arange(m + 1) * (T / m)
    Dth = jnp.asarray(2 * sw**2 * tc**2 * (tau / tc - 1 + np.exp(-tau / tc)))
    model = 0.5 * a**2 * np.asarray(_line_shape(jnp.asarray(f), f0, 1.0, Dth, T))[:, 0]
    near = np.abs(f - f0) < 12 * fs / L
    r = model[near] / P[near]
    assert abs(r.mean() - 1) < 0.05 and np.abs(r - 1).max() < 0.25, r
    assert abs(np.sum(model) * fs / L / (0.5 * a**2) - 1) < 2e-3
    # broader than the fixed line: the peak bin is well below the Hann kernel's (0.40 of it here)
    hann = 0.5 * a**2 * np.asarray(fr.welch_line_kernel(jnp.asarray(f - f0), L, fs))
    assert model.max() < 0.6 * hann.max()


def test_window_statistics_match_monte_carlo_and_closed_form():
    L, n = 256, 256 * 16
    k_eff, c_bins, K = window_statistics(L, n)
    assert K == 31
    # Hann: neighbouring-bin periodogram correlations (2/3)² and (1/6)²
    assert abs(c_bins - (1 + 2 * (4 / 9 + 1 / 36))) < 1e-9
    rng = np.random.default_rng(0)
    x = rng.standard_normal((400, n))
    _, P = scipy.signal.welch(x, fs=1.0, window="hann", nperseg=L, noverlap=L // 2, axis=-1)
    r = P[:, 10:100] / 2.0  # white noise of unit variance: S = 2 (one-sided, fs = 1)
    k_emp = 1.0 / np.var(r)
    assert abs(k_emp / k_eff - 1) < 0.06, (k_emp, k_eff)


# --- the frequency-domain model against the transient simulator ------------------------------------------------------


@pytest.fixture(scope="session")
def linear_run(rdu1):
    from torsion_jax.simulate import simulate

    return simulate(rdu1, 1.0, 1680.0, 2.0, seed=3)


def test_frequency_domain_model_matches_the_transient(rdu1, linear_run):
    """The expected Welch PSD of the design model (frequency domain, lines through the window kernel) against the
    Welch PSD of the project's diffrax transient of the same linear model: band medians within 1.5 dB."""
    info, _ = cp.prepare_run(linear_run, rdu1, nperseg=2048)
    ctx = dp.make_context(rdu1)
    S = np.asarray(jax.jit(dp.run_psd)(dp.neutral_theta(len(ctx.emag)), rdu1, ctx, info.run))
    P = np.asarray(info.run.P)
    f = np.asarray(info.run.freqs)
    for lo, hi in ((20, 200), (200, 1000), (1000, 3000), (3000, 4500)):
        sel = (f >= lo) & (f < hi)
        med = np.median(10 * np.log10(P[sel] / S[sel]), axis=0)
        # the median of log χ²_{2K}/2K is slightly below 0 dB (−0.2 dB at K ≈ 15)
        assert np.all(np.abs(med) < 1.5), (lo, hi, med)


def test_mesh_variation_at_depth_zero_skips_the_coupled_solve_exactly(rdu1, linear_run):
    """At depth 0 the model PSD skips Hill's coupled 2H × 2H solve (`freqresp._msv_coupled_forces`): its value and
    its gradient in every parameter of the variation equal those of the full solve, which runs at depth ±δ (the
    harmonics of both meshes in the band, H = 26 and 48). The mean over ±δ cancels the term linear in δ, so both
    agree to O(δ²) although the loss curves steeply in the depth (its slope is ~3e5 at depth 1e-3)."""
    import equinox as eqx

    info, _ = cp.prepare_run(linear_run, rdu1, nperseg=2048)
    ctx = dp.make_context(rdu1, f_max_hz=float(np.max(np.asarray(info.run.freqs))),
                          rotor_speed_min=float(info.run.rotor_speed))
    assert min(ctx.n_mesh_harmonics) >= 2
    th0 = dp.neutral_theta(len(ctx.emag))

    def loss(p, s):
        th = eqx.tree_at(lambda t: t.msv, th0, th0.msv.at[s].set(p))
        return jnp.sum(jnp.log(dp.run_psd(th, rdu1, ctx, info.run)))

    value_and_grad = jax.jit(jax.value_and_grad(loss), static_argnums=1)
    delta = 1e-10
    for s in (0, 1):
        p0 = jnp.asarray([0.0, math.log(0.45 / 0.55), math.log(0.02), 0.7])
        v0, g0 = value_and_grad(p0, s)
        (vp, gp), (vm, gm) = value_and_grad(p0.at[0].set(delta), s), value_and_grad(p0.at[0].set(-delta), s)
        near_v, near_g = 0.5 * (float(vp) + float(vm)), 0.5 * (np.asarray(gp) + np.asarray(gm))
        assert abs(float(v0) - near_v) < 1e-12 * abs(float(v0)), (s, float(v0), near_v)
        assert abs(float(g0[0])) > 1.0  # the depth moves the lines: the check can fail
        assert abs(float(g0[0]) - near_g[0]) < 1e-6 * abs(float(g0[0])), (s, float(g0[0]), near_g[0])
        np.testing.assert_array_equal(np.asarray(g0[1:]), 0.0)  # shape and phase act only through the depth
        np.testing.assert_allclose(near_g[1:], 0.0, atol=1e-6)


def test_prepared_wander_cosines_give_the_same_model_psd(rdu1, linear_run):
    """`prepare_run` computes the cosines of the line-wander integral once (`RunData.wander_cos`,
    `freqresp.wander_cosines`): they match NumPy's, and the model PSD equals the one that computes them in the
    evaluation, with a mesh variation on (the full Hill solve). The cosines do not depend on `theta`, so equal values
    mean equal gradients in it (the gradient is not compiled here: it would double the test's time)."""
    import equinox as eqx

    info, _ = cp.prepare_run(linear_run, rdu1, nperseg=2048)
    run = info.run
    assert run.wander_cos.shape == (fr.LINE_LAGS + 1, 600)
    fg = np.asarray(fr.wander_grid(rdu1.excitation.noise_bandwidth_hz))
    tau = np.arange(fr.LINE_LAGS + 1) * (2048 / float(run.fs) / fr.LINE_LAGS)
    np.testing.assert_allclose(np.asarray(run.wander_cos), np.cos(2 * np.pi * fg[None, :] * tau[:, None]),
                               rtol=0, atol=1e-12)
    bare = eqx.tree_at(lambda r: r.wander_cos, run, None, is_leaf=lambda x: x is None)
    ctx = dp.make_context(rdu1)
    th = dp.neutral_theta(len(ctx.emag))
    th = eqx.tree_at(lambda t: t.msv, th, th.msv.at[1, 0].set(0.1))
    psd = jax.jit(dp.run_psd)
    S1, S0 = np.asarray(psd(th, rdu1, ctx, run)), np.asarray(psd(th, rdu1, ctx, bare))
    np.testing.assert_allclose(S1, S0, rtol=1e-13, atol=0)
    assert np.ptp(np.log10(S0)) > 3  # lines and broadband: the comparison covers a spectrum, not a constant


def test_simulated_power_is_added_to_the_unit_model(rdu1):
    """`RunData.excess` (the backlash candidate's simulated rattle power) is added to the unit's model before the
    sensor floors, also where the unit's model lies far under the floor (a factor 1 + ΔP/S with S taken as model
    minus floor cancelled to S = 0 there and overflowed); it is bounded below by `EXCESS_MIN_FACTOR` of the model."""
    import equinox as eqx
    from pathlib import Path

    folder = Path(__file__).parent / "data" / "calibration" / "none"
    meas = tj.read_measurement(next(p for p in sorted(folder.glob("*.json")) if p.name != "LABEL.json"))
    info, _ = cp.prepare_run(meas, rdu1)
    ctx = dp.make_context(rdu1)
    psd = jax.jit(dp.run_psd)
    th0 = dp.neutral_theta(len(ctx.emag))  # no sensor floors
    S = np.asarray(psd(th0, rdu1, ctx, info.run))
    assert np.all(S > 0) and not np.any(np.asarray(info.run.excess))

    def with_excess(x):
        return eqx.tree_at(lambda r: r.excess, info.run, jnp.asarray(x))

    dP = 1e-3 * S * (1.0 + np.arange(S.shape[0]) % 3)[:, None]
    np.testing.assert_allclose(np.asarray(psd(th0, rdu1, ctx, with_excess(dP))), S + dP, rtol=1e-12)
    # a floor 20 decades above the unit's model everywhere: the total is still unit + excess + floor
    floor = 1e20 * float(S.max())
    th = dp.neutral_theta(len(ctx.emag), log_floor=jnp.full((1, S.shape[1]), math.log(floor)))
    tot = np.asarray(psd(th, rdu1, ctx, with_excess(dP)))
    np.testing.assert_allclose(tot, floor + S + dP, rtol=1e-12)
    # a negative excess larger than the model: the model is kept at EXCESS_MIN_FACTOR of itself
    np.testing.assert_allclose(np.asarray(psd(th0, rdu1, ctx, with_excess(-5.0 * S))), dp.EXCESS_MIN_FACTOR * S,
                               rtol=1e-12)


def test_mesh_stiffness_variation_lines_match_the_transient(rdu1):
    """A rectangle mesh-stiffness variation in mesh1 (depth 0.25, contact ratio 1.45, edges 0.02 of a cycle) and no
    transmission error or noise: the power of every mesh1 harmonic line in the band, frequency-domain model (the
    rectangle's harmonics, coupled through the varying stiffness: Hill's harmonic balance) against the Welch PSD
    of the project's transient. (Measured: within 0.25 dB at all 12 lines of both channels; without the coupling
    the same lines are off by up to 9 dB.)"""
    import equinox as eqx

    from torsion_jax.model import elements as el
    from torsion_jax.simulate import simulate

    ex = rdu1.excitation
    base = eqx.tree_at(lambda m: (m.excitation.transmission_error_mesh1_m, m.excitation.transmission_error_mesh2_m),
                       rdu1, (jnp.zeros_like(ex.transmission_error_mesh1_m), jnp.zeros_like(ex.transmission_error_mesh2_m)))
    depth, eps, width = 0.25, 1.45, 0.02
    mv = el.MeshVariation(mesh1_depth=jnp.asarray(depth), mesh1_contact_ratio=jnp.asarray(eps),
                          smoothing=jnp.asarray(width))
    truth = eqx.tree_at(lambda m: m.mesh_variation, base, mv, is_leaf=lambda x: x is None)
    meas = simulate(truth, 4.0, 1680.0, 1.0, seed=0, noise=False)
    info, _ = cp.prepare_run(meas, base, nperseg=2048)
    f_top = float(np.max(np.asarray(info.run.freqs)))
    ctx = dp.make_context(base, f_max_hz=f_top, rotor_speed_min=float(info.run.rotor_speed))
    th = dp.neutral_theta(len(ctx.emag))
    p_msv = jnp.asarray([depth, math.log((eps - 1) / (2 - eps)), math.log(width), 0.0])
    th = eqx.tree_at(lambda t: t.msv, th, th.msv.at[0].set(p_msv))
    # no broadband noise, as in the transient: the model's noise RMS scaled by e^-30 (the excitation shape's level is a
    # nuisance with a bounded range, `measurement_chain.NOISE_LOWER`, so the noise is switched off in the model)
    quiet = eqx.tree_at(lambda m: m.excitation.motor_torque_noise_Nm, base,
                        base.excitation.motor_torque_noise_Nm * math.exp(-30.0))
    S = np.asarray(jax.jit(dp.run_psd)(th, quiet, ctx, info.run))
    P = np.asarray(info.run.P)
    f = np.asarray(info.run.freqs)
    f_mesh = int(base.teeth.pinion1) * float(info.run.rotor_speed) / (2 * math.pi)
    df = f[1] - f[0]
    errs = []
    for h in range(1, int(f_top / f_mesh) + 1):
        sel = np.abs(f - h * f_mesh) <= 6 * df
        if not sel.any() or abs(h * f_mesh - f[sel].mean()) > 3 * df:
            continue
        floor = np.median(P[:, 0])
        if P[sel, 0].max() < 1e3 * floor:  # only lines well above the numerical floor
            continue
        errs.append(10 * np.log10(P[sel].sum(axis=0) / S[sel].sum(axis=0)))
    errs = np.asarray(errs)
    assert len(errs) >= 6, len(errs)
    assert np.max(np.abs(errs)) < 1.0, errs


# --- one preparation of the campaign ----------------------------------------------------------------------------------


def test_the_diagnosis_prepares_a_campaign_once_and_starts_its_chain_on_those_runs(rdu1, monkeypatch):
    """Each steady run is Welch-estimated once (one channel at a time, the diagnosis's rules), and the measurement
    chain's start is fitted on the very `RunSpectra` the likelihood's arrays come from."""
    from torsion_jax.diagnosis import core
    from torsion_jax.problem import runs as pr
    from torsion_jax.problem import DIAGNOSIS, RunSpectra

    folder = tj.bundled_path("rdu1/campaign")
    meas = [tj.read_measurement(p) for p in sorted(folder.glob("*.json"))]
    steady = [m for m in meas if m.run == "steady"]
    calls, seen = [], []
    welch = pr.welch_numpy
    monkeypatch.setattr(pr, "welch_numpy", lambda *a, **k: calls.append(1) or welch(*a, **k))

    def chain(model, runs, options):
        seen.extend(runs)
        return jnp.asarray([0.0, 0.0, 0.0]), [jnp.full((len(r.channels),), -30.0) for r in runs]

    monkeypatch.setattr(core, "fit_measurement_chain", chain)
    prob, infos, skipped = core.build_problem(rdu1, meas, ramps="use")
    # the 10 s ramp is 12 segments of 0.8 s (16,384 samples), each a run of the campaign
    ramp = [m for m in meas if m.run == "ramp"]
    assert [m.n_samples for m in ramp] == [204800] and not skipped
    assert len(infos) == len(steady) + 12
    segs = [i.name for i in infos if i.spectra.segment is not None]
    assert segs == [f"ramp_up@{(4096 + 16384 * k) / 20480:.2f}s" for k in range(12)]
    assert len(calls) == sum(len(i.channels) for i in infos)  # one Welch estimate per run and channel
    assert all(isinstance(r, RunSpectra) for r in seen) and [id(r) for r in seen] == [id(i.spectra) for i in infos]
    for i in infos:  # the likelihood's arrays are the prepared run's, by the diagnosis's rules
        np.testing.assert_array_equal(np.asarray(i.run.P), i.spectra.psd)
        assert i.spectra.band[0] == max(DIAGNOSIS.band_low_bins * i.spectra.df_hz, DIAGNOSIS.band_low_hz)
        assert float(i.run.rotor_speed) == i.spectra.rotor_speed_rad_s
        assert i.spectra.rotor_speed_rpm == pytest.approx(i.spectra.rotor_speed_rad_s * 30.0 / math.pi, rel=1e-15)
    np.testing.assert_array_equal(np.asarray(prob.log_floor0), -30.0)
    # the ramp's channels are one series each of the size rule, whatever its segment count
    shares = sorted(i.run.series_share for i in infos)
    assert shares == [1.0 / 12] * 12 + [1.0] * len(steady)
    # by default a ramp beside steady runs is left out, with its reason (the CLI offers the same choices)
    _, skipped = core.prepare_infos(rdu1, steady[:1] + ramp)
    assert [n for n, _ in skipped] == ["ramp_up"]
    from torsion_jax.cli import build_parser
    from torsion_jax.problem import RAMP_CHOICES

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["diagnose"]
    assert tuple(next(a for a in sub._actions if a.dest == "ramps").choices) == RAMP_CHOICES


def test_the_excitation_shape_stays_in_the_range_of_the_nuisance_only_fit():
    """Inside the range the diagnosis's excitation shape is the parameter itself (value and gradient); beyond it the
    shape stays at the bound with zero gradient, so a noise edge sharper than any finite order (optimum n → ∞) gives
    a converged fit at the bound instead of one that drifts as long as it runs."""
    from torsion_jax import measurement_chain as mc

    th = dp.neutral_theta(2)
    inside = dp.replace(th, log_noise=jnp.asarray(0.1), log_noise_cut=jnp.asarray(-0.2),
                        log_noise_order=jnp.asarray(math.log(6.0)))
    np.testing.assert_array_equal(np.asarray(dp.noise_params(inside)), [0.2, -0.2, math.log(6.0)])
    beyond = dp.replace(th, log_noise=jnp.asarray(2.0), log_noise_cut=jnp.asarray(-5.0),
                        log_noise_order=jnp.asarray(9.0))
    np.testing.assert_array_equal(np.asarray(dp.noise_params(beyond)), [mc.NOISE_UPPER[0], mc.NOISE_LOWER[1],
                                                                         mc.NOISE_UPPER[2]])
    g = jax.grad(lambda t: jnp.sum(dp.noise_params(t) * jnp.asarray([1.0, 2.0, 3.0])))
    gi, gb = g(inside), g(beyond)
    assert (float(gi.log_noise), float(gi.log_noise_cut), float(gi.log_noise_order)) == (2.0, 2.0, 3.0)
    assert (float(gb.log_noise), float(gb.log_noise_cut), float(gb.log_noise_order)) == (0.0, 0.0, 0.0)


# --- bad input → exit 2 ----------------------------------------------------------------------------------------------


def test_cli_bad_inputs_exit_2(tmp_path, capsys):
    from torsion_jax.cli import main

    src = tj.bundled_path("rdu1/campaign/ramp_up.json")
    # a ramp shorter than one segment (0.8 s at 20,480 Hz), alone
    m = tj.read_measurement(src)
    short = tmp_path / "short" / "ramp_up.json"
    a, b = m.rotor_speed_rpm
    tj.write_measurement(dataclasses.replace(m, data=m.data[:10000].copy(), path=None,
                                             rotor_speed_rpm=(a, a + (b - a) * 10000 / m.n_samples)), short)
    assert main(["diagnose", "--design", "rdu1", str(short), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "expected at least one steady run or a ramp of at least one segment (0.8 s" in err[0]
    assert not (tmp_path / "o").exists()
    assert main(["diagnose", "--design", "rdu1", str(tmp_path / "missing.json"), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()
    bad = tmp_path / "bad.json"
    bad.write_text(src.read_text().replace('"steady"', '"steady"').replace('"ramp"', '"sideways"'))
    assert main(["diagnose", "--design", "rdu1", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()


# --- the hidden-effect campaigns ----------------------------------------------------------------------------------

CASES = {
    "no_effect": [],
    "parameter_error": [("parameter_error", "stiffness.chain")],
    "motor_torque_ripple": [("motor_torque_ripple", "motor")],
    "gear_backlash": [("gear_backlash", "mesh1")],
    "mesh_stiffness_variation": [("mesh_stiffness_variation", "mesh1")],
    "freewheel_nonlinear_stiffness": [("freewheel_nonlinear_stiffness", "freewheel")],
    "bearing_compliance": [("bearing_compliance", "mesh1")],
    # generator laws that differ from the candidate's (synthetic.FORMS)
    "mesh_stiffness_trapezoid": [("mesh_stiffness_variation", "mesh1", "trapezoid")],
    "freewheel_cubic": [("freewheel_nonlinear_stiffness", "freewheel", "cubic")],
    "freewheel_two_stage": [("freewheel_nonlinear_stiffness", "freewheel", "two_stage")],
}
SEED = 7


def _expected(name):
    return {(e[0], e[1]) for e in CASES[name]}


@pytest.fixture(scope="session")
def hidden_campaigns(tmp_path_factory):
    """The campaigns are made lazily, once per session, by the project's transient simulator."""
    from torsion_jax.synthetic import make_campaign

    root = tmp_path_factory.mktemp("hidden")
    made = {}

    def get(name):
        if name not in made:
            made[name] = make_campaign(root / name, CASES[name], seed=SEED, duration_s=2.0)
        return made[name]

    return get


def _diagnose_case(truth):
    from torsion_jax.diagnose import diagnose
    from torsion_jax.measurement import read_measurement, resolve_design_for

    # the code under test sees only the measurement files and the design (without the effect)
    meas = [read_measurement(p) for p in truth["sidecars"]]
    model = resolve_design_for(meas, None)
    return diagnose(model, meas)


# Measured on this machine (seed 7, synthetic campaigns with the reference bench's sensor floor, band to 0.45 fs with
# the measurement chain): every case but one is diagnosed exactly (the cause at its location and nothing else). The
# miss names no false cause.
# Cases the diagnosis misses (strict xfail: a find turns the test red, to be moved out of here). Empty since the
# excitation shape's range (`measurement_chain.NOISE_UPPER`): the exponential freewheel (seed 7), missed since
# 2026-12-16 while the unbounded noise-edge order drifted, is found.
KNOWN_MISSES: dict[str, str] = {}


class _HiddenCase:
    """One hidden-effect campaign per class (its diagnosis a class-scoped fixture), so that the test workers
    (`--dist loadscope`) share the cases out."""

    name = ""

    @pytest.fixture(scope="class")
    def diagnosed(self, hidden_campaigns):
        truth = hidden_campaigns(self.name)
        return truth, _diagnose_case(truth)

    def test_no_false_cause(self, diagnosed):
        """Whatever is missed, nothing outside the hidden effects is accepted (also for a known miss, whose strict
        xfail below would pass on a false cause as well)."""
        _, d = diagnosed
        got = {(f.cause, f.location) for f in d.search.accepted}
        assert got <= _expected(self.name), [f.as_json() for f in d.search.findings]

    def test_hidden_effect_is_found(self, diagnosed, request):
        if self.name in KNOWN_MISSES:
            request.applymarker(pytest.mark.xfail(strict=True, reason=KNOWN_MISSES[self.name]))
        _, d = diagnosed
        got = [(f.cause, f.location) for f in d.search.accepted]
        assert set(got) == _expected(self.name) and len(got) == len(CASES[self.name]), (
            got, [f.as_json() for f in d.search.findings])
        if got:
            assert d.final_misfit_db < d.baseline_misfit_db


# The cases below whose generator has the very law of the candidate that must find it (ripple lines, the simulator's
# own clearance, the same tanh-edged stiffness pulse, the eMBD bearings, a stiffness factor) check the diagnosis's
# consistency with its own simulator, not diagnosis: they run with `-m slow`. The default set diagnoses the seven
# independent calibration units instead (tests/test_diagnose_calibration.py: the same causes on the reference bench),
# and the synthetic cases whose generator law differs from the candidate's: the cubic and the two-stage freewheel
# against the tangent law, the trapezoidal stiffness variation against the tanh-edged rectangle. The "exponential"
# freewheel is the candidate's own tangent law (k(T) = k0 (1 + T/T_ref)): consistency, with `-m slow`.
CIRCULAR = pytest.mark.slow


@CIRCULAR
class TestHiddenNoEffect(_HiddenCase):
    name = "no_effect"


@CIRCULAR
class TestHiddenMotorTorqueRipple(_HiddenCase):
    name = "motor_torque_ripple"


@CIRCULAR
class TestHiddenGearBacklash(_HiddenCase):
    name = "gear_backlash"


@CIRCULAR
class TestHiddenMeshStiffnessVariation(_HiddenCase):
    name = "mesh_stiffness_variation"


@CIRCULAR
class TestHiddenFreewheel(_HiddenCase):
    """The exponential law, whose tangent stiffness is the candidate's own law."""

    name = "freewheel_nonlinear_stiffness"


class TestHiddenMeshStiffnessTrapezoid(_HiddenCase):
    """Linear-ramped (trapezoidal) stiffness variation, 12 harmonics, against the tanh-edged rectangle candidate."""

    name = "mesh_stiffness_trapezoid"


class TestHiddenFreewheelCubic(_HiddenCase):
    """A cubic torque–twist law against the candidate's tangent law."""

    name = "freewheel_cubic"


class TestHiddenFreewheelTwoStage(_HiddenCase):
    """Two springs in stages (a knee at half the rated freewheel torque, a table law) against the candidate's tangent
    law. Found at seeds 7, 1 and 2 (2026-12-24), with the model-error guard's margin thin at seed 7 (Diebold–Mariano
    z 0.11 above its level; 4.41 and 1.27 at seeds 1 and 2): the same numbers with XLA single- and multi-threaded."""

    name = "freewheel_two_stage"


@CIRCULAR
class TestHiddenBearingCompliance(_HiddenCase):
    name = "bearing_compliance"


@CIRCULAR
class TestHiddenParameterError(_HiddenCase):
    name = "parameter_error"


@pytest.mark.slow
def test_two_hidden_effects_are_both_found(tmp_path):
    """Bearing compliance at mesh1 and motor torque ripple together (seed 11): both accepted, nothing else
    (passes: 244 s on this machine, 2026-12-15, beside a CI run)."""
    from torsion_jax.synthetic import make_campaign

    effects = [("bearing_compliance", "mesh1"), ("motor_torque_ripple", "motor")]
    truth = make_campaign(tmp_path / "two", effects, seed=11, duration_s=2.0)
    d = _diagnose_case(truth)
    got = {(f.cause, f.location) for f in d.search.accepted}
    assert got == set(effects), [f.as_json() for f in d.search.findings]
