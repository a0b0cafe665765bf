"""The fit on independent data: units of the reference bench (not made by this project), with the measurement chain.

Data: `tests/data/calibration/{none,parameter_error-rotorshaft}`, the first 2 s of each 4 s run of two labelled
reference units (three steady runs: 4, 1, 0.03 N m at 1680 rpm), cut by `studies/make_calibration_subset.py`. The
expected answers come from each unit's LABEL.json (the golden sample built to drawing; a rotor shaft measured at 0.80×
the design stiffness on the part) and, for the sensor floor, from SciPy's Welch estimate of the raw record.

Statistics (not tuned): a stiffness is "unmoved" when it lies within 3 standard errors of the design (the
family-wise false-alarm probability for 7 stiffnesses is 2 %) and within 3 %; the misfit of a right model is the
Welch noise of the records, (10/ln 10)·√ψ₁(K_eff) = 1.53 dB for 9 segments (`expected_misfit_db`): the fit must reach
it within 10 %.
"""

import contextlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.signal

import torsion_jax as tj
from torsion_jax import freqresp as fr
from torsion_jax.cli import main
from torsion_jax.fit import FitOptions, fit

DATA = Path(__file__).parent / "data" / "calibration"
STIFFNESSES = [
    "stiffness.rotorshaft", "stiffness.mesh1", "stiffness.intermediate_shaft", "stiffness.mesh2",
    "stiffness.freewheel", "stiffness.driveshaft", "stiffness.chain",
]


def _campaign(unit):
    meas = [tj.read_measurement(p) for p in sorted((DATA / unit).glob("*.json")) if p.name != "LABEL.json"]
    return [m for m in meas if m.run == "steady"]  # the units' steady runs


@pytest.fixture(scope="module")
def fits(rdu1):
    """Both units fitted like `torsion-jax fit` does by default (all stiffnesses and dampings, measurement chain)."""
    opts = FitOptions(progress=False)
    return {unit: fit(rdu1, _campaign(unit), None, opts) for unit in ("none", "parameter_error-rotorshaft")}


def _row(res, name):
    return next(r for r in res.table() if r["name"] == name)


def test_golden_sample_no_stiffness_moves(fits):
    res = fits["none"]
    assert json.loads((DATA / "none" / "LABEL.json").read_text())["expected"] == []
    for name in STIFFNESSES:
        r = _row(res, name)
        if not r["identifiable"]:
            continue
        z = math.log(r["ratio"]) / r["rel_std_error"]
        assert abs(z) < 3.0 and abs(r["ratio"] - 1.0) < 0.03, (name, r["ratio"], z)


def test_golden_sample_misfit_is_welch_noise(fits):
    res = fits["none"]
    assert res.expected_misfit_db == pytest.approx(1.53, abs=0.01)  # K = 9 segments of 8192 samples
    assert res.misfit_after_db <= 1.10 * res.expected_misfit_db
    assert res.misfit_before_db <= 1.15 * res.expected_misfit_db  # the design itself is right for this unit


def test_rotorshaft_unit(fits):
    res = fits["parameter_error-rotorshaft"]
    label = json.loads((DATA / "parameter_error-rotorshaft" / "LABEL.json").read_text())
    assert label["expected"] == [["parameter_error", "stiffness.rotorshaft"]] and "0.80" in label["modification"]
    rs = _row(res, "stiffness.rotorshaft")
    assert rs["identifiable"] and rs["ratio"] == pytest.approx(0.80, rel=0.03)
    for name in STIFFNESSES[1:]:
        r = _row(res, name)
        if r["identifiable"]:
            assert abs(r["ratio"] - 1.0) < 0.05, (name, r["ratio"])
    assert res.misfit_after_db < res.misfit_before_db


def test_golden_sample_floor_matches_measured_floor(fits):
    """The fitted drive-shaft floor against the level SciPy's Welch estimate shows at 6–9 kHz, where the design model
    of the unit lies more than 20 dB below it (its last drive-shaft mode is at 2.5 kHz)."""
    res = fits["none"]
    chain = res.measurement_chain()
    for meas in _campaign("none"):
        x = meas.channel("driveshaft_speed")
        f, P = scipy.signal.welch(x, fs=meas.sample_rate_hz, window="hann", nperseg=8192)
        k = (f > 6000) & (f < 9000)
        measured_db = 10 * np.log10(np.mean(P[k]))
        entry = chain[meas.name]["driveshaft_speed"]
        assert entry["resolved"]
        assert abs(entry["noise_floor_db"] - measured_db) < 1.0, (meas.name, entry["noise_floor_db"], measured_db)
        plan = fr.make_plan(f[k], f[1] - f[0])  # the unit's model there, with the fitted excitation edge, no floor
        S = np.asarray(fr.psd_from_plan(res.model, meas.motor_torque_Nm, meas.rotor_speed_rpm, plan, ("driveshaft",),
                                        noise=res.chain[0]))[:, 0]
        assert 10 * np.log10(np.max(S)) < measured_db - 20.0


def test_fit_json_reports_measurement_chain(fits):
    js = fits["none"].to_json()
    assert set(js["measurement_chain"]) == {"rated", "part_load", "light_load"}
    for chans in js["measurement_chain"].values():
        assert set(chans) == {"rotor_speed", "driveshaft_speed"}
        assert all(v["noise_floor"] > 0 for v in chans.values())
    ex = js["excitation_nuisance"]
    assert 0.5 < ex["noise_level_factor"] < 2.0 and 3000 < ex["noise_corner_hz"] < 8000


def test_campaigns_of_one_structure_share_programs(rdu1, fits):
    """The two units' campaigns have one structure (design, channels, record settings, bands), so the second fit ran
    on the first one's compiled programs. The shared Jacobian program must see the second campaign's numbers: its
    residuals equal those of a program that holds that campaign's numbers as constants (compiled here)."""
    import jax
    import jax.numpy as jnp

    from torsion_jax import fit as F

    a, b = fits["none"], fits["parameter_error-rotorshaft"]
    opts = FitOptions(progress=False)
    obj_a, obj_b = (F.Objective(rdu1, res.names, res.runs, F._theta0(rdu1, res.names), opts) for res in (a, b))
    assert obj_a.structure == obj_b.structure
    x = jnp.asarray(obj_b.join(np.log(b.fitted), b.chain))
    rj = F._jacobian_program(obj_b)
    with count_traces() as traces:
        r_shared = np.asarray(rj(x)[0])
    assert traces == [], traces  # the fits' program, nothing traced or compiled again
    r_own = np.asarray(jax.jit(obj_b._residuals)(x))
    assert np.max(np.abs(r_shared - r_own)) < 1e-9
    assert np.max(np.abs(r_shared - np.asarray(F._jacobian_program(obj_a)(x)[0]))) > 1e-3  # the numbers differ


@contextlib.contextmanager
def count_traces():
    """The JAX programs traced (or compiled) inside the block, from JAX's public monitoring events: a program found in
    the cache of compiled programs makes none."""
    import jax.monitoring

    events: list = []
    active = [True]

    def listener(event, duration, **kwargs):
        if active[0] and event in ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/backend_compile_duration"):
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield events
    finally:
        active[0] = False


def _copy_run(src_dir, dst, name="rated"):
    import shutil

    for ext in (".json", ".uff"):
        shutil.copy(src_dir / f"{name}{ext}", dst / f"{name}{ext}")
    return dst / f"{name}.json"


def test_floor_covering_the_band_is_input_error(tmp_path, capsys):
    """A channel that is all sensor noise (white noise around the right mean speed): one sentence naming the run and
    the channel, exit 2, nothing written."""
    m = tj.read_measurement(DATA / "none" / "rated.json")
    rng = np.random.default_rng(0)
    data = m.data.copy()
    data[:, 1] = data[:, 1].mean() + 0.05 * rng.standard_normal(data.shape[0])
    import dataclasses

    bad = dataclasses.replace(m, data=data, path=None)
    side = tj.write_measurement(bad, tmp_path / "rated.json", "csv")
    before = side.read_text()
    out = tmp_path / "out"
    rc = main(["fit", "--design", "rdu1", str(side), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "'rated'" in err and "driveshaft_speed" in err and "floor" in err
    assert not out.exists() and side.read_text() == before


def test_run_too_short_for_welch_is_input_error(tmp_path, capsys):
    m = tj.read_measurement(DATA / "none" / "rated.json")
    import dataclasses

    short = dataclasses.replace(m, data=m.data[:40].copy(), path=None)
    side = tj.write_measurement(short, tmp_path / "rated.json", "csv")
    out = tmp_path / "out"
    rc = main(["fit", "--design", "rdu1", str(side), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "'rated'" in err and "samples" in err
    assert not out.exists()
