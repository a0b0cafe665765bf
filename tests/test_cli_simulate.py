"""`torsion-jax simulate`: a run written as drive-unit-measurement/1 that reads back; bad input → exit 2, no output."""

import json
import math

import numpy as np
import pytest

import torsion_jax as tj
from torsion_jax.cli import main
from torsion_jax.measurement import read_measurement

RPM = 2 * math.pi / 60


@pytest.fixture(scope="module")
def csv_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "run.json"
    rc = main(
        [
            "simulate",
            "rdu1",
            "--torque",
            "4",
            "--rpm",
            "1680",
            "--duration",
            "0.25",
            "--seed",
            "3",
            "--sample-rate",
            "10240",
            "--out",
            str(out),
        ]
    )
    return rc, out


def test_simulate_writes_a_measurement_that_reads_back(csv_run, capsys):
    rc, out = csv_run
    assert rc == 0
    side = json.loads(out.read_text())
    assert side["format"] == "drive-unit-measurement/1" and side["run"] == "steady"
    assert side["operating_point"] == {"motor_torque_Nm": 4.0, "rotor_speed_rpm": 1680.0}
    assert side["data"]["format"] == "csv" and (out.parent / side["data"]["file"]).exists()
    meas = read_measurement(out)
    assert meas.sample_rate_hz == 10240.0 and meas.n_samples == 2560
    assert meas.channel_names == ("rotor_speed", "driveshaft_speed")
    assert meas.design is not None and meas.design.name == "design.toml"
    # the mean speeds hold the operating point through both gear stages
    np.testing.assert_allclose(meas.channel("rotor_speed").mean(), 1680 * RPM, rtol=2e-3)
    s2 = float(tj.model.drive_unit.rigid_mode(tj.load_design("rdu1"))[5])
    np.testing.assert_allclose(meas.channel("driveshaft_speed").mean(), s2 * 1680 * RPM, rtol=2e-3)
    assert meas.channel("rotor_speed").std() > 0.01  # it vibrates


def test_same_seed_same_run_other_seed_other_run(csv_run, tmp_path):
    rc, out = csv_run
    a = read_measurement(out).data
    again = tmp_path / "again.json"
    assert (
        main(
            [
                "simulate",
                "rdu1",
                "--torque",
                "4",
                "--rpm",
                "1680",
                "--duration",
                "0.25",
                "--seed",
                "3",
                "--sample-rate",
                "10240",
                "--out",
                str(again),
            ]
        )
        == 0
    )
    np.testing.assert_array_equal(read_measurement(again).data, a)
    other = tmp_path / "other.json"
    assert (
        main(
            [
                "simulate",
                "rdu1",
                "--torque",
                "4",
                "--rpm",
                "1680",
                "--duration",
                "0.25",
                "--seed",
                "4",
                "--sample-rate",
                "10240",
                "--out",
                str(other),
            ]
        )
        == 0
    )
    assert np.max(np.abs(read_measurement(other).data - a)) > 1e-3


def test_uff58_ramp_run(tmp_path, capsys):
    out = tmp_path / "ramp.json"
    rc = main(
        [
            "simulate",
            "rdu1",
            "--torque",
            "3",
            "--rpm",
            "1200:1500",
            "--duration",
            "0.25",
            "--sample-rate",
            "10240",
            "--format",
            "uff58",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    assert "ramp 1200 -> 1500 rpm" in capsys.readouterr().out
    meas = read_measurement(out)
    assert meas.run == "ramp" and tuple(meas.rotor_speed_rpm) == (1200.0, 1500.0)
    assert json.loads(out.read_text())["data"]["format"] == "uff58"
    w = meas.channel("rotor_speed") / RPM
    assert abs(w[-512:].mean() - 1470.0) < 15.0 and abs(w[:512].mean() - 1230.0) < 15.0


BAD = [
    (["--torque", "-1"], "--torque"),
    (["--torque", "nan"], "--torque"),
    (["--rpm", "abc"], "--rpm"),
    (["--rpm", "0"], "--rpm"),
    (["--rpm", "1500:1500"], "--rpm"),
    (["--rpm", "1:2:3"], "--rpm"),
    (["--duration", "0"], "--duration"),
    (["--sample-rate", "-5"], "--sample-rate"),
    (["--seed", "-1"], "--seed"),
]


@pytest.mark.parametrize("change,word", BAD)
def test_bad_options_exit_2_without_output(tmp_path, capsys, change, word):
    args = {"--torque": "4", "--rpm": "1680", "--duration": "0.25", "--out": str(tmp_path / "r.json")}
    for k, v in zip(change[::2], change[1::2], strict=True):
        args[k] = v
    argv = ["simulate", "rdu1"] + [x for kv in args.items() for x in kv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert word in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_bad_design_and_out_exit_2(tmp_path, capsys):
    assert (
        main(
            [
                "simulate",
                str(tmp_path / "none.toml"),
                "--torque",
                "4",
                "--rpm",
                "1680",
                "--duration",
                "0.1",
                "--out",
                str(tmp_path / "r.json"),
            ]
        )
        == 2
    )
    assert "none.toml" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    text = tj.bundled_path("rdu1").read_text() + "\n[backlash]\nmesh1 = -2e-5\n"
    bad.write_text(text)
    assert (
        main(
            [
                "simulate",
                str(bad),
                "--torque",
                "4",
                "--rpm",
                "1680",
                "--duration",
                "0.1",
                "--out",
                str(tmp_path / "r.json"),
            ]
        )
        == 2
    )
    assert "backlash.mesh1" in capsys.readouterr().err
    assert bad.read_text() == text  # input never modified
    assert (
        main(
            [
                "simulate",
                "rdu1",
                "--torque",
                "4",
                "--rpm",
                "1680",
                "--duration",
                "0.1",
                "--out",
                str(tmp_path / "r.csv"),
            ]
        )
        == 2
    )
    assert ".json" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]
