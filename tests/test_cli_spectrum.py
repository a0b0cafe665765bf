"""`torsion-jax spectrum` on (shortened copies of) the bundled RDU-1 campaign; bad inputs give exit status 2."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import torsion_jax as tj
from torsion_jax.cli import main
from torsion_jax.measurement import read_measurement, write_measurement

DUR = 0.5  # s of each bundled record kept: short simulated twins keep the suite fast


def _shorten(name: str, dest: Path, dur: float = DUR) -> Path:
    m = read_measurement(tj.bundled_path(f"rdu1/campaign/{name}.json"))
    k = int(round(m.sample_rate_hz * dur))
    s = copy.copy(m)
    s.data = m.data[:k].copy()
    if m.run == "ramp":
        a, b = m.rotor_speed_rpm
        s.rotor_speed_rpm = (a, a + (b - a) * k / m.n_samples)
    return write_measurement(s, dest / f"{name}.json", "uff58")


@pytest.fixture(scope="session")
def short_campaign(tmp_path_factory):
    d = tmp_path_factory.mktemp("campaign")
    return {n: _shorten(n, d) for n in ("rated", "ramp_up")}


@pytest.fixture(scope="session")
def spectrum_run(short_campaign, tmp_path_factory):
    out = tmp_path_factory.mktemp("spec") / "out"
    rc = main(["spectrum", str(short_campaign["rated"]), str(short_campaign["ramp_up"]), "--out", str(out)])
    return rc, out


def test_spectrum_on_the_campaign(spectrum_run, short_campaign):
    rc, out = spectrum_run
    assert rc == 0
    obj = json.loads((out / "spectrum.json").read_text())
    assert obj["schema"] == "torsion-jax/spectrum/1"
    assert [r["measurement"] for r in obj["runs"]] == ["rated", "ramp_up"]
    rated = obj["runs"][0]
    assert [c["name"] for c in rated["channels"]] == ["rotor_speed", "driveshaft_speed"]
    for c in rated["channels"]:
        assert c["peaks"], "every channel of the rated run has peaks"
        for p in c["peaks"]:
            assert set(p) >= {"frequency_hz", "level_db", "designation"}
            assert 0 < p["frequency_hz"] < 10240.0 and np.isfinite(p["level_db"])
    des = {p["designation"] for c in rated["channels"] for p in c["peaks"]}
    # the strongest lines of a geared drive at its operating point: first-stage mesh order and its harmonic, the
    # electromagnetic order 6p (at 10 Hz bins of a 0.5 s record rotor order 1 and chain x1 are not yet resolved)
    assert {"mesh1 x1", "mesh1 x2", "EMAG order 24"} <= des
    # a designated order line sits at order × measured rotor speed within the designation tolerance (1.5 bins)
    fr = rated["rotor_speed_rpm"] / 60.0
    df = rated["df_hz"]
    for c in rated["channels"]:
        for p in c["peaks"]:
            if p["designation"] == "mesh1 x1":
                assert abs(p["frequency_hz"] - 13 * fr) <= 1.5 * df + 13 * fr * 0.02
    # Table 7: present (the sidecars name a design), order lines agree to well under 1 % (same speed, same teeth)
    comp = obj["comparison"]
    assert comp and all(r["measurement"] == "rated" for r in comp)  # ramps have no Table 7: see their Campbell
    for r in comp:
        assert set(r) >= {"measurement", "channel", "designation", "measured_hz", "simulated_hz", "deviation_pct"}
        assert r["deviation_pct"] == pytest.approx(100 * (r["simulated_hz"] / r["measured_hz"] - 1), abs=1e-9)
        if r["designation"] in ("rotor order 1", "mesh1 x1", "mesh1 x2", "mesh2 x1"):
            assert abs(r["deviation_pct"]) < 1.0 + 100 * 1.5 * df / r["measured_hz"]
    for u in obj["unmatched"]:
        assert u["side"] in ("measured", "simulated") and u["measurement"] == "rated"
    assert obj["runs"][0]["simulated"]["source"] == "simulate.simulate_like"


def test_spectrum_pngs(spectrum_run):
    _, out = spectrum_run
    obj = json.loads((out / "spectrum.json").read_text())
    pngs = obj["figures"]
    assert "psd_rated_rotor_speed.png" in pngs and "campbell_ramp_up_driveshaft_speed.png" in pngs
    if obj["runs"][1]["simulated"]["source"] == "simulate.simulate_like":
        assert "campbell_ramp_up_driveshaft_speed_simulated.png" in pngs
    assert any(p.startswith("orders_ramp_up") for p in pngs)
    for p in pngs:
        data = (out / p).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert not [f for f in out.parent.iterdir() if f.name.startswith(".out.")]  # no temporary left


def test_spectrum_writes_the_plotted_psds_as_a_tidy_table(spectrum_run, short_campaign):
    pd = pytest.importorskip("pandas")
    _, out = spectrum_run
    obj = json.loads((out / "spectrum.json").read_text())
    jsonschema = pytest.importorskip("jsonschema")
    from torsion_jax.schemas import load_schema

    jsonschema.validate(obj, load_schema("spectrum-1"))
    df = pd.read_csv(out / "psd.csv")
    assert list(df.columns) == ["run", "channel", "frequency_hz", "quantity", "value"]
    assert set(df["run"]) == {"rated", "ramp_up"} and set(df["quantity"]) <= {"psd_measured", "psd_design_model"}
    assert "psd_design_model" in set(df["quantity"])  # the sidecars name the design: the twin is in the table
    # the measured rows are the Welch PSD of the record: scipy's Welch with the same segments is an independent check
    from scipy.signal import welch

    m = read_measurement(short_campaign["rated"])
    nper = obj["runs"][0]["nperseg"]
    f, P = welch(m.channel("driveshaft_speed"), m.sample_rate_hz, nperseg=nper)
    sel = df[(df.run == "rated") & (df.channel == "driveshaft_speed") & (df.quantity == "psd_measured")]
    np.testing.assert_allclose(sel.frequency_hz.to_numpy(), f, rtol=1e-12)
    np.testing.assert_allclose(sel.value.to_numpy(), P, rtol=1e-6)
    if "psd.parquet" in obj["tables"]:
        pq = pd.read_parquet(out / "psd.parquet")
        assert len(pq) == len(df)
        np.testing.assert_allclose(pq.value.to_numpy(), df.value.to_numpy(), rtol=1e-9)


def test_spectrum_without_a_design(short_campaign, tmp_path, capsys):
    src = short_campaign["rated"]
    d = tmp_path / "nodesign"
    d.mkdir()
    obj = json.loads(src.read_text())
    del obj["design"]
    (d / "rated.json").write_text(json.dumps(obj))
    shutil.copy(src.parent / obj["data"]["file"], d / obj["data"]["file"])
    rc = main(["spectrum", str(d / "rated.json"), "--out", str(tmp_path / "o")])
    assert rc == 0
    res = json.loads((tmp_path / "o" / "spectrum.json").read_text())
    assert "comparison" not in res
    assert all(p["designation"] == "unknown" for c in res["runs"][0]["channels"] for p in c["peaks"])
    assert "no design given" in capsys.readouterr().out


def _bad(tmp_path, capsys, argv):
    out = tmp_path / "out"
    rc = main(["spectrum", *argv, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err and err.endswith(".")
    assert not out.exists()  # no partial output
    return err


def test_bad_inputs_exit_2(short_campaign, tmp_path, capsys):
    rated = short_campaign["rated"]
    assert "sidecar not found" in _bad(tmp_path, capsys, [str(tmp_path / "nope.json")])
    assert "design file not found" in _bad(tmp_path, capsys, [str(rated), "--design", str(tmp_path / "x.toml")])
    # a truncated data file, on one of two inputs: everything is validated before anything is computed
    d = tmp_path / "trunc"
    d.mkdir()
    shutil.copy(rated, d / "rated2.json")
    (d / "rated2.json").write_text(rated.read_text().replace('"rated.uff"', '"rated2.uff"'))
    raw = (rated.parent / "rated.uff").read_bytes()
    (d / "rated2.uff").write_bytes(raw[: len(raw) // 3])
    before = (d / "rated2.uff").read_bytes()
    err = _bad(tmp_path, capsys, [str(rated), str(d / "rated2.json")])
    assert "rated2.uff" in err and ("truncated" in err or "UFF" in err)
    assert (d / "rated2.uff").read_bytes() == before  # input never modified
    # a record too short for any spectrum
    tiny = _shorten("rated", tmp_path / "tiny", dur=0.002)  # 41 samples: no 8 segments of 16
    assert "too short for a spectrum" in _bad(tmp_path, capsys, [str(tiny)])
    # a sidecar whose design file does not exist (and no --design)
    d3 = tmp_path / "nodesignfile"
    d3.mkdir()
    obj = json.loads(rated.read_text())
    obj["design"] = "gone.toml"
    (d3 / "rated.json").write_text(json.dumps(obj))
    shutil.copy(rated.parent / "rated.uff", d3 / "rated.uff")
    assert "key 'design' has value" in _bad(tmp_path, capsys, [str(d3 / "rated.json")])
    # two sidecars with the same name
    d2 = tmp_path / "dup"
    d2.mkdir()
    shutil.copy(rated, d2 / "rated.json")
    shutil.copy(rated.parent / "rated.uff", d2 / "rated.uff")
    assert "distinct sidecar names" in _bad(tmp_path, capsys, [str(rated), str(d2 / "rated.json")])
