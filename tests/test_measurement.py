"""drive-unit-measurement/1 I/O (docs/formats.md §2, §5): round trips, every bad-file rule, random corruption."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import torsion_jax as tj
from torsion_jax.errors import InputError
from torsion_jax.measurement import (
    Channel,
    Measurement,
    read_measurement,
    resolve_design_for,
    write_measurement,
)

FS = 1024.0
N = 512  # 0.5 s


def _synthetic(n=N, fs=FS, run="steady", seed=1) -> Measurement:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    w1 = 175.0 + 0.8 * np.sin(2 * np.pi * 28.0 * t) + 0.05 * rng.standard_normal(n)
    w6 = 7.0 + 0.03 * np.sin(2 * np.pi * 93.0 * t) + 0.002 * rng.standard_normal(n)
    rpm = (1600.0, 1760.0) if run == "ramp" else 1680.0
    return Measurement(
        name="syn",
        unit_under_test="synthetic unit",
        arrangement="test_bench",
        run=run,
        motor_torque_Nm=4.0,
        rotor_speed_rpm=rpm,
        sample_rate_hz=fs,
        channels=(
            Channel("rotor_speed", "rotor", "angular_velocity", "rad/s", "vibrometer"),
            Channel("driveshaft_speed", "driveshaft", "angular_velocity", "rad/s", ""),
        ),
        data=np.column_stack([w1, w6]),
        design=tj.bundled_path("rdu1"),
        notes="synthetic",
    )


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """One valid synthetic measurement written in each data format: {fmt: (sidecar path, Measurement)}."""
    base = tmp_path_factory.mktemp("meas")
    m = _synthetic()
    out = {}
    for key, fmt, binary in (("csv", "csv", True), ("uffb", "uff58", True), ("uffa", "uff58", False)):
        d = base / key
        out[key] = (write_measurement(m, d / "run.json", fmt, binary=binary), m)
    return out


def _copy_run(src_json: Path, dest: Path) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    obj = json.loads(src_json.read_text())
    shutil.copy(src_json, dest / src_json.name)
    shutil.copy(src_json.parent / obj["data"]["file"], dest / obj["data"]["file"])
    return dest / src_json.name


# --- round trips and the bundled campaign -----------------------------------------------------------------------------


@pytest.mark.parametrize("key, rtol", [("csv", 0.0), ("uffb", 0.0), ("uffa", 1e-11)])
def test_round_trip(written, key, rtol):
    path, m = written[key]
    r = read_measurement(path)
    # CSV at 17 digits and binary UFF doubles are exact; ASCII UFF58 stores 12 significant digits (E20.11)
    np.testing.assert_allclose(r.data, m.data, rtol=rtol, atol=0.0)
    assert r.channels == m.channels
    assert (r.run, r.motor_torque_Nm, r.rotor_speed_rpm, r.sample_rate_hz) == (
        m.run,
        m.motor_torque_Nm,
        m.rotor_speed_rpm,
        m.sample_rate_hz,
    )
    assert r.duration_s == pytest.approx(N / FS, rel=0, abs=1e-15)
    assert r.design.resolve() == Path(m.design).resolve()
    assert r.name == "run" and r.notes == m.notes


def test_round_trip_ramp_and_uff_layout(tmp_path):
    m = _synthetic(run="ramp")
    p = write_measurement(m, tmp_path / "ramp.json", "uff58")
    r = read_measurement(p)
    assert r.run == "ramp" and r.rotor_speed_rpm == (1600.0, 1760.0)
    assert r.mean_rotor_speed_rpm == pytest.approx(1680.0, rel=1e-15)
    # the UFF file: one dataset 58 per channel, in channel order, id1 = channel name (read with pyuff directly)
    import pyuff

    sets = pyuff.UFF(str(tmp_path / "ramp.uff")).read_sets()
    assert [s["type"] for s in sets] == [58, 58]
    assert [s["id1"] for s in sets] == ["rotor_speed", "driveshaft_speed"]
    np.testing.assert_array_equal(sets[1]["data"], m.data[:, 1])
    assert sets[0]["abscissa_inc"] == pytest.approx(1.0 / FS, rel=5e-6)


def test_bundled_campaign_reads_physically(campaign_dir, rdu1):
    m = read_measurement(campaign_dir / "rated.json")
    assert m.data.shape == (81920, 2) and m.sample_rate_hz == 20480.0 and m.duration_s == 4.0
    w1 = m.channel("rotor_speed").mean()
    w6 = m.channel("driveshaft_speed").mean()
    # the mean speed of the run is its operating point, and the driveshaft turns at the gear ratio below it
    assert w1 == pytest.approx(1680.0 * 2 * np.pi / 60, rel=5e-3)
    assert w6 / w1 == pytest.approx(1.0 / ((67 / 13) * (53 / 11)), rel=5e-3)
    assert m.design.resolve() == tj.bundled_path("rdu1").resolve()
    ramp = read_measurement(campaign_dir / "ramp_up.json")
    assert ramp.run == "ramp" and ramp.rotor_speed_rpm == (300.0, 3000.0)
    # a linear ramp: first and last tenth of the record average near 300 + 2700·0.05 and 300 + 2700·0.95 rpm
    w = ramp.channel("rotor_speed") * 60 / (2 * np.pi)
    k = w.size // 10
    assert w[:k].mean() == pytest.approx(435.0, rel=0.02)
    assert w[-k:].mean() == pytest.approx(2865.0, rel=0.02)


def test_writer_is_atomic_and_sidecar_last(tmp_path, monkeypatch):
    import torsion_jax.measurement.formats as mm

    m = _synthetic()
    p = write_measurement(m, tmp_path / "run.json")
    before = {f.name: f.read_bytes() for f in tmp_path.iterdir()}

    def boom(dest, meas):
        Path(dest).write_text("time_s,partial\n")
        raise OSError("disk full")

    monkeypatch.setattr(mm, "_write_csv", boom)
    with pytest.raises(OSError):
        write_measurement(_synthetic(seed=7), p)
    after = {f.name: f.read_bytes() for f in tmp_path.iterdir()}
    assert after == before  # no temporary left, the old pair untouched


def test_writer_rejects_invalid():
    m = _synthetic()
    bad = copy.copy(m)
    bad.data = m.data.copy()
    bad.data[3, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        write_measurement(bad, Path(tempfile.mkdtemp()) / "x.json")


@pytest.mark.parametrize("name", ["rotor_speed ", " rotor", "a,b", "two\nlines", "time_s", "x" * 81, ""])
def test_writer_rejects_a_channel_name_the_reader_rejects(name, tmp_path):
    """One rule for both: a name the reader refuses (surrounding blanks, comma, line break, the time column, over 80
    characters, empty) is refused by the writer before anything is written."""
    m = _synthetic()
    bad = copy.copy(m)
    bad.channels = (dataclasses.replace(m.channels[0], name=name),) + tuple(m.channels[1:])
    with pytest.raises(ValueError, match="the reader's rule"):
        write_measurement(bad, tmp_path / "x.json")
    assert list(tmp_path.iterdir()) == []


def test_resolve_design_for(written, tmp_path, rdu1):
    path, _ = written["csv"]
    m = read_measurement(path)
    assert resolve_design_for([m], None).name == "RDU-1"
    assert resolve_design_for([m], "rdu1").name == "RDU-1"
    nodesign = copy.copy(m)
    nodesign.design = None
    with pytest.raises(InputError, match="'design' is missing and no --design"):
        resolve_design_for([nodesign], None)
    other = copy.copy(m)
    other.design = tmp_path / "other.toml"
    with pytest.raises(InputError, match="expected one design for all"):
        resolve_design_for([m, other], None)
    with pytest.raises(InputError, match="expected an existing design file"):
        resolve_design_for([other], None)


# --- every bad sidecar ------------------------------------------------------------------------------------------------


def _mutate(obj, path, value=KeyError):
    o = obj
    for k in path[:-1]:
        o = o[k]
    if value is KeyError:
        del o[path[-1]]
    else:
        o[path[-1]] = value


BAD_SIDECARS = [
    (("format",), "drive-unit-measurement/2", r"key 'format' has value 'drive-unit-measurement/2'; expected"),
    (("format",), KeyError, r"key 'format' is missing"),
    (("sample_rate_hz",), KeyError, r"key 'sample_rate_hz' is missing"),
    (("sample_rate_hz",), "1024", r"'sample_rate_hz' has value '1024'; expected a number"),
    (("sample_rate_hz",), -1024, r"expected a positive number"),
    (("sample_rate_hz",), True, r"expected a number"),
    (("sample_rate_hz",), 1000, r"time step|abscissa increment"),
    (("duration_s",), 0.25, r"holds 512 samples per channel; expected 256"),
    (("operating_point", "rotor_speed_rpm"), [1600.0, 1700.0], r"a \[start, end\] pair needs \"run\": \"ramp\""),
    (("operating_point", "rotor_speed_rpm"), -5.0, r"rotor_speed_rpm' has value -5.0; expected a positive"),
    (("operating_point", "motor_torque_Nm"), -1.0, r"motor_torque_Nm' has value -1.0; expected a non-negative"),
    (("operating_point", "torque"), 4.0, r"unknown key 'operating_point.torque'"),
    (("run",), "sweep", r"'run' has value 'sweep'; expected \"steady\" or \"ramp\""),
    (("run",), "ramp", r"\[start, end\] with two positive speeds"),
    (("arrangement",), "vehicle", r"'arrangement' has value 'vehicle'"),
    (("data", "format"), "hdf5", r"'data.format' has value 'hdf5'; expected \"uff58\" or \"csv\""),
    (("data", "file"), "nothere.csv", r"'data.file' has value 'nothere.csv'; expected an existing data file"),
    (("data", "file"), ".", r"expected a regular file"),
    (("channels",), [], r"'channels' has value \[\]; expected a non-empty list"),
    (("channels", 0, "dof"), "crank", r"'channels\[0\].dof' has value 'crank'; expected one of the model's DOFs"),
    (("channels", 0, "quantity"), "torque", r"'channels\[0\].quantity' has value 'torque'"),
    (("channels", 0, "unit"), "rpm", r"'channels\[0\].unit' has value 'rpm'; expected \"rad/s\""),
    (("channels", 1, "name"), "rotor_speed", r"expected a channel name used once"),
    (("channels", 1, "name"), "shaft", r"header row|id1"),
    (("channels", 0, "gain"), 2.0, r"unknown key 'channels\[0\].gain'"),
    (("sample_rate",), 1024, r"unknown key 'sample_rate'"),
]


@pytest.mark.parametrize("key", ["csv", "uffb"])
@pytest.mark.parametrize("where, value, match", BAD_SIDECARS)
def test_bad_sidecar(written, tmp_path, key, where, value, match):
    src, _ = written[key]
    p = _copy_run(src, tmp_path)
    obj = json.loads(p.read_text())
    _mutate(obj, list(where), value)
    p.write_text(json.dumps(obj))
    original = p.read_bytes()
    with pytest.raises(InputError, match=match) as exc:
        read_measurement(p)
    msg = str(exc.value)
    assert str(p.parent) in msg and "\n" not in msg and msg.endswith(".")
    assert p.read_bytes() == original  # inputs never modified


def test_bad_sidecar_text(written, tmp_path):
    src, _ = written["csv"]
    p = _copy_run(src, tmp_path)
    text = p.read_text()
    for bad, match in [
        (text[:-40], r"not valid JSON"),
        (text.replace('"duration_s": 0.5', '"duration_s": NaN'), r"non-finite constant NaN"),
        (text.replace('"notes": "synthetic"', '"notes": "a", "notes": "b"'), r"key 'notes' appears twice"),
        ("[1, 2]", r"top level is list"),
    ]:
        p.write_text(bad)
        with pytest.raises(InputError, match=match):
            read_measurement(p)
    with pytest.raises(InputError, match="sidecar not found"):
        read_measurement(tmp_path / "missing.json")
    p.write_bytes(b"\xff\xfe{}")
    with pytest.raises(InputError, match="not UTF-8"):
        read_measurement(p)


def test_dofs_of_an_extended_model(written, tmp_path):
    src, _ = written["csv"]
    p = _copy_run(src, tmp_path)
    obj = json.loads(p.read_text())
    obj["channels"][1]["dof"] = "housing_x"
    p.write_text(json.dumps(obj))
    with pytest.raises(InputError, match="housing_x"):
        read_measurement(p)
    r = read_measurement(p, dofs=tj.DOFS + ("housing_x",))
    assert r.channels[1].dof == "housing_x"


def test_design_by_bundled_name(written, tmp_path):
    from torsion_jax.measurement import sidecar_design

    p = _copy_run(written["csv"][0], tmp_path)
    obj = json.loads(p.read_text())
    obj["design"] = "rdu1"
    p.write_text(json.dumps(obj))
    assert read_measurement(p).design == tj.bundled_path("rdu1")
    assert sidecar_design(p) == tj.bundled_path("rdu1")
    obj["design"] = "../design.toml"
    p.write_text(json.dumps(obj))
    assert sidecar_design(p) == tmp_path.parent / "design.toml"  # relative to the sidecar's folder


def test_record_too_short_for_caller(written):
    path, _ = written["csv"]
    with pytest.raises(InputError, match=r"'duration_s' has value 0.5; expected a record of at least 2 s"):
        read_measurement(path, min_duration_s=2.0)


# --- every bad CSV data file ------------------------------------------------------------------------------------------


def _csv_rows(p: Path):
    lines = p.read_text().splitlines()
    return lines[0], [ln.split(",") for ln in lines[1:]]


def _write_rows(p: Path, header, rows, end="\n"):
    p.write_text("\n".join([header] + [",".join(r) for r in rows]) + end)


def _edit_csv(p, fn):
    header, rows = _csv_rows(p)
    header, rows = fn(header, rows)
    _write_rows(p, header, rows)


def _set(rows, i, j, v):
    rows[i][j] = v
    return rows


CSV_BAD = [
    (lambda h, r: (h, _set(r, 10, 0, r[9][0])), r"column 'time_s' is not increasing at sample 10"),
    (lambda h, r: (h, _set(r, 10, 0, repr(float(r[10][0]) + 0.5 / FS))), r"column 'time_s' is irregular at sample 10"),
    (lambda h, r: (h, [[repr(float(x[0]) * 1.01)] + x[1:] for x in r]), r"time step of .*expected 1/sample_rate_hz"),
    (lambda h, r: (h, _set(r, 7, 1, "nan")), r"channel 'rotor_speed' has the non-finite sample nan at sample 7"),
    (lambda h, r: (h, _set(r, 9, 2, "-inf")), r"channel 'driveshaft_speed' has the non-finite sample -inf at sample 9"),
    (lambda h, r: (h, _set(r, 9, 2, "1e300")), r"physically plausible"),
    (lambda h, r: (h, [x[:1] + ["175.0"] + x[2:] for x in r]), r"channel 'rotor_speed' is constant"),
    (lambda h, r: (h, _set(r, 5, 1, "abc")), r"line 7, column 'rotor_speed' holds 'abc'; expected a number"),
    (lambda h, r: (h, _set(r, 5, 1, "1,2")), r"line 7 has 4 fields"),
    (lambda h, r: ("time,rotor_speed,driveshaft_speed", r), r"header row is 'time,rotor_speed,driveshaft_speed'"),
    (lambda h, r: ("time_s,driveshaft_speed,rotor_speed", r), r"channels in sidecar order"),
    (lambda h, r: (h, r[:-3]), r"holds 509 samples per channel; expected 512"),
    (lambda h, r: (h, []), r"no data rows"),
]


@pytest.mark.parametrize("edit, match", CSV_BAD)
def test_bad_csv(written, tmp_path, edit, match):
    p = _copy_run(written["csv"][0], tmp_path)
    _edit_csv(tmp_path / "run.csv", edit)
    with pytest.raises(InputError, match=match):
        read_measurement(p)


def test_clipped_channel(written, tmp_path):
    p = _copy_run(written["csv"][0], tmp_path)
    m = read_measurement(p)
    x = m.data.copy()
    top = np.quantile(x[:, 0], 0.97)  # a sensor saturating at its 97th percentile: ~15 samples sit at the limit
    x[:, 0] = np.minimum(x[:, 0], top)
    clipped = copy.copy(m)
    clipped.data = x
    write_measurement(clipped, p)
    with pytest.raises(InputError, match=r"channel 'rotor_speed' is clipped: \d+ samples sit at its maximum"):
        read_measurement(p)
    # a few repeated extreme samples (count below the rule) are not clipping
    x = m.data.copy()
    i = np.argsort(x[:, 1])[:3]
    x[i, 1] = x[:, 1].min()
    ok = copy.copy(m)
    ok.data = x
    write_measurement(ok, p)
    np.testing.assert_array_equal(read_measurement(p).data, x)


def test_truncated_csv_and_missing_data(written, tmp_path):
    p = _copy_run(written["csv"][0], tmp_path)
    raw = (tmp_path / "run.csv").read_bytes()
    (tmp_path / "run.csv").write_bytes(raw[:-7])
    with pytest.raises(InputError, match="truncated"):
        read_measurement(p)
    (tmp_path / "run.csv").unlink()
    with pytest.raises(InputError, match=r"'data.file' has value 'run.csv'; expected an existing data file"):
        read_measurement(p)


# --- bad UFF files ----------------------------------------------------------------------------------------------------


def test_bad_uff(written, tmp_path):
    p = _copy_run(written["uffb"][0], tmp_path)
    uff = tmp_path / "run.uff"
    raw = uff.read_bytes()
    cases = [
        (raw[: len(raw) // 2], r"holds 1 complete UFF datasets; expected 2|truncated"),
        (raw[: len(raw) - 200], r"truncated"),
        (raw.replace(b"rotor_speed     ", b"rotor_spood     ", 1), r"dataset 1 has id1 'rotor_spood'"),
        (raw.replace(b"9.76562e-04", b"9.66562e-04", 1), r"abscissa increment"),
        (b"", r"holds 0 complete UFF datasets"),
        (b"garbage\n" * 40, r"holds 0 complete UFF datasets"),
    ]
    for bad, match in cases:
        uff.write_bytes(bad)
        with pytest.raises(InputError, match=match):
            read_measurement(p)
    # byte order declared big-endian while the data are little-endian: implausible values, not a silent read
    uff.write_bytes(raw.replace(b"    58b     1", b"    58b     2"))
    with pytest.raises(InputError, match=r"physically plausible|non-finite|constant|clipped"):
        read_measurement(p)


# --- property-based corruption ----------------------------------------------------------------------------------------

_HSET = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _scratch(src: Path) -> tuple[Path, Path]:
    d = Path(tempfile.mkdtemp(prefix="tjcorrupt"))
    p = _copy_run(src, d)
    return d, p


def _read_or_error(p: Path):
    try:
        return read_measurement(p)
    except InputError as exc:
        s = str(exc)
        assert s and "\n" not in s and "Traceback" not in s
        return None


def _key_paths(obj, prefix=()):
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.append(prefix + (k,))
            out += _key_paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.append(prefix + (i,))
            out += _key_paths(v, prefix + (i,))
    return out


_VALUES = st.sampled_from([KeyError, None, "", "x", 0, 1, -1, 2.5, True, [], {}, [1, 2], {"a": 1}, "rad/s", "rotor"])


@_HSET
@given(data=st.data())
def test_corrupt_sidecar_never_silently_wrong(written, data):
    src, m = written["csv"]
    d, p = _scratch(src)
    try:
        obj = json.loads(p.read_text())
        paths = _key_paths(obj)
        where = data.draw(st.sampled_from(paths))
        value = data.draw(_VALUES)
        mutated = copy.deepcopy(obj)
        _mutate(mutated, list(where), value)
        p.write_text(json.dumps(mutated))
        r = _read_or_error(p)
        if r is not None:  # a correct read: what the file says, and the original samples
            np.testing.assert_array_equal(r.data, m.data)
            assert mutated["format"] == "drive-unit-measurement/1"
            assert r.sample_rate_hz == mutated["sample_rate_hz"]
            assert r.motor_torque_Nm == mutated["operating_point"]["motor_torque_Nm"]
            rpm = mutated["operating_point"]["rotor_speed_rpm"]
            assert r.rotor_speed_rpm == (tuple(rpm) if isinstance(rpm, list) else rpm)
            assert r.run == mutated.get("run", "steady")
            assert [c.name for c in r.channels] == [c["name"] for c in mutated["channels"]]
            assert [c.dof for c in r.channels] == [c["dof"] for c in mutated["channels"]]
            assert r.notes == mutated.get("notes", "")
    finally:
        shutil.rmtree(d)


def _flip(raw: bytes, pos: int, xor: int) -> bytes:
    b = bytearray(raw)
    b[pos] ^= xor
    return bytes(b)


@_HSET
@given(data=st.data())
def test_corrupt_csv_never_silently_wrong(written, data):
    src, m = written["csv"]
    d, p = _scratch(src)
    try:
        f = d / "run.csv"
        raw = f.read_bytes()
        if data.draw(st.booleans()):
            pos = data.draw(st.integers(0, len(raw) - 1))
            f.write_bytes(_flip(raw, pos, data.draw(st.integers(1, 255))))
            touched_row = raw[:pos].count(b"\n") - 1  # data row of the flipped byte (-1: header)
        else:
            f.write_bytes(raw[: data.draw(st.integers(0, len(raw) - 1))])
            touched_row = None
        r = _read_or_error(p)
        if r is not None:
            assert touched_row is not None, "a truncated CSV must not read"
            keep = np.ones(m.data.shape[0], bool)
            if touched_row >= 0:
                keep[touched_row] = False
            np.testing.assert_array_equal(r.data[keep], m.data[keep])
            assert np.all(np.isfinite(r.data))
    finally:
        shutil.rmtree(d)


def _uff_data_regions(raw: bytes, n_bytes: int) -> list[tuple[int, int]]:
    regions, start = [], 0
    while True:
        i = raw.find(b"    -1\n    58", start)
        if i < 0:
            return regions
        j = i
        for _ in range(13):  # the tag line and 12 header lines
            j = raw.index(b"\n", j) + 1
        regions.append((j, j + n_bytes))
        start = j + n_bytes


@pytest.mark.parametrize("key", ["uffb", "uffa"])
@_HSET
@given(data=st.data())
def test_corrupt_uff_never_silently_wrong(written, key, data):
    src, m = written[key]
    d, p = _scratch(src)
    try:
        f = d / "run.uff"
        raw = f.read_bytes()
        if data.draw(st.booleans()):
            pos = data.draw(st.integers(0, len(raw) - 1))
            f.write_bytes(_flip(raw, pos, data.draw(st.integers(1, 255))))
        else:
            cut = data.draw(st.integers(0, len(raw) - 1))
            f.write_bytes(raw[:cut])
            pos = None
        r = _read_or_error(p)
        if r is None:
            return
        ref = read_measurement(src).data  # the clean file as read (ASCII: 12 digits)
        keep = np.ones_like(ref, dtype=bool)
        if pos is not None:
            if key == "uffb":
                for ch, (a, b) in enumerate(_uff_data_regions(raw, N * 8)):
                    if a <= pos < b:
                        keep[(pos - a) // 8, ch] = False
            else:
                for ch, (a, _) in enumerate(_uff_data_regions(raw, 0)):
                    end = raw.find(b"    -1", a)
                    if a <= pos < end:  # 4 values of 20 characters per line
                        line = raw[a:pos].count(b"\n")
                        col = pos - (raw.rfind(b"\n", 0, pos) + 1)
                        keep[min(line * 4 + col // 20, N - 1), ch] = False
        else:
            assert len(raw) - cut <= 7, "only a cut of the final end tag may read"
        np.testing.assert_array_equal(r.data[keep], ref[keep])
        assert np.all(np.isfinite(r.data)) and math.isfinite(r.sample_rate_hz)
    finally:
        shutil.rmtree(d)


def test_uff_with_explicit_abscissa(written, tmp_path):
    """UFF58 may store the time of every sample (uneven abscissa): it is checked like a CSV time column."""
    import pyuff

    src, m = written["uffb"]
    p = _copy_run(src, tmp_path)
    uff = tmp_path / "run.uff"

    def write(t):
        uff.unlink()
        sets = []
        for j, c in enumerate(m.channels):
            sets.append(
                pyuff.prepare_58(
                    binary=1,
                    id1=c.name,
                    func_type=1,
                    rsp_node=j + 1,
                    rsp_dir=0,
                    ref_node=0,
                    ref_dir=0,
                    abscissa_spacing=0,
                    abscissa_spec_data_type=17,
                    ordinate_spec_data_type=0,
                    orddenom_spec_data_type=0,
                    z_axis_spec_data_type=0,
                    data=m.data[:, j].copy(),
                    x=t,
                )
            )
        pyuff.UFF(str(uff)).write_sets(sets, mode="add")

    t = np.arange(N) / FS
    write(t)
    np.testing.assert_array_equal(read_measurement(p).data, m.data)
    t2 = t.copy()
    t2[100] += 0.4 / FS
    write(t2)
    with pytest.raises(InputError, match=r"abscissa is irregular at sample 100"):
        read_measurement(p)
    write(t * 1.001)
    with pytest.raises(InputError, match=r"abscissa has a time step"):
        read_measurement(p)


# --- plausibility: mean speeds against the operating point ------------------------------------------------------------


def _scaled_copy(tmp_path, col, scale, fmt="uff58"):
    m = _synthetic()
    data = m.data.copy()
    data[:, col] *= scale
    m = Measurement(**{**m.__dict__, "data": data})
    return write_measurement(m, tmp_path / "run.json", fmt)


def test_rpm_declared_as_rad_s_is_refused_with_the_cause(tmp_path):
    p = _scaled_copy(tmp_path, 0, 60.0 / (2 * math.pi))
    with pytest.raises(InputError, match=r"channel 'rotor_speed' has a mean speed of 1671.*likely rpm declared as rad/s"):
        read_measurement(p)


def test_driveshaft_checked_through_the_gear_ratios(tmp_path):
    # 7.0 rad/s is right for the driveshaft behind both gear stages (ratio 24.83); 7 x 1.08 is 8 % off
    p = _scaled_copy(tmp_path, 1, 1.08)
    with pytest.raises(InputError, match=r"driveshaft_speed.*speed ratio 24\.83.*found \+"):
        read_measurement(p)
    # without a design only the rotor-side channels can be checked: the same file reads with a design-less sidecar
    obj = json.loads(p.read_text())
    del obj["design"]
    p.write_text(json.dumps(obj))
    assert read_measurement(p).channel("driveshaft_speed").mean() == pytest.approx(7.0 * 1.08, rel=1e-3)
    with pytest.raises(InputError, match="driveshaft_speed"):
        read_measurement(p, design="rdu1")


def test_plausibility_within_five_percent_passes(tmp_path):
    p = _scaled_copy(tmp_path, 0, 1.04, fmt="csv")  # 175 x 1.04 = 182 rad/s against 175.9: +3.5 %
    assert read_measurement(p).channel("rotor_speed").mean() == pytest.approx(182.0, rel=1e-3)


def test_speed_factors_match_the_model_rigid_mode():
    from torsion_jax.measurement import speed_factors
    from torsion_jax.model.drive_unit import DOFS, rigid_mode

    model = tj.load_design("rdu1")
    u = np.asarray(rigid_mode(model))
    for f in (speed_factors("rdu1"), speed_factors(model)):
        np.testing.assert_allclose([f[d] for d in DOFS], u, rtol=1e-12)
