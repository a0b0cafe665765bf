"""`torsion-jax import` and `Measurement.from_arrays`: bench exports (CSV in any dialect, multi-dataset UFF58) become
measurements that read back to the same numbers; every bad export is one sentence, exit 2, nothing written."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import warnings

import numpy as np
import pytest

import torsion_jax as tj
from torsion_jax.cli import main
from torsion_jax.errors import InputError
from torsion_jax.measurement import Measurement, read_measurement

RPM = 2 * math.pi / 60
FS = 2048.0
N = 1024
S2 = 0.04027034638130103  # rdu1 driveshaft speed per rotor speed: (5.2/26.8)(5.5/26.5)


def _signals(n=N, fs=FS):
    t = np.arange(n) / fs
    rotor_rpm = 1680.0 + 8.0 * np.sin(2 * np.pi * 28.0 * t) + 0.5 * np.cos(2 * np.pi * 311.0 * t)
    shaft_rpm = S2 * 1680.0 + 0.3 * np.sin(2 * np.pi * 93.0 * t + 0.4)
    torque = 4.0 + 0.05 * np.sin(2 * np.pi * 5.0 * t)
    return t, rotor_rpm, shaft_rpm, torque


def _bench_csv(path, *, delim=";", decimal=",", time=True, preamble=True, tweak=None):
    t, w1, w6, tq = _signals()
    rows = []
    for i in range(N):
        cells = ([f"{t[i]:.6f}"] if time else []) + [f"{w1[i]:.4f}", f"{w6[i]:.5f}", f"{tq[i]:.3f}"]
        rows.append(cells)
    if tweak:
        tweak(rows)
    head = (["Time [s]"] if time else []) + ["Motor speed [rpm]", "Output shaft speed [rpm]", "Torque [Nm]"]
    lines = (["Bench export 2.1", "Operator: test", ""] if preamble else []) + [delim.join(head)]
    lines += [delim.join(c.replace(".", decimal) for c in r) for r in rows]
    path.write_text("\n".join(lines) + "\n", encoding="cp1252")
    return path


def _run(argv):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(argv)
    return rc, err.getvalue()


MAP = ["--channel", "Motor speed [rpm]=rotor:rpm", "--channel", "Output shaft speed [rpm]=driveshaft:rpm"]


def _import(src, out, *extra, mapping=MAP):
    return _run(["import", str(src), *mapping, "--torque", "4", "--rpm", "1680", "--design", "rdu1",
                 "--out", str(out), *extra])


# --- what works -------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("delim, decimal", [(";", ","), ("\t", ","), (",", "."), ("|", ".")])
def test_csv_export_in_rpm_round_trips_in_si(tmp_path, delim, decimal):
    src = _bench_csv(tmp_path / "bench.csv", delim=delim, decimal=decimal)
    before = src.read_bytes()
    rc, err = _import(src, tmp_path / "runs" / "rated.json")
    assert rc == 0, err
    assert src.read_bytes() == before  # the export is not modified
    m = read_measurement(tmp_path / "runs" / "rated.json")
    _, w1, w6, _ = _signals()
    assert m.sample_rate_hz == FS and m.n_samples == N and m.channel_names == ("rotor_speed", "driveshaft_speed")
    # the file holds 4 and 5 decimals of rpm; the conversion is the exact factor 2π/60
    np.testing.assert_allclose(m.channel("rotor_speed"), np.round(w1, 4) * RPM, rtol=1e-13)
    np.testing.assert_allclose(m.channel("driveshaft_speed"), np.round(w6, 5) * RPM, rtol=1e-12)
    side = json.loads((tmp_path / "runs" / "rated.json").read_text())
    assert side["design"] == "rdu1" and side["operating_point"] == {"motor_torque_Nm": 4.0, "rotor_speed_rpm": 1680.0}


def test_csv_without_time_column_needs_a_sample_rate(tmp_path):
    src = _bench_csv(tmp_path / "bench.txt", delim=",", decimal=".", time=False, preamble=False)
    rc, err = _import(src, tmp_path / "a.json")
    assert rc == 2 and "no time column" in err and "--sample-rate" in err and not (tmp_path / "a.json").exists()
    rc, err = _import(src, tmp_path / "a.json", "--sample-rate", "2048")
    assert rc == 0, err
    assert read_measurement(tmp_path / "a.json").sample_rate_hz == 2048.0


def test_columns_by_number_and_unit_conversions(tmp_path):
    src = _bench_csv(tmp_path / "bench.csv")
    rc, err = _import(src, tmp_path / "b.json", mapping=["--channel", "2=rotor:rpm", "--channel", "#3=driveshaft:rpm"])
    assert rc == 0, err
    a = read_measurement(tmp_path / "b.json").data
    rc, _ = _import(src, tmp_path / "c.json")
    np.testing.assert_array_equal(a, read_measurement(tmp_path / "c.json").data)


def _uff(path, datasets):
    import pyuff

    with warnings.catch_warnings(), contextlib.redirect_stdout(open(os.devnull, "w")):
        warnings.simplefilter("ignore")
        pyuff.UFF(str(path)).write_sets(datasets, mode="add")
    return path


def _ds58(name, y, fs=FS, node=1):
    import pyuff

    return pyuff.prepare_58(binary=0, id1=name, func_type=1, rsp_node=node, rsp_dir=0, ref_node=0, ref_dir=0,
                            abscissa_spacing=1, abscissa_spec_data_type=17, ordinate_spec_data_type=0,
                            orddenom_spec_data_type=0, z_axis_spec_data_type=0,
                            data=np.asarray(y, dtype=float), x=np.arange(len(y)) / fs)


def _multi_uff(path):
    import pyuff

    _, w1, w6, tq = _signals()
    return _uff(path, [
        pyuff.prepare_151(model_name="bench", description="RDU-1 rated", db_app="bench", date_db_created="01-Jan-26",
                          time_db_created="00:00:00", version_db1=1, version_db2=1, file_type=0,
                          date_db_saved="01-Jan-26", time_db_saved="00:00:00", program="bench",
                          date_db_written="01-Jan-26", time_db_written="00:00:00"),
        _ds58("Motor speed", w1, node=1),
        _ds58("Motor torque", tq, node=2),
        _ds58("Output speed", w6 * RPM, node=3),  # this one in rad/s
        _ds58("Housing acceleration", 0.1 * np.sin(np.arange(N)), node=4),
    ])


def test_multi_dataset_uff_by_id1_and_index(tmp_path):
    src = _multi_uff(tmp_path / "bench.uff")
    out = tmp_path / "u.json"
    rc, err = _import(src, out, "--format", "uff58",
                      mapping=["--channel", "Motor speed=rotor:rpm", "--channel", "4=driveshaft:rad/s"])
    assert rc == 0, err
    m = read_measurement(out)
    _, w1, w6, _ = _signals()
    assert m.sample_rate_hz == FS and json.loads(out.read_text())["data"]["format"] == "uff58"
    np.testing.assert_allclose(m.channel("rotor_speed"), w1 * RPM, rtol=1e-10)  # ASCII UFF: 12+ digits
    np.testing.assert_allclose(m.channel("driveshaft_speed"), w6 * RPM, rtol=1e-10)


def test_from_arrays_matches_the_importer(tmp_path):
    src = _bench_csv(tmp_path / "bench.csv", delim=",", decimal=".")
    _import(src, tmp_path / "c.json")
    _, w1, w6, tq = _signals()
    m = Measurement.from_arrays(
        {"motor": np.round(w1, 4), "shaft": np.round(w6, 5), "torque": tq},
        {"motor": "rotor:rpm", "shaft": "driveshaft:rpm"},
        sample_rate_hz=FS, motor_torque_Nm=4.0, rotor_speed_rpm=1680.0, design="rdu1",
    )
    np.testing.assert_allclose(m.data, read_measurement(tmp_path / "c.json").data, rtol=1e-15)
    p = tj.write_measurement(m, tmp_path / "arr.json")
    np.testing.assert_array_equal(read_measurement(p).data, m.data)
    with pytest.raises(InputError, match="unit 'rev/min'; expected one of: rpm, rad/s, deg/s, rad, deg"):
        Measurement.from_arrays({"motor": w1}, {"motor": "rotor:rev/min"}, sample_rate_hz=FS, motor_torque_Nm=4.0,
                                rotor_speed_rpm=1680.0)
    with pytest.raises(InputError, match="likely rpm declared as rad/s"):
        Measurement.from_arrays({"motor": w1}, {"motor": "rotor:rad/s"}, sample_rate_hz=FS, motor_torque_Nm=4.0,
                                rotor_speed_rpm=1680.0)


# --- bad exports: one sentence, exit 2, nothing written ---------------------------------------------------------------


def _refused(tmp_path, src, pattern, *extra, mapping=MAP):
    out = tmp_path / "out" / "run.json"
    before = src.read_bytes()
    rc, err = _import(src, out, *extra, mapping=mapping)
    assert rc == 2, err
    line = err.strip()
    assert "\n" not in line and "Traceback" not in line
    assert re.search(pattern, line), line
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    assert src.read_bytes() == before
    return line


def test_unknown_unit(tmp_path):
    src = _bench_csv(tmp_path / "bench.csv")
    _refused(tmp_path, src, r"unit 'U/min'; expected one of: rpm, rad/s",
             mapping=["--channel", "Motor speed [rpm]=rotor:U/min"])


def test_unknown_dof(tmp_path):
    src = _bench_csv(tmp_path / "bench.csv")
    _refused(tmp_path, src, r"DOF 'motor'; expected one of: rotor, pinion1",
             mapping=["--channel", "Motor speed [rpm]=motor:rpm"])


def test_unmapped_required_rotor_channel(tmp_path):
    src = _bench_csv(tmp_path / "bench.csv")
    _refused(tmp_path, src, r"no channel is mapped to the rotor.*expected one COLUMN=rotor:UNIT",
             mapping=["--channel", "Output shaft speed [rpm]=driveshaft:rpm"])


def test_missing_column(tmp_path):
    src = _bench_csv(tmp_path / "bench.csv")
    _refused(tmp_path, src, r"has no column 'Motor rpm'; expected one of: 'Time \[s\]', 'Motor speed \[rpm\]'",
             mapping=["--channel", "Motor rpm=rotor:rpm"])


def test_non_numeric_column(tmp_path):
    def bad(rows):
        rows[100][1] = "n/a"

    src = _bench_csv(tmp_path / "bench.csv", delim=",", decimal=".", tweak=bad)
    _refused(tmp_path, src, r"line 105, column 'Motor speed \[rpm\]' holds 'n/a'; expected a number")


def test_non_uniform_time_base(tmp_path):
    def drop(rows):
        del rows[500]  # a missing sample

    src = _bench_csv(tmp_path / "bench.csv", tweak=drop)
    _refused(tmp_path, src, r"time column 'Time \[s\]' is non-uniform at sample \d+ .*expected evenly spaced")


def test_non_increasing_time(tmp_path):
    def swap(rows):
        rows[10][0], rows[11][0] = rows[11][0], rows[10][0]

    src = _bench_csv(tmp_path / "bench.csv", tweak=swap)
    _refused(tmp_path, src, r"is not increasing at sample 11")


def test_sample_rate_disagrees_with_time_column(tmp_path):
    src = _bench_csv(tmp_path / "bench.csv")
    _refused(tmp_path, src, r"sample rate of 2048 Hz; expected --sample-rate 2000 Hz", "--sample-rate", "2000")


def test_uff_dataset_not_type_58(tmp_path):
    src = _multi_uff(tmp_path / "bench.uff")
    _refused(tmp_path, src, r"dataset 1 \('?.*'?\) is of type 151; expected dataset 58",
             mapping=["--channel", "1=rotor:rpm"])


def test_uff_unknown_id1(tmp_path):
    src = _multi_uff(tmp_path / "bench.uff")
    _refused(tmp_path, src, r"no dataset with id1 'Rotor'; expected one of: .*'Motor speed'",
             mapping=["--channel", "Rotor=rotor:rpm"])


def test_rpm_declared_as_rad_s(tmp_path):
    src = _bench_csv(tmp_path / "bench.csv")
    line = _refused(tmp_path, src, r"channel 'rotor_speed' has a mean speed of 1680.*likely rpm declared as rad/s",
                    mapping=["--channel", "Motor speed [rpm]=rotor:rad/s"])
    assert "expected 175.9" in line


def test_driveshaft_in_rpm_declared_as_deg_s(tmp_path):
    src = _bench_csv(tmp_path / "bench.csv")
    _refused(tmp_path, src, r"driveshaft_speed.*speed ratio 24\.83.*found -83\.3%: likely rpm declared as deg/s",
             mapping=["--channel", "Motor speed [rpm]=rotor:rpm",
                      "--channel", "Output shaft speed [rpm]=driveshaft:deg/s"])


def test_out_must_not_overwrite_the_export(tmp_path):
    src = _bench_csv(tmp_path / "bench.csv", delim=",", decimal=".")
    rc, err = _import(src, tmp_path / "bench.json")
    assert rc == 2 and "would overwrite the export" in err


# --- CLI flags --------------------------------------------------------------------------------------------------------


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"torsion-jax {tj.__version__}"


def test_every_command_help_has_an_example(capsys):
    from torsion_jax.cli import EXAMPLES, build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert set(sub.choices) == set(EXAMPLES)
    for name in sub.choices:
        with pytest.raises(SystemExit):
            main([name, "--help"])
        out = capsys.readouterr().out
        assert "example:\n  torsion-jax " + name in out, name
    with pytest.raises(SystemExit):
        main(["import", "--help"])
    assert "(default: csv)" in capsys.readouterr().out


def test_bad_design_is_refused_before_anything_is_written(tmp_path):
    src = _bench_csv(tmp_path / "bench.csv")
    bad = tmp_path / "design.toml"
    bad.write_text((tj.bundled_path("rdu1")).read_text().replace("chain = 1.0e6", "chain = -1.0e6"))
    rc, err = _run(["import", str(src), *MAP, "--torque", "4", "--rpm", "1680", "--design", str(bad),
                    "--out", str(tmp_path / "o" / "r.json")])
    assert rc == 2 and "stiffness.chain" in err and str(bad) in err and not (tmp_path / "o").exists()


def test_cut_off_last_row_is_named(tmp_path):
    src = _bench_csv(tmp_path / "bench.csv", delim=",", decimal=".", preamble=False)
    text = src.read_text(encoding="cp1252").rstrip("\n")
    src.write_text(text[: text.rfind(",")] + "\n", encoding="cp1252")  # the last row loses its last field
    line = _refused(tmp_path, src, rf"line {N + 1} \(the last\) .* has 3 fields where the {N - 1} data rows above "
                                   r"have 4: the file looks cut off")
    assert "no block of data rows" not in line


def test_malformed_row_near_the_end_is_named(tmp_path):
    def short(rows):
        rows[N - 10] = rows[N - 10][:2]

    src = _bench_csv(tmp_path / "bench.csv", delim=",", decimal=".", preamble=False, tweak=short)
    _refused(tmp_path, src, rf"line {N - 10 + 2} .* is not a row of 4 numbers like the data rows around it")


def test_time_s_column_is_the_time_base(tmp_path):
    """`time_s` (what `torsion-jax simulate` writes) is recognised as the time column, as 'Time [s]' is."""
    t, w1, w6, _ = _signals()
    src = tmp_path / "sim.csv"
    src.write_text("time_s,rotor_speed,driveshaft_speed\n"
                   + "\n".join(f"{a:.9f},{b:.6f},{c:.6f}" for a, b, c in zip(t, w1, w6, strict=True)) + "\n")
    rc, err = _import(src, tmp_path / "o" / "r.json",
                      mapping=["--channel", "rotor_speed=rotor:rpm", "--channel", "driveshaft_speed=driveshaft:rpm"])
    assert rc == 0, err
    assert read_measurement(tmp_path / "o" / "r.json").sample_rate_hz == FS


@pytest.mark.parametrize("command", ["spectrum", "diagnose", "fit", "ladder"])
def test_out_that_is_a_file_exits_2_before_any_work(tmp_path, command):
    """`--out` that is an existing file, or lies under one, is refused before any work (no FileExistsError after it)."""
    blocker = tmp_path / "taken"
    blocker.write_text("not a folder")
    meas = str(tj.bundled_path("rdu1/campaign/rated.json"))
    head = [command, "rdu1", meas] if command == "ladder" else [command, meas]
    for out, why in ((blocker, "is an existing file"), (blocker / "sub", "lies under")):
        rc, err = _run([*head, "--out", str(out)])
        assert rc == 2 and why in err and "Error" not in err, err
        assert err.count("\n") == 1
    assert blocker.read_text() == "not a folder"


def test_sidecar_out_that_is_a_folder_exits_2(tmp_path):
    rc, err = _run(["simulate", "rdu1", "--torque", "4", "--rpm", "1680", "--duration", "0.1", "--out", str(tmp_path)])
    assert rc == 2 and "is an existing folder" in err


def test_help_shows_every_default_and_loads_no_jax():
    """`--help` states the defaults (0 included) and imports neither JAX nor the library (a fresh interpreter)."""
    import subprocess
    import sys

    code = ("import sys; from torsion_jax.cli import main\n"
            "try:\n    main(['sweep', '--help'])\nexcept SystemExit:\n    pass\n"
            "print('JAX' if 'jax' in sys.modules else 'NOJAX')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().endswith("NOJAX"), out
    assert "seed of the sampling (default: 0)" in out and "(default: lhs)" in out


def test_a_sample_rate_that_puts_the_orders_off_the_design_is_named(tmp_path):
    """The RDU-1 rated run (independent bench, EMAG lines at orders 24 and 48) exported without a time column: at
    the recorder's 20480 Hz it imports; at --sample-rate 12800 its lines sit at orders 15 and 30, none the design's,
    and the message names the rate that puts them on orders 24 and 48."""
    m = read_measurement(tj.bundled_path("rdu1/campaign/rated.json"))
    rpm_per = 60 / (2 * math.pi)
    src = tmp_path / "export.csv"
    src.write_text("Motor [rpm];Shaft [rpm]\n" + "\n".join(
        f"{a * rpm_per:.5f};{b * rpm_per:.6f}" for a, b in m.data[:, :2]) + "\n")
    mapping = ["--channel", "Motor [rpm]=rotor:rpm", "--channel", "Shaft [rpm]=driveshaft:rpm"]
    line = _refused(tmp_path, src, r"--sample-rate 12800 Hz puts the rotor channel's strongest lines at orders .*"
                                   r"at 20480 Hz they are orders .*23\.9", "--sample-rate", "12800", mapping=mapping)
    assert "is it 20480 Hz?" in line
    rc, err = _import(src, tmp_path / "ok" / "rated.json", "--sample-rate", "20480", mapping=mapping)
    assert rc == 0, err


def test_the_order_check_passes_every_bundled_steady_run_at_its_rate():
    """No false alarm: every steady run of the bundled campaign at its own rate (the check names a rate only where
    another one puts every strong line on the design's orders)."""
    from torsion_jax.measurement.validate import check_rate_against_orders
    from torsion_jax.model.orders import excitation_orders

    orders = [o.order for o in excitation_orders(tj.load_design("rdu1"))]
    for p in sorted(tj.bundled_path("rdu1/campaign").glob("*.json")):
        m = read_measurement(p)
        if m.run == "steady":
            check_rate_against_orders(m.data, m.channels, m.rotor_speed_rpm, m.sample_rate_hz, orders, where=p.name)


def test_messages_print_plain_numbers():
    from torsion_jax.cli import plain_numbers

    assert plain_numbers("holds np.float64(nan); expected np.int64(3) or np.float32(1.5)") == (
        "holds nan; expected 3 or 1.5")
    assert plain_numbers("no numpy here (1.5)") == "no numpy here (1.5)"


def test_resampled_keeps_the_band_and_the_mean():
    """`Measurement.resampled`: a recorder at half the rate keeps the mean speed and a 672 Hz line (EMAG order 24 at
    1680 rpm) to 0.05 dB, halves the sample count, and is refused for a rate that is not positive."""
    n, fs = 20480, 20480.0
    t = np.arange(n) / fs
    w = 175.9 + 0.3 * np.sin(2 * np.pi * 672.0 * t + 0.1) + 1e-4 * np.random.default_rng(0).standard_normal(n)
    m = Measurement.from_arrays({"w": w * 60 / (2 * np.pi)}, {"w": "rotor:rpm"}, sample_rate_hz=fs,
                                motor_torque_Nm=4.0, rotor_speed_rpm=1680.0)
    r = m.resampled(10240.0, seconds=0.5)
    assert r.sample_rate_hz == 10240.0 and r.n_samples == 5120
    x = r.data[:, 0]
    assert abs(x.mean() - 175.9) < 1e-3
    amp = 2 * abs(np.fft.rfft(x - x.mean())[int(672 * 0.5)]) / x.size
    assert abs(20 * np.log10(amp / 0.3)) < 0.05
    with pytest.raises(InputError):
        m.resampled(0.0)


# --- what the lab knows of its chain -----------------------------------------------------------------------------------


def test_sensor_model_and_anti_alias_filter_are_written_and_read_back(tmp_path):
    """`--sensor-model` (per DOF) and `--anti-alias-filter` land in the sidecar as docs/formats.md §1 describes and
    read back through the sidecar reader's own checks."""
    src = _bench_csv(tmp_path / "bench.csv")
    rc, err = _import(src, tmp_path / "r.json", "--sensor-model", "rotor=encoder:counts_per_rev=2048",
                      "--sensor-model", "driveshaft=vibrometer", "--anti-alias-filter", "4:800:digital")
    assert rc == 0, err
    side = json.loads((tmp_path / "r.json").read_text())
    assert [c.get("sensor_model") for c in side["channels"]] == [{"type": "encoder", "counts_per_rev": 2048},
                                                                 {"type": "vibrometer"}]
    assert side["anti_alias_filter"] == {"order": 4, "corner_hz": 800.0, "kind": "digital"}
    m = read_measurement(tmp_path / "r.json")
    assert m.channels[0].sensor_model == {"type": "encoder", "counts_per_rev": 2048}
    assert m.anti_alias_filter == {"order": 4, "corner_hz": 800.0, "kind": "digital"}
    # without the options the sidecar declares nothing
    rc, err = _import(src, tmp_path / "plain.json")
    side = json.loads((tmp_path / "plain.json").read_text())
    assert rc == 0 and "anti_alias_filter" not in side and all("sensor_model" not in c for c in side["channels"])


@pytest.mark.parametrize("extra, message", [
    (["--sensor-model", "rotor=laser"], r"--sensor-model: value 'rotor=laser' has sensor type 'laser'; expected one "
                                        r"of: vibrometer, encoder"),
    (["--sensor-model", "chain=encoder"], r"names DOF 'chain', which no --channel maps; expected one of: rotor, "
                                          r"driveshaft"),
    (["--sensor-model", "rotor=encoder:lines=3"], r"has key 'lines'; expected one of: counts_per_rev"),
    (["--sensor-model", "rotor=encoder:timer_resolution_s=-1e-9"], r"has timer_resolution_s '-1e-9'; expected a "
                                                                    r"positive number"),
    (["--sensor-model", "rotor=encoder", "--sensor-model", "rotor=vibrometer"], r"DOF 'rotor' declared twice"),
    (["--anti-alias-filter", "8"], r"--anti-alias-filter: value '8'; expected ORDER:CORNER_HZ"),
    (["--anti-alias-filter", "8:1500"], r"corner 1500 Hz; expected a corner below the record's Nyquist rate "
                                        r"\(1024 Hz\)"),
    (["--anti-alias-filter", "8:800:fir"], r"has kind 'fir'; expected analog or digital"),
])
def test_bad_chain_declarations_are_one_sentence(tmp_path, extra, message):
    src = _bench_csv(tmp_path / "bench.csv")
    rc, err = _import(src, tmp_path / "r.json", *extra)
    assert rc == 2 and re.search(message, err), err
    assert "Traceback" not in err and err.count("\n") == 1 and not list(tmp_path.glob("r.*"))
