"""The diagnosis on independent data: the seven calibration units of the reference bench (not made by this project).

Each unit (`tests/data/calibration/<unit>`: three steady runs, the first 2 s of each, cut from the 4 s bench records
by `studies/make_calibration_subset.py`, and its two 6 s run-ups whole) has a `LABEL.json` naming the causes a
correct diagnosis accepts: nothing for the golden sample `none`, one cause at its location for the others. The
expected answers come from the labels, never from the code under test. Every unit must get no false cause (a false
cause sends an engineer to change a good part); every unit must be diagnosed exactly, but for the known misses
(`KNOWN_MISSES`, none at present). The known misses are strict: a unit that starts to be found fails its xfail, so
the list stays true.

One class per unit (its diagnosis a class-scoped fixture), so that the test workers (`--dist loadscope`) share them
out.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.signal

import torsion_jax as tj
from torsion_jax.diagnose import diagnose, diagnosis_json

ROOT = Path(__file__).parent / "data" / "calibration"
# units the diagnosis misses on the first 2 s of each run (strict expected failures: a unit that starts to be found
# fails its xfail, so the list stays true). Empty since the load-proportional torque-ripple law and the backlash
# candidate's added rattle power (docs/diagnose.md): all seven units are diagnosed exactly.
KNOWN_MISSES: set[str] = set()
# the labels' sizes as the names of the estimates (docs/formats.md, "Estimates"): {unit: {name: (size, about)}}, from
# each LABEL.json's text (SIZES.json says how); `about` where the label says "about" (known to ±15 % only)
SIZES = json.loads((ROOT / "SIZES.json").read_text())["units"]


class _Unit:
    unit = ""
    # with the unit's two run-ups: beside the steady runs they are left out of the diagnosis and evaluated as its
    # held-out evidence (`--ramps auto`); without: the steady runs alone
    with_ramps = False
    runs: tuple[str, ...] = ()  # these records alone (their stems), if given

    @pytest.fixture(scope="class")
    def result(self):
        folder = ROOT / self.unit
        meas = [tj.read_measurement(p) for p in sorted(folder.glob("*.json")) if p.name != "LABEL.json"]
        if self.runs:
            meas = [m for m in meas if m.path.stem in self.runs]
        elif not self.with_ramps:
            meas = [m for m in meas if m.run == "steady"]
        d = diagnose(tj.load_design("rdu1"), meas)
        label = json.loads((folder / "LABEL.json").read_text())
        return meas, d, diagnosis_json(d), {tuple(e) for e in label["expected"]}

    def test_no_false_cause(self, result):
        _, _, obj, expected = result
        accepted = {(a["cause"], a["location"]) for a in obj["accepted"]}
        assert accepted <= expected, (self.unit, accepted - expected)

    def test_diagnosed_exactly(self, result, request):
        if self.unit in KNOWN_MISSES:
            request.applymarker(pytest.mark.xfail(strict=True, reason="known miss (docs/diagnose.md)"))
        _, _, obj, expected = result
        assert {(a["cause"], a["location"]) for a in obj["accepted"]} == expected

    def test_estimates_cover_the_label(self, result):
        """Every accepted cause carries estimates with standard errors, and those the label sizes lie within 3
        standard errors of it (or within 15 % where the label says "about"). The names are exactly the label's: a
        size reported that the label does not have (a ripple order the unit lacks) fails."""
        _, _, obj, _ = result
        for a in obj["accepted"]:
            assert a["estimates"], a
            for e in a["estimates"]:
                assert np.isfinite(e["value"]) and e["std_error"] is not None and e["std_error"] > 0, e
                lo, hi = e["interval_95"]
                assert lo < e["value"] < hi, e
        sizes = SIZES.get(self.unit, {})
        if sizes:
            (a,) = obj["accepted"]
            est = {e["name"]: e for e in a["estimates"]}
            assert set(est) == set(sizes), (set(est), set(sizes))
            for name, (truth, about) in sizes.items():
                e = est[name]
                allowed = max(3.0 * e["std_error"], 0.15 * truth if about else 0.0)
                assert abs(e["value"] - truth) <= allowed, (name, e, truth)

    def test_findings_carry_local_evidence(self, result):
        _, _, obj, _ = result
        for f in obj["findings"]:
            loc = f["local"]
            assert loc["bins"] >= 0 and np.isfinite(loc["z"]) and np.isfinite(loc["elsewhere_z"])
            if loc["bins"] == 0:
                assert loc["misfit_before_db"] == loc["misfit_after_db"] == 0.0


class TestGoldenSample(_Unit):
    unit = "none"

    def test_nothing_unexplained(self, result):
        _, _, obj, expected = result
        assert expected == set()
        assert obj["unexplained"] == [], obj["unexplained"]
        assert abs(obj["final_misfit_db"] - obj["baseline_misfit_db"]) < 1e-9

    def test_measurement_chain(self, result):
        """The drive-shaft sensor floor within 1 dB of SciPy's Welch level at 6–9 kHz (where the unit's response is
        > 20 dB below it), the rotor floor under the rotor's response, the motor-noise edge near the design's 5 kHz."""
        meas, _, obj, _ = result
        chain = obj["measurement_chain"]
        assert set(chain) == {m.name for m in meas}
        for m in meas:
            f, P = scipy.signal.welch(m.channel("driveshaft_speed"), fs=m.sample_rate_hz, window="hann", nperseg=8192)
            level = 10 * np.log10(np.mean(P[(f > 6000) & (f < 9000)]))
            assert abs(chain[m.name]["driveshaft_speed"]["noise_floor_db"] - level) < 1.0
            f, P = scipy.signal.welch(m.channel("rotor_speed"), fs=m.sample_rate_hz, window="hann", nperseg=8192)
            top = 10 * np.log10(np.mean(P[(f > 8500) & (f < 9200)]))
            assert chain[m.name]["rotor_speed"]["noise_floor_db"] < top - 3.0
            assert chain[m.name]["driveshaft_speed"]["resolved"] is True  # it dominates 6–9 kHz
            rot = chain[m.name]["rotor_speed"]
            if not rot["resolved"]:  # under the response: an upper bound, never a number like 1e-67
                assert rot["upper_bound"] is True and rot["noise_floor"] >= rot["fitted_floor"] * (1 - 1e-12)
            assert rot["noise_floor_db"] > -200.0
        ex = obj["excitation_nuisance"]
        assert 0.9 < ex["noise_level_factor"] < 1.1 and 4500 < ex["noise_corner_hz"] < 5500


class TestGoldenSampleFromItsRunUp(_Unit):
    """The golden sample from its high-load run-up alone (300 → 3000 rpm in 6 s at 4 N m, cut into 7 segments of
    0.8 s): nothing accepted, nothing false — a run-up's swept lines, resonance crossings and sensor floors are
    modelled, not mistaken for causes."""

    unit = "none"
    runs = ("runup_high_load",)

    def test_the_segments(self, result):
        _, d, obj, _ = result
        assert len(obj["runs"]) == 7 and all(r["ramp_segment"]["ramp"] == "runup_high_load" for r in obj["runs"])
        assert obj["accepted"] == [] and obj["held_out"] is None


class TestRotorShaft(_Unit):
    unit = "parameter_error-rotorshaft"
    with_ramps = True

    def test_the_stiffness_found(self, result):
        """The label: the rotor shaft at 0.80× the design stiffness; the accepted factor within 5 % of it."""
        _, _, obj, _ = result
        (a,) = obj["accepted"]
        assert abs(a["parameters"]["ratio"] - 0.80) < 0.04, a["parameters"]

    def test_diagnosis_outputs_follow_the_contract(self, result, tmp_path):
        """diagnosis.json (docs/formats.md), report.md with its tables and overlay PNGs, and the plain-words summary,
        from this unit's diagnosis."""
        import json as _json

        from torsion_jax.diagnose import summary_text
        from torsion_jax.report.diagnose import write_report

        from torsion_jax.schemas import validate

        _, d, obj, _ = result
        assert obj["schema"] == "torsion-jax/diagnosis/1"
        validate(obj, "diagnosis-1")
        assert obj["final_misfit_db"] < obj["baseline_misfit_db"]
        assert obj["discrepancies"] and {"measurement", "channel", "kind", "designation"} <= set(obj["discrepancies"][0])
        gains = [f["gain_db"] for f in obj["findings"]]
        assert gains == sorted(gains, reverse=True)
        assert all({"cause", "location", "gain_db", "parameters", "evidence", "local"} <= set(f) for f in obj["findings"])
        # the stages' wall times in the order they ran, which account for the whole diagnosis (to the few
        # milliseconds between stages)
        t = obj["timing_s"]
        keys = list(t)
        assert keys[0] == "set-up" and keys[1] in ("baseline", "first search: baseline"), keys
        assert keys[-2:] == ["discrepancies", "total"], keys
        assert keys.index("forms at the final model") < keys.index("held-out ramps") < keys.index("discrepancies")
        assert abs(sum(v for k, v in t.items() if k != "total") - t["total"]) < 0.02 * t["total"] + 0.5, t
        _json.dumps(obj)  # serialisable
        write_report(d, obj, tmp_path)
        text = (tmp_path / "report.md").read_text()
        for heading in ("Accepted causes", "Table 7"):
            assert heading in text
        assert len(list(tmp_path.glob("*.png"))) >= len(d.infos)
        assert "rotorshaft" in summary_text(d) or "rotor shaft" in summary_text(d)
        # the estimate, with its standard error and interval, in the summary and the report
        assert "ratio 0.7" in summary_text(d) and "±" in summary_text(d) and "95 % interval" in summary_text(d)
        assert "Estimates (± standard error, 95 % interval): ratio 0.7" in text
        # the run-ups held out: their Campbell diagrams (measured | design | final) and order cuts in the report
        assert "## Held-out run-ups" in text
        assert "held out: runup_high_load, runup_low_load (14 segments, not fitted): misfit" in summary_text(d)
        for ramp in ("runup_high_load", "runup_low_load"):
            for name in (f"held_out_campbell_{ramp}_rotor_speed.png", f"held_out_order_cuts_{ramp}.png"):
                assert (tmp_path / name).stat().st_size > 10_000 and f"]({name})" in text

    def test_the_run_ups_held_out_are_explained_better(self, result):
        """The stiffness found on the steady runs also explains the two run-ups the diagnosis left out (14
        segments it never fitted): the final model's misfit on them is lower than the design's."""
        _, _, obj, _ = result
        ho = obj["held_out"]
        assert len(ho["runs"]) == 14 and {r["ramp_segment"]["ramp"] for r in ho["runs"]} == {
            "runup_high_load", "runup_low_load"}
        assert ho["final_misfit_db"] < ho["design_misfit_db"], ho


class TestBearingMesh1(_Unit):
    unit = "bearing_compliance-mesh1"


def _decision(obj) -> tuple[set, dict]:
    """(the accepted causes, {(cause, location, estimate name): value}) of a diagnosis.json object."""
    accepted = {(a["cause"], a["location"]) for a in obj["accepted"]}
    return accepted, {(a["cause"], a["location"], e["name"]): e["value"] for a in obj["accepted"] for e in a["estimates"]}


def _same_decision(a, b, rel=0.01):
    (acc_a, est_a), (acc_b, est_b) = a, b
    assert acc_a == acc_b, (acc_a, acc_b)
    assert set(est_a) == set(est_b), (set(est_a), set(est_b))
    for k, v in est_a.items():
        assert abs(est_b[k] - v) <= rel * abs(v), (k, v, est_b[k])


class TestFreewheel(_Unit):
    """The unit of the weakest calibration effect (the freewheel law), also the reproducibility check of issue 32:
    the decision and the estimates must not move with rounding."""

    unit = "freewheel_nonlinear_stiffness"

    def test_reproducible_from_starts_perturbed_by_1e_9(self, result):
        """Diagnosed again with the measurement chain's start perturbed by 1e-9: the same accepted causes, the
        estimates within 1 %."""
        meas, _, obj, _ = result
        again = diagnosis_json(diagnose(tj.load_design("rdu1"), meas, start_jitter=1e-9))
        _same_decision(_decision(obj), _decision(again))

    def test_reproducible_with_the_other_xla_threading(self, result, tmp_path):
        """Diagnosed by the command line in a process whose XLA runs the other way (multi-threaded where this
        worker is single-threaded, and the reverse): the same accepted causes, the estimates within 1 %."""
        import os
        import subprocess
        import sys

        _, _, obj, _ = result
        env = dict(os.environ)
        flags = env.get("XLA_FLAGS", "")
        single = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
        env["XLA_FLAGS"] = flags.replace(single, "").strip() if "multi_thread_eigen=false" in flags else (
            f"{flags} {single}".strip())
        out = tmp_path / "o"
        proc = subprocess.run([sys.executable, "-m", "torsion_jax.cli", "diagnose", "--design", "rdu1",
                               str(ROOT / self.unit), "--out", str(out), "--quiet"], env=env, capture_output=True,
                              text=True, timeout=900)
        assert proc.returncode == 0, proc.stderr[-2000:]
        other = json.loads((out / "diagnosis.json").read_text())
        _same_decision(_decision(obj), _decision(other))


class TestBacklashMesh1(_Unit):
    unit = "gear_backlash-mesh1"

    def test_the_clearance_found(self, result):
        """The label: a half clearance of about 30 µm; the accepted one (refined on its likelihood profile from the
        candidate's grid, 2–200 µm in steps of √10) within one grid step of it."""
        _, _, obj, _ = result
        (a,) = obj["accepted"]
        assert 30e-6 / 10**0.5 <= a["parameters"]["half_clearance_m"] <= 30e-6 * 10**0.5, a["parameters"]


class TestMeshStiffnessMesh2(_Unit):
    unit = "mesh_stiffness_variation-mesh2"


class TestMotorTorqueRipple(_Unit):
    unit = "motor_torque_ripple"
    with_ramps = True

    def test_the_run_ups_held_out_are_explained_better(self, result):
        """The ripple found on the steady runs also explains the two run-ups left out (its orders sweep through
        them): the final model's misfit on their 14 segments is lower than the design's."""
        _, d, obj, _ = result
        ho = obj["held_out"]
        assert len(ho["runs"]) == 14 and ho["final_misfit_db"] < ho["design_misfit_db"], ho
        # order 24 on the rotor speed over the high-load run-up (4 N m; the ripple is proportional to the torque):
        # the design model lacks it, the final model has it segment by segment
        from torsion_jax.diagnosis import likelihood as lk
        from torsion_jax.report.runup import order_cut, ramp_groups

        h = d.held_out
        P_des, P_fin = lk.psd_all(h.z_design, h.problem), lk.psd_all(h.z_final, h.problem)
        cuts = []
        for i in ramp_groups(h.infos)["runup_high_load"]:
            sp = h.infos[i].spectra
            args = (24.0, sp.rotor_speed_rpm, sp.rotor_accel, sp.span_s, sp.df_hz)
            f = np.asarray(sp.freqs_hz)
            cuts.append([10 * np.log10(order_cut(f, np.asarray(P), *args)[0]) for P in (sp.psd, P_des[i], P_fin[i])])
        meas, des, fin = np.asarray(cuts).T
        assert np.mean(meas - des) > 3.0 and np.max(np.abs(fin - meas)) < 1.5, np.asarray(cuts).round(2)

    def test_the_ripple_found(self, result):
        """The label: ripple at EMAG orders 24 and 48 of about 1.2 % and 0.5 % of the mean torque. The accepted law is
        the load-proportional one, and its two largest lines are those orders, each within a factor 2 of the label."""
        _, _, obj, _ = result
        (a,) = obj["accepted"]
        p = a["parameters"]
        assert p["law"] == "proportional_to_torque", p
        amp = dict(zip(p["orders"], p["amplitude_rel"]))
        assert sorted(amp, key=amp.get)[-2:] in ([24.0, 48.0], [48.0, 24.0]), amp
        assert 0.006 <= amp[24.0] <= 0.024 and 0.0025 <= amp[48.0] <= 0.01, amp

    def test_the_smallest_true_cause_is_clear_of_the_size_threshold(self, result):
        """The ripple is the smallest true cause of the calibration units by the size test (`search.MIN_SIZE_DB2`:
        the held-out squared misfit removed per series; 248 dB² measured against 100): its acceptance must not sit
        at that threshold (the former 0.05 dB RMS rule had it 22 % above)."""
        from torsion_jax.diagnosis.search import MIN_SIZE_DB2

        _, _, obj, _ = result
        (a,) = obj["accepted"]
        assert a["size_db2_per_series"] >= 2 * MIN_SIZE_DB2, a["size_db2_per_series"]


# --- the same units as another lab's recorder gives them (issue: any bench) ------------------------------------------
RERECORD_HZ = 10240.0


class _Rerecorded(_Unit):
    """The unit re-recorded as another lab would: each steady run resampled to `RERECORD_HZ` through a polyphase
    anti-alias filter (`Measurement.resampled`), written as CSV and read back, then diagnosed with the defaults.
    Half the rate, a band to 4.6 kHz, another file format: the same labels must come out, with no false cause and
    the labelled sizes covered (the base class's tests)."""

    @pytest.fixture(scope="class")
    def result(self, tmp_path_factory):
        folder = ROOT / self.unit
        out = tmp_path_factory.mktemp(f"rerecorded-{self.unit}")
        meas = []
        for p in sorted(folder.glob("*.json")):
            if p.name == "LABEL.json" or p.stem.startswith("runup"):
                continue
            m = tj.read_measurement(p).resampled(RERECORD_HZ)
            meas.append(tj.read_measurement(tj.write_measurement(m, out / p.name, data_format="csv")))
        assert all(m.sample_rate_hz == RERECORD_HZ and m.path.with_suffix(".csv").exists() for m in meas)
        d = diagnose(tj.load_design("rdu1"), meas)
        label = json.loads((folder / "LABEL.json").read_text())
        return meas, d, diagnosis_json(d), {tuple(e) for e in label["expected"]}


for _unit in sorted(p.name for p in ROOT.iterdir() if (p / "LABEL.json").exists()):
    _name = "TestRerecorded_" + "".join(w.capitalize() for w in _unit.replace("-", "_").split("_"))
    globals()[_name] = type(_name, (_Rerecorded,), {"unit": _unit})
del _unit, _name
