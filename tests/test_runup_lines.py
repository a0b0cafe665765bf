"""The swept order lines of a run-up segment against signals made in closed form (not by the package's simulator):
a linear chirp's windowed autocorrelation, and the Welch estimate of a chirped tone whose amplitude changes across
the segment (a resonance crossing), against `freqresp.windowed_line_psd_uniform` at each Welch segment's speed, with
its chirp."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from torsion_jax.freqresp.lines import (
    chirp_autocorrelation,
    hann_autocorrelation,
    line_lags,
    windowed_line_psd,
    windowed_line_psd_uniform,
)
from torsion_jax.freqresp.psd import sweep_offsets
from torsion_jax.spectra import welch_numpy


def test_chirp_autocorrelation_closed_form():
    T, m = 0.05, 128
    tau = np.asarray(line_lags(T, m))
    c = np.asarray(chirp_autocorrelation(np.array([0.0, 400.0, -900.0]), tau, T))
    # no chirp: the Hann window's own autocorrelation (sampled window, 256 m points)
    assert np.max(np.abs(c[0] - hann_autocorrelation(m))) < 1e-6
    # a chirp: the windowed product of exp(iπβ(t − T/2)²) summed directly (4096 samples of the segment)
    n = 4096
    t = (np.arange(n) + 0.5) / n * T
    w = np.sin(np.pi * t / T) ** 2
    for row, beta in ((1, 400.0), (2, -900.0)):
        x = np.exp(1j * math.pi * beta * (t - T / 2) ** 2)
        for j in (5, 17, 40, 64, 101):
            s = j * n // m
            r = np.sum(w[s:] * w[: n - s] * x[s:] * np.conj(x[: n - s])) / np.sum(w * w)
            assert abs(r.imag) < 1e-9
            assert c[row, j] == pytest.approx(r.real, abs=2e-4)


@pytest.mark.parametrize("order, accel_hz_s", [(13.0, 7.5), (48.0, 7.5), (26.0, -4.0)])
def test_swept_line_matches_welch_of_a_chirp(order, accel_hz_s):
    """A tone at o × the rotor frequency f_r(t) = f_c + a t, its amplitude rising across the segment as a resonance
    crossing would (a Gaussian bump), recorded for (K + 1)/2 Hann lengths and Welch-averaged (linear detrend): the
    model's lines at the speed of each Welch segment, each with its chirp, give the same spectrum — level and shape."""
    fs, L, K = 20480.0, 2048, 15
    n = (K + 1) * L // 2
    t = np.arange(n) / fs
    tc = t - t.mean()
    f_c = 1000.0 / 60.0 * 1.0  # rotor 1000 rpm
    f_line = order * (f_c + accel_hz_s * tc)
    phase = 2 * np.pi * np.cumsum(f_line) / fs
    amp = 1.0 + 2.0 * np.exp(-0.5 * (tc / 0.15) ** 2)  # a crossing in the middle of the segment
    x = amp * np.cos(phase)
    f, P = welch_numpy(x, fs, L, detrend="linear")
    n_sweep = K
    span = K * (L // 2) / fs
    tp = np.asarray(sweep_offsets(span, K))
    f0 = order * (f_c + accel_hz_s * tp)
    a_p = 1.0 + 2.0 * np.exp(-0.5 * (tp / 0.15) ** 2)
    power = (0.5 * a_p**2 / n_sweep)[:, None]
    Dth = jnp.zeros(129)
    # one order, its lines at each Welch segment's speed (`repeat`: their lag weights computed once)
    S = np.asarray(windowed_line_psd_uniform(f[0], f.size, jnp.asarray(f0), jnp.asarray([order]), Dth, L / fs,
                                             jnp.asarray(power), chirp_hz_s=jnp.asarray([order * accel_hz_s]),
                                             repeat=n_sweep))[:, 0]
    df = fs / L
    lo, hi = f0.min() - 30 * df, f0.max() + 30 * df
    sel = (f > lo) & (f < hi)
    # the line's power within ±30 bins of the sweep: within 2 %
    assert S[sel].sum() * df == pytest.approx(P[sel].sum() * df, rel=0.02)
    # bin by bin where the line carries power (above 1 % of its peak): within 1 dB
    strong = sel & (P > 0.01 * P.max())
    assert strong.sum() >= 5
    assert np.max(np.abs(10 * np.log10(S[strong] / P[strong]))) < 1.0
    # a steady line's model (no chirp) at the segment's mean speed does not
    S0 = np.asarray(windowed_line_psd_uniform(f[0], f.size, jnp.asarray([order * f_c]), jnp.asarray([order]), Dth,
                                              L / fs, jnp.asarray([[0.5 * np.mean(amp**2)]])))[:, 0]
    assert np.max(np.abs(10 * np.log10(np.maximum(S0[strong], 1e-30) / P[strong]))) > 3.0


@pytest.mark.parametrize("chirp", [None, 2500.0])
def test_negative_frequency_images_folded_on_a_welch_grid(chirp):
    """On a Welch grid (the band's first bin a multiple of 1/T) the lines' negative-frequency images, folded from
    their own windows, equal the images evaluated about −f₀ as lines of their own — for lines low enough that the
    image reaches the band (f₀ below m/2 bins), a line at the band's first bin and one at DC, steady and chirped."""
    T, m = 0.1, 128
    f = np.arange(3, 400) / T  # from 30 Hz: images of lines under 610 Hz reach it
    f0 = jnp.asarray([0.0, 30.0, 41.7, 133.3, 355.0, 611.0, 1200.0])
    order = jnp.asarray([1.0, 2.0, 3.0, 6.0, 12.0, 24.0, 48.0])
    Dth = 1e-4 * jnp.linspace(0.0, 1.0, m + 1) ** 2
    power = jnp.stack([jnp.arange(1.0, 8.0), jnp.arange(7.0, 0.0, -1.0)], axis=1)
    ch = None if chirp is None else chirp * order / 48.0
    args = (f[0], f.size, f0, order, Dth, T, power, ch)
    folded = np.asarray(windowed_line_psd_uniform(*args))
    apart = np.asarray(windowed_line_psd_uniform(*args, welch_grid=False))
    np.testing.assert_allclose(folded, apart, rtol=1e-10, atol=1e-14 * np.abs(apart).max())
    # and the general path (`windowed_line_psd`: each line's bins found by search, both images about ±f₀)
    lines = np.asarray(windowed_line_psd(jnp.asarray(f), *args[2:]))
    np.testing.assert_allclose(folded, lines, rtol=1e-9, atol=1e-14 * np.abs(lines).max())


def test_a_grid_off_the_welch_bins_is_refused_for_the_folded_images():
    """`welch_psd_model` folds the images only on a Welch grid: bins offset from k/T are refused in one sentence."""
    import torsion_jax as tj
    from torsion_jax.freqresp import welch_psd_model

    f = jnp.asarray(np.arange(20, 40) * 2.5 + 0.7)
    with pytest.raises(ValueError, match="not a multiple of 1/segment_s"):
        welch_psd_model(tj.load_design("rdu1"), 1.0, 150.0, f, dofs=("rotor",), quantities=("angular_velocity",),
                        segment_s=0.4, record_s=2.0)


def test_runup_segments_and_their_report_figures(tmp_path):
    """A ramp of the independent bench cut into segments (measured speed and rate), the model at each Welch segment
    (its spectrogram), and the report's Campbell diagrams and order cuts drawn from them."""
    import dataclasses
    from pathlib import Path

    import torsion_jax as tj
    from torsion_jax.diagnosis import core
    from torsion_jax.diagnosis import likelihood as lk
    from torsion_jax.report.runup import cause_orders, model_slices, write_runup_figures

    src = Path(__file__).parent / "data" / "calibration" / "none" / "runup_high_load.json"
    if not src.exists():
        pytest.skip("calibration run-up not bundled with the tests")
    m = tj.read_measurement(src)
    n = 2 * 16384 + 100  # two segments of 0.8 s
    a, b = m.rotor_speed_rpm
    m = dataclasses.replace(m, data=m.data[:n].copy(), rotor_speed_rpm=(a, a + (b - a) * n / m.n_samples))
    model = tj.load_design("rdu1")
    prob, infos, skipped = core.build_problem(model, [m])
    assert [i.name for i in infos] == ["runup_high_load@0.00s", "runup_high_load@0.80s"] and not skipped
    seg = infos[1].spectra
    # the speed track taken from the record: 450 rpm/s nominal, the segment's mean between its ends' nominal speeds
    assert seg.rotor_accel * 30 / math.pi == pytest.approx(450.0, rel=0.02)
    assert 300 + 450 * 0.8 < seg.rotor_speed_rpm < 300 + 450 * 1.6
    assert seg.slice_psd.shape == (15, seg.psd.shape[0], 2) and seg.n_avg == 15
    from torsion_jax.diagnosis import parameters as dp

    th = dp.replace(lk.template(len(prob.ctx.emag), prob.ctx.floor_shape), log_floor=prob.log_floor0)
    sl = model_slices(th, prob, 1)
    assert sl.shape == seg.slice_psd.shape and np.all(np.isfinite(sl)) and np.all(sl > 0)
    # the Welch average of the slices is the segment's model, up to the wander of its lines (each slice: one Hann
    # segment's record length)
    S = np.asarray(lk.psd_all(th, prob)[1])
    assert np.median(np.abs(10 * np.log10(sl.mean(axis=0) / S))) < 0.5
    names, text = write_runup_figures(infos, model, tmp_path, [], (prob, th), (prob, th))
    assert names == ["campbell_runup_high_load_rotor_speed.png", "campbell_runup_high_load_driveshaft_speed.png",
                     "order_cuts_runup_high_load.png"]
    assert all((tmp_path / x).stat().st_size > 10_000 for x in names) and "2 segments" in text[0]
    assert [o for _, o in cause_orders([{"cause": "motor_torque_ripple", "location": "motor"}], model)] == [
        4.0, 8.0, 24.0, 48.0]
