"""Spectral toolbox: Welch vs scipy, peak interpolation, false alarms, designations, Table 7, STFT, order tracking."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal as ss

from torsion_jax import spectra as sp
from torsion_jax.errors import InputError
from torsion_jax.measurement import Channel, Measurement
from torsion_jax.model.orders import excitation_orders


@pytest.fixture(scope="module")
def noise():
    return np.random.default_rng(0).standard_normal((2, 6000))


# --- Welch and the STFT against scipy ---------------------------------------------------------------------------------


@pytest.mark.parametrize("nperseg, noverlap", [(1024, None), (1000, 300), (777, 0), (256, 255)])
@pytest.mark.parametrize("detrend", ["constant", "linear"])
def test_welch_equals_scipy(noise, nperseg, noverlap, detrend):
    x = noise + np.linspace(0, 3, noise.shape[1])  # a trend, so the detrend matters
    f, P = sp.welch(x, 2048.0, nperseg, noverlap, detrend=detrend)
    nov = nperseg // 2 if noverlap is None else noverlap
    f2, P2 = ss.welch(x, 2048.0, "hann", nperseg, nov, detrend=detrend, scaling="density")
    np.testing.assert_allclose(f, f2, rtol=0, atol=1e-12)
    assert np.max(np.abs(np.asarray(P) - P2)) <= 1e-10 * np.max(P2)


def test_welch_jit_and_grad(noise):
    x = jnp.asarray(noise[0])
    f, P = sp.welch(x, 1000.0, 512)
    Pj = jax.jit(lambda y: sp.welch(y, 1000.0, 512)[1])(x)
    np.testing.assert_allclose(np.asarray(Pj), np.asarray(P), rtol=1e-13)
    Pv = jax.vmap(lambda y: sp.welch(y, 1000.0, 512)[1])(jnp.asarray(noise))
    np.testing.assert_allclose(np.asarray(Pv[0]), np.asarray(P), rtol=1e-13)
    # P(a x) = a² P(x): d/da Σ P(a x) = 2 a Σ P(x), exactly
    g = jax.grad(lambda a: jnp.sum(sp.welch(a * x, 1000.0, 512)[1]))(1.5)
    assert float(g) == pytest.approx(2 * 1.5 * float(jnp.sum(P)), rel=1e-12)


def test_spectrogram_equals_scipy(noise):
    f, t, S = sp.spectrogram(noise[0], 4096.0, 256, 128)
    f2, t2, S2 = ss.spectrogram(noise[0], 4096.0, "hann", 256, 128, detrend="constant", mode="psd")
    np.testing.assert_allclose(t, t2, rtol=1e-14)
    assert S.shape == S2.shape
    assert np.max(np.abs(np.asarray(S) - S2)) <= 1e-10 * np.max(S2)


def test_default_nperseg():
    # 4 s at 20480 Hz: 2n/(8+1) = 18204 -> 16384 (9 segments with 50 % overlap), never scipy's 256
    assert sp.default_nperseg(20480.0, 4.0) == 16384
    assert sp.n_segments(81920, 16384) == 9
    assert sp.default_nperseg(20480.0, 4.0, df_target_hz=2.5) == 8192
    for fs, dur in [(20480.0, 0.25), (1000.0, 3.7), (51200.0, 10.0)]:
        N = sp.default_nperseg(fs, dur)
        n = int(round(fs * dur))
        assert sp.n_segments(n, N) >= 8 and sp.n_segments(n, 2 * N) < 8
    with pytest.raises(InputError, match=r"too short for a frequency resolution of 0.5 Hz; expected at least 14.4 s"):
        sp.default_nperseg(20480.0, 4.0, df_target_hz=0.5, where="rated.json")
    with pytest.raises(InputError, match="too short for a spectrum"):
        sp.default_nperseg(1000.0, 0.05)


@pytest.mark.parametrize("n", [64, 100, 4095, 4096, 81920, 1_000_003])
def test_resolution_segment_length(n):
    """The fit's rule: the finest power of two that still gives 7 segments at 50 % overlap."""
    N = sp.resolution_segment_length(n)
    assert N & (N - 1) == 0 and sp.n_segments(n, N) >= 7 and sp.n_segments(n, 2 * N) < 7


def test_resolution_segment_length_rejects_a_short_record():
    with pytest.raises(ValueError, match="record too short: 63 samples; expected at least 64"):
        sp.resolution_segment_length(63)


@pytest.mark.parametrize("fs, n, expected", [(20480.0, 81920, 8192), (20480.0, 20480, 4096), (1000.0, 10**6, 512)])
def test_averaging_segment_length(fs, n, expected):
    """The diagnosis's rule: a bin within [MIN_BIN_HZ, MAX_BIN_HZ], MIN_AVERAGES segments where the record allows
    (4 s at 20480 Hz: 2.5 Hz bins, 19 segments), else a bin of MAX_BIN_HZ with 7 or more (1 s: 9 segments), and no
    finer bin than MIN_BIN_HZ however long the record (1000 s at 1 kHz: 1.95 Hz, not 0.015 Hz)."""
    N = sp.averaging_segment_length(fs, n)
    assert N == expected
    assert sp.MIN_BIN_HZ <= fs / N <= sp.MAX_BIN_HZ
    assert sp.n_segments(n, N) >= (sp.MIN_AVERAGES if n >= 81920 else 7)


def test_campbell_and_order_segments():
    # 4 s at 4096 Hz: 512 samples give 63 slices, 1024 only 31 (< CAMPBELL_MIN_SLICES = 32)
    assert sp.campbell_segment_length(16384) == 512
    assert sp.n_segments(16384, 512) >= sp.CAMPBELL_MIN_SLICES > sp.n_segments(16384, 1024)
    assert sp.campbell_segment_length(100) == sp.MIN_NPERSEG
    # 100 revolutions: segments of 16 revolutions average 11.5, of 32 only 5.25 (< 8)
    assert sp.order_segment_revolutions(100.0) == 16 and sp.order_segment_revolutions(3.0) == 1


# --- peaks ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("delta", [0.0, 0.13, 0.25, 0.37, 0.5, -0.31])
def test_tone_found_to_a_tenth_of_a_bin(delta):
    fs, nper = 8192.0, 2048
    df = fs / nper
    f0 = (301 + delta) * df
    t = np.arange(8 * nper) / fs
    A = 0.7
    x = A * np.sin(2 * np.pi * f0 * t + 0.3) + 1e-4 * np.random.default_rng(3).standard_normal(t.size)
    f, P = sp.welch(x, fs, nper)
    pk = sp.find_peaks(f, np.asarray(P), min_prominence_db=20.0)
    assert len(pk) == 1
    assert abs(pk[0].frequency_hz - f0) < 0.1 * df
    # the level: a Hann-windowed tone of amplitude A peaks at (A²/2)·(Σw)²/(Σw² fs) at bin centre; the parabola
    # recovers that to within the residual scalloping of the dB parabola (< 0.5 dB for Hann)
    w = sp.get_window("hann", nper)
    top = 10 * np.log10(A**2 / 2 * w.sum() ** 2 / (np.sum(w * w) * fs))
    assert pk[0].level_db == pytest.approx(top, abs=0.5)


def test_parabolic_peak_exact_for_a_parabola():
    k = np.arange(9.0)
    L = -3.0 * (k - 4.3) ** 2 + 7.0
    off, lvl = sp.parabolic_peak(L, 4)
    assert off == pytest.approx(0.3, abs=1e-12) and lvl == pytest.approx(7.0, abs=1e-12)


def test_false_alarms_and_detection():
    """White noise rarely gives a peak above the estimator's false-alarm threshold; a tone 15 dB up always does."""
    fs, n, nper = 4096.0, 16384, 1024
    spurious = 0
    found = 0
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        x = rng.standard_normal(n)
        f, P = sp.welch(x, fs, nper)
        spurious += len(sp.pick_peaks(f, np.asarray(P), n, nper))
        # a tone whose PSD line stands 15 dB above the noise density: A²/2 /(ENBW·df) = 10^1.5 · 2/fs
        enbw_df = 1.5 * fs / nper
        A = math.sqrt(2 * 10**1.5 * (2 / fs) * enbw_df)
        t = np.arange(n) / fs
        y = x + A * np.sin(2 * np.pi * 1000.3 * t)
        f, P = sp.welch(y, fs, nper)
        pk = sp.pick_peaks(f, np.asarray(P), n, nper)
        found += any(abs(p.frequency_hz - 1000.3) < 0.5 * fs / nper for p in pk)
    # two passes at a 5 % false-alarm rate each: ~1 spurious peak expected in 10 records; P(> 4) < 0.2 %
    assert spurious <= 4
    assert found == 10


def test_false_alarm_threshold_grows_with_scatter():
    # fewer averaged segments = more scatter = a higher threshold (a property of the estimator, not of data)
    few = sp.false_alarm_prominence_db(8192, 2048, 1024, wlen_bins=33, smooth_bins=1)
    many = sp.false_alarm_prominence_db(65536, 2048, 1024, wlen_bins=33, smooth_bins=1)
    assert few > many > 0


# --- designations -----------------------------------------------------------------------------------------------------


def test_designate_orders_modes_sidebands(rdu1):
    rpm, df = 1680.0, 1.25
    fr = rpm / 60
    orders = {o.name: o.order * fr for o in excitation_orders(rdu1)}
    modes = np.asarray(__import__("torsion_jax").frequencies_hz(rdu1))
    assert sp.designate(orders["rotor order 1"], rdu1, rpm, df_hz=df) == "rotor order 1"
    assert sp.designate(orders["mesh1 x2"] + 1.0 * df, rdu1, rpm, df_hz=df) == "mesh1 x2"
    assert sp.designate(orders["EMAG order 24"] - 0.5, rdu1, rpm, df_hz=df) == "EMAG order 24"
    assert sp.designate(orders["chain x1"], rdu1, rpm, df_hz=df) == "chain x1"
    assert sp.designate(modes[2], rdu1, rpm, df_hz=df) == "mode 3"
    assert sp.designate(orders["mesh1 x1"] + modes[1], rdu1, rpm, df_hz=df) == "sideband mesh1 x1 + mode 2"
    assert sp.designate(orders["mesh1 x1"] + fr, rdu1, rpm, df_hz=df) == "sideband mesh1 x1 + rotor order 1"
    assert sp.designate(5000.0, rdu1, rpm, df_hz=df) == "unknown"
    # the tolerance scales with the bin: 4 Hz off mesh1 x1 is that line at 5 Hz bins, not at 1 Hz bins
    f = orders["mesh1 x1"] + 4.0
    assert sp.designate(f, rdu1, rpm, df_hz=5.0) == "mesh1 x1"
    assert sp.designate(f, rdu1, rpm, df_hz=1.0) != "mesh1 x1"
    # the modes passed in win over the model's
    assert sp.designate(1234.0, rdu1, rpm, modes_hz=[100.0, 1234.5], df_hz=df) == "mode 2"
    with pytest.raises(ValueError, match="df_hz"):
        sp.designate(100.0, rdu1, rpm)


def test_mode_tolerance_is_its_bandwidth(rdu1):
    rpm, df = 1680.0, 1.25
    lines = sp.model_lines(rdu1, rpm, df, modes_hz=[1000.0], damping_ratios=[0.02])
    # half-power half-width ζ f = 20 Hz plus 1.5 bins
    assert sp.designate_with(1000.0 + 21.0, lines) == "mode 1"
    assert sp.designate_with(1000.0 + 23.0, lines) == "unknown"


def test_table7_pairs_by_designation_then_frequency():
    meas = [
        dict(frequency_hz=28.0, level_db=-4.0, designation="rotor order 1"),
        dict(frequency_hz=640.5, level_db=-50.0, designation="unknown"),
        dict(frequency_hz=364.2, level_db=-30.0, designation="mesh1 x1"),
        dict(frequency_hz=4000.0, level_db=-90.0, designation="unknown"),
    ]
    sim = [
        dict(frequency_hz=27.9, level_db=-5.0, designation="rotor order 1"),
        dict(frequency_hz=363.9, level_db=-31.0, designation="mesh1 x1"),
        dict(frequency_hz=608.7, level_db=-48.0, designation="mode 2"),
        dict(frequency_hz=1452.2, level_db=-60.0, designation="mode 3"),
    ]
    rows = sp.table7(meas, sim)
    assert [r["designation"] for r in rows] == ["rotor order 1", "mesh1 x1", "mode 2"]
    r = rows[2]
    assert r["measured_hz"] == 640.5 and r["simulated_hz"] == 608.7 and r["paired_by"] == "frequency"
    assert r["deviation_pct"] == pytest.approx(100 * (608.7 - 640.5) / 640.5, rel=1e-12)
    assert rows[0]["deviation_pct"] == pytest.approx(100 * (27.9 - 28.0) / 28.0, rel=1e-12)
    m_only, s_only = sp.unpaired(meas, sim, rows)
    assert [p["frequency_hz"] for p in m_only] == [4000.0]
    assert [p["designation"] for p in s_only] == ["mode 3"]
    text = sp.format_table7(rows, "rated", m_only, s_only)
    assert "mode 2" in text and "-4.96" in text and "simulated only: mode 3 1452.2 Hz" in text


# --- order tracking and Campbell --------------------------------------------------------------------------------------


def _ramp_signal(k_order=13.0, fs=4096.0, dur=4.0, rpm0=600.0, rpm1=1800.0):
    t = np.arange(int(fs * dur)) / fs
    w = (rpm0 + (rpm1 - rpm0) * t / dur) * 2 * np.pi / 60
    theta = (rpm0 * t + 0.5 * (rpm1 - rpm0) * t**2 / dur) * 2 * np.pi / 60
    x = np.sin(k_order * theta) + 0.01 * np.random.default_rng(5).standard_normal(t.size)
    return t, w, x


def test_order_spectrum_of_a_ramp():
    k = 13.0
    t, w, x = _ramp_signal(k)
    o, P = sp.order_spectrum(x, 4096.0, w)
    P = np.asarray(P)
    pk = sp.find_peaks(o, P, min_prominence_db=20.0)
    best = max(pk, key=lambda p: p.level_db)
    do = o[1] - o[0]
    assert abs(best.frequency_hz - k) < 0.1 * do  # the order, to a tenth of an order bin, despite a 3x speed ramp
    # the power sits in the main lobe: within ±2 order bins of the line
    near = np.abs(o - k) <= 2 * do
    assert P[near].sum() / P.sum() > 0.95
    # in the time domain the same tone smears over 13·(600…1800)/60 = 130…390 Hz
    f, Pt = sp.welch(x, 4096.0, 2048)
    Pt = np.asarray(Pt)
    band = (f > 120) & (f < 400)
    assert Pt[band].sum() / Pt.sum() > 0.9 and Pt.max() / Pt[band].sum() < 0.05


def test_order_spectrum_rejects_standstill():
    with pytest.raises(InputError, match="expected a positive speed"):
        sp.order_spectrum(np.ones(1000), 1000.0, np.linspace(-1, 1, 1000))


def test_campbell_follows_the_order_line(rdu1):
    k = 13.0
    t, w, x = _ramp_signal(k)
    m = Measurement(
        name="ramp",
        unit_under_test="synthetic",
        arrangement="test_bench",
        run="ramp",
        motor_torque_Nm=1.0,
        rotor_speed_rpm=(600.0, 1800.0),
        sample_rate_hz=4096.0,
        channels=(
            Channel("rotor_speed", "rotor", "angular_velocity", "rad/s"),
            Channel("signal", "driveshaft", "angular_velocity", "rad/s"),
        ),
        data=np.column_stack([w, x]),
    )
    cb = sp.campbell(m, "signal", rdu1)
    df = cb.frequency_hz[1]
    ridge = cb.frequency_hz[np.argmax(cb.psd, axis=1)]
    np.testing.assert_allclose(ridge, k * cb.rotor_speed_rpm / 60.0, atol=1.0 * df)
    # slice speeds are the rotor-speed channel averaged over each slice: the linear ramp at the slice centres
    # (the mean over a slice's samples sits half a sample before scipy's slice centre time)
    np.testing.assert_allclose(cb.rotor_speed_rpm, 600.0 + 1200.0 * (cb.time_s - 0.5 / 4096.0) / 4.0, rtol=1e-9)
    assert ("mesh1 x1", 13.0) in cb.order_lines and len(cb.mode_lines) == 7


def test_designation_by_peak_kind(rdu1):
    """A narrow line at a mode is no resonance; a mode too damped to peak is no designation; sidebands of a
    heavily damped mode are not listed."""
    rpm, df = 1680.0, 1.25
    fm = [500.0, 2000.0, 3000.0]
    lines = sp.model_lines(rdu1, rpm, df, modes_hz=fm, damping_ratios=[0.02, 0.6, 0.2])
    assert sp.designate_with(500.0, lines, "broad") == "mode 1"
    assert sp.designate_with(500.0, lines, "tonal") == "unknown"
    assert sp.designate_with(364.0, lines, "tonal") == "mesh1 x1"
    assert sp.designate_with(364.0, lines, "broad") != "mesh1 x1"
    names = {ln.name for ln in lines}
    assert "mode 2" not in names  # ζ = 0.6: amplification 1/(2ζ√(1−ζ²)) = 1.04 < √2, no visible peak
    assert "mode 3" in names and not any("mode 3" in n and "sideband" in n for n in names)  # ζ = 0.2 > 0.1
    assert "sideband mesh1 x1 + mode 1" in names and not any("x2 + mode 1" in n for n in names)
    resonates = sp.designations._resonates
    assert resonates(0.3) and not resonates(0.5) and not resonates(0.75)
