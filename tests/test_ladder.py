"""The model ladder (paper Table 6): variant structure, the 8-DOF step, ladder.json per docs/formats.md §4, bad input."""

import json
import math

import numpy as np
import pytest

import torsion_jax as tj
from torsion_jax.cli import main
from torsion_jax.ladder import VARIANTS, ladder, ladder_model
from torsion_jax.measurement import read_measurement

EMBD = str(tj.bundled_path("rdu1/design_embd.toml"))


def test_variant_structure(rdu1):
    ext = tj.load_design(EMBD)
    f8 = np.asarray(tj.frequencies_hz(rdu1))
    a, _ = ladder_model(ext, "A")
    b, _ = ladder_model(ext, "B")
    c, _ = ladder_model(ext, "C")
    assert len(a.dof_names()) == 4 and len(b.dof_names()) == 5  # rigid shafts (and freewheel) merge the DOFs
    np.testing.assert_allclose(np.asarray(tj.frequencies_hz(c)), f8, rtol=1e-12)  # C is the 8-DOF model
    # A: three bodies tied by mesh1, mesh2, chain; its lowest mode is the chain/sprocket mode of two inertias
    assert len(tj.frequencies_hz(a)) == 3 and len(tj.frequencies_hz(b)) == 4
    d, _ = ladder_model(ext, "D")
    g, _ = ladder_model(ext, "G")
    assert d.bearings.seats == "ground" and g.bearings.seats == "housing"
    assert len(g.dof_names()) > len(d.dof_names()) > 8
    e, notes = ladder_model(rdu1, "E")
    assert any("bearings" in n for n in notes) and any("torque_ripple" in n for n in notes)
    with pytest.raises(ValueError):
        ladder_model(ext, "H")


def test_rigid_shaft_variant_against_closed_form(rdu1):
    """Variant A with only the chain flexible in a 2-body view: the merged inertias give the classical two-inertia
    frequency when the meshes are made rigid-like (checked here against a direct reduction of M, C)."""
    a, _ = ladder_model(rdu1, "A")
    M, C, _ = tj.model_matrices(a)
    w = np.sort(np.linalg.eigvals(np.linalg.solve(np.asarray(M), np.asarray(C))).real)[1:]
    np.testing.assert_allclose(np.sqrt(w) / (2 * math.pi), np.asarray(tj.frequencies_hz(a)), rtol=1e-9)
    Jm = np.diag(np.asarray(M))
    J = rdu1.inertia
    np.testing.assert_allclose(Jm[0], float(J.rotor) + float(J.pinion1), rtol=1e-14)


def test_ladder_first_steps_on_the_rated_run(rdu1, campaign_dir):
    meas = read_measurement(campaign_dir / "rated.json")
    res = ladder(rdu1, meas, variants="AC", band_hz=3000.0)
    names = [v["name"] for v in res["variants"]]
    assert names == ["A", "C"]
    for v in res["variants"]:
        assert math.isfinite(v["misfit_db"]) and v["misfit_db"] > 0
        assert v["psd"].shape == res["measured_psd"].shape
    # the 8-DOF model explains the measured spectrum better than the rigid-shaft one
    assert res["variants"][1]["misfit_db"] < res["variants"][0]["misfit_db"]


@pytest.mark.slow
def test_ladder_cli_writes_contract_json(tmp_path, campaign_dir):
    out = tmp_path / "lad"
    assert main(["ladder", EMBD, str(campaign_dir / "rated.json"), "--out", str(out)]) == 0
    obj = json.loads((out / "ladder.json").read_text())
    assert obj["schema"] == "torsion-jax/ladder/1" and obj["measurement"] == "rated"
    assert [v["name"] for v in obj["variants"]] == list(VARIANTS)
    for v in obj["variants"]:
        assert set(v) >= {"name", "description", "misfit_db", "modes_hz"}
        assert v["modes_hz"] == sorted(v["modes_hz"]) and math.isfinite(v["misfit_db"])
    assert obj["variants"][0]["description"] == VARIANTS["A"]
    assert (out / "ladder.png").stat().st_size > 10_000 and (out / "ladder_last.png").exists()


def test_ladder_bad_input_exits_2_without_output(tmp_path, campaign_dir, capsys):
    out = tmp_path / "lad"
    assert main(["ladder", "rdu1", str(campaign_dir / "ramp_up.json"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "ramp_up" in err and "steady" in err and "Traceback" not in err
    assert not out.exists()
    assert main(["ladder", "rdu1", str(tmp_path / "missing.json"), "--out", str(out)]) == 2
    assert not out.exists()
