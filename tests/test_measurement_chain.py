"""The measurement chain's floor family (white, encoder, both) against references the code did not make: the
differencing transfer against SciPy's `freqz` of the difference filter, the encoder floor against Welch's PSD of
differenced white angle noise drawn by NumPy, the form chosen on records made by NumPy with the physical laws of each
sensor (quantised, jittered angles differenced; white noise), and the sidecar keys that declare a chain."""

import json
import math

import numpy as np
import pytest
import scipy.signal

import torsion_jax as tj
from torsion_jax import measurement_chain as mc
from torsion_jax.errors import InputError

FS = 25600.0


def test_the_differencing_transfers_are_scipy_s():
    f = np.linspace(10.0, 0.49 * FS, 400)
    _, h = scipy.signal.freqz([1.0, -1.0], [1.0], worN=f, fs=FS)  # θ[n] − θ[n−1]
    np.testing.assert_allclose(mc.differencing_noise(f, FS), np.abs(h) ** 2, rtol=1e-12)
    # against the angular velocity: (θ[n] − θ[n−1]) f_s / (i 2π f) of a sinusoid
    np.testing.assert_allclose(mc.differencing_gain(f, FS), np.abs(h * FS / (2j * np.pi * f)) ** 2, rtol=1e-12)
    b, a = scipy.signal.butter(8, 2 * np.pi * 4000.0, analog=True)  # the declared low-pass: an analog Butterworth
    _, hb = scipy.signal.freqs(b, a, worN=2 * np.pi * f)
    np.testing.assert_allclose(mc.lowpass_gain(f, 8, 4000.0), np.abs(hb) ** 2, rtol=1e-9, atol=1e-300)
    sos = scipy.signal.butter(8, 4000.0, fs=FS, output="sos")  # the digital one, at the record's rate
    _, hd = scipy.signal.sosfreqz(sos, worN=f, fs=FS)
    np.testing.assert_allclose(mc.lowpass_gain(f, 8, 4000.0, "digital", FS), np.abs(hd) ** 2, rtol=1e-7,
                               atol=1e-14)


def test_the_encoder_floor_is_the_welch_psd_of_differenced_white_angle_noise():
    rng = np.random.default_rng(3)
    sigma = 2e-7  # rad
    theta = sigma * rng.standard_normal(2**18 + 1)
    w = np.diff(theta) * FS
    f, P = scipy.signal.welch(w, fs=FS, nperseg=1024)
    s_theta = 2.0 * sigma**2 / FS  # one-sided PSD of the white angle error
    expect = FS**2 * s_theta * mc.differencing_noise(f, FS)
    sel = (f > 500) & (f < 0.45 * FS)
    assert np.median(P[sel] / expect[sel]) == pytest.approx(1.0, abs=0.03)
    # and the JSON turns a fitted level back into that angle noise
    cc = mc.ChannelChain(form="encoder")
    top = float(f[sel][-1])
    e = mc.chain_entry(cc, FS, top, float(expect[sel][-1]))
    assert e["angle_noise_rms_rad"] == pytest.approx(sigma, rel=1e-9)


def _parts(sensor: str, seed: int, n_runs: int = 2):
    """Band spectra of records made with NumPy alone: a response falling as f⁻⁴ above 300 Hz (a two-pole roll-off
    of white noise, `scipy.signal.lfilter`), seen through a vibrometer (white noise added to the speed) or an
    encoder (the angle quantised to 2^26 counts per revolution with 1 ns of timing jitter at 200 rad/s, the speed
    its difference; a quantisation step far above the jitter is not white: at a constant speed its error repeats);
    the unit's model PSD handed to the chooser is the response's exact one."""
    rng = np.random.default_rng(seed)
    n, L = 2**16, 1024
    b, a = scipy.signal.butter(2, 300.0, fs=FS)
    parts = []
    for _ in range(n_runs):
        x = scipy.signal.lfilter(b, a, rng.standard_normal(n + 1)) * 0.05  # speed fluctuation [rad/s]
        f, S_unit = scipy.signal.freqz(b, a, worN=L // 2 + 1, fs=FS)
        S_unit = np.abs(S_unit) ** 2 * 0.05**2 * 2.0 / FS
        if sensor == "vibrometer":
            speed = x[1:] + math.sqrt(1e-10 * FS / 2.0) * rng.standard_normal(n)
        else:
            theta = 200.0 * np.arange(n + 1) / FS + np.cumsum(x) / FS
            theta = theta + 200.0 * 1e-9 * rng.standard_normal(n + 1)
            q = 2 * math.pi / 2**26
            speed = np.diff(np.round(theta / q) * q) * FS  # (the response's own differencing is exact here)
        fw, P = scipy.signal.welch(speed - speed.mean(), fs=FS, nperseg=L)
        band = (fw > 50.0) & (fw < 0.45 * FS)
        parts.append((fw[band], np.asarray(S_unit)[band], P[band], 60.0, 1.3))
    return parts


def _choose(parts, declared=None):
    """`choose_floor_forms` on the one-channel runs `parts` (the response as the broadband part, no lines, an
    excitation edge far above the band)."""
    return mc.choose_floor_forms(
        [p[1][:, None] for p in parts], [0.0 * p[1][:, None] for p in parts], [p[0] for p in parts],
        [p[2][:, None] for p in parts], [p[3] for p in parts], [p[4] for p in parts], [FS] * len(parts),
        [("w",)] * len(parts), [("angular_velocity",)] * len(parts), 1e5,
        None if declared is None else {"w": (declared, None)})["w"]


@pytest.mark.parametrize("sensor,form", [("vibrometer", "white"), ("encoder", "encoder")])
def test_the_floor_form_is_found_on_records_of_either_sensor(sensor, form):
    for seed in (1, 2):
        cc = _choose(_parts(sensor, seed))
        assert cc.form == form, (seed, cc.evidence)
        # far from the threshold against the other sensor's forms (white+encoder nests encoder: without a white
        # part it scores the encoder's held-out likelihood and one more penalty, so it sits near that penalty)
        rival = ("encoder", "white+encoder") if form == "white" else ("white", mc.TRANSFER_ONLY)
        assert min(cc.evidence[k] for k in rival) > 4 * mc.FORM_PENALTY_NATS, cc.evidence


def test_a_declared_sensor_restricts_the_family_and_a_contradiction_is_reported():
    cc = _choose(_parts("encoder", 1), declared="encoder")
    assert cc.form == "encoder" and not cc.contradicted
    cc = _choose(_parts("encoder", 1), declared="vibrometer")
    assert cc.form == "white" and cc.contradicted
    assert cc.describe()["declared_contradicted"] is True


def _sidecar(tmp_path, extra_channel=None, extra=None):
    t = np.arange(512) / 5120.0
    m = tj.Measurement.from_arrays({"w": 1680.0 + np.sin(2 * np.pi * 50 * t)}, {"w": "rotor:rpm"},
                                   sample_rate_hz=5120.0, motor_torque_Nm=2.0, rotor_speed_rpm=1680.0, design="rdu1")
    p = tj.write_measurement(m, tmp_path / "run.json")
    obj = json.loads(p.read_text())
    if extra_channel is not None:
        obj["channels"][0]["sensor_model"] = extra_channel
    if extra is not None:
        obj["anti_alias_filter"] = extra
    p.write_text(json.dumps(obj))
    return p


def test_the_sidecar_declares_the_sensor_and_the_filter(tmp_path):
    p = _sidecar(tmp_path, {"type": "encoder", "counts_per_rev": 4096}, {"order": 8, "corner_hz": 2000,
                                                                       "kind": "digital"})
    m = tj.read_measurement(p)
    assert m.channels[0].sensor_model == {"type": "encoder", "counts_per_rev": 4096.0}
    assert m.anti_alias_filter == {"order": 8.0, "corner_hz": 2000.0, "kind": "digital"}
    q = tj.write_measurement(m, tmp_path / "again.json")  # written back as read
    m2 = tj.read_measurement(q)
    assert m2.channels[0].sensor_model == m.channels[0].sensor_model and m2.anti_alias_filter == m.anti_alias_filter
    from torsion_jax.schemas import validate

    validate(json.loads(q.read_text()), "drive-unit-measurement-1")


@pytest.mark.parametrize("channel,extra,words", [
    ({"type": "laser"}, None, "channels[0].sensor_model.type"),
    ({"type": "encoder", "lines": 3}, None, "unknown key 'channels[0].sensor_model.lines'"),
    (None, {"order": 8, "corner_hz": 3000}, "below Nyquist (2560 Hz)"),
    (None, {"order": -1, "corner_hz": 1000}, "anti_alias_filter.order"),
    (None, {"order": 4, "corner_hz": 1000, "kind": "elliptic"}, "anti_alias_filter.kind"),
])
def test_a_bad_declaration_is_one_sentence(tmp_path, channel, extra, words):
    p = _sidecar(tmp_path, channel, extra)
    with pytest.raises(InputError) as e:
        tj.read_measurement(p)
    assert words in str(e.value) and str(p) in str(e.value)
