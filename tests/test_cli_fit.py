"""`torsion-jax fit`: bad inputs give one sentence and exit status 2, no output written."""

import json
import shutil

import pytest

from torsion_jax.cli import main


@pytest.mark.parametrize(
    "params, needle",
    [(["stiffness.nonexistent"], "stiffness.nonexistent"), (["bearings.*"], "bearings.*")],
)
def test_bad_params_exit_2(tmp_path, capsys, campaign_dir, params, needle):
    out = tmp_path / "out"
    rc = main(["fit", "--design", "rdu1", str(campaign_dir / "rated.json"), "--params", *params, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_other_unit_without_design_exit_2(tmp_path, capsys, campaign_dir):
    for f in ("rated.json", "rated.uff", "part_load.json", "part_load.uff"):
        shutil.copy(campaign_dir / f, tmp_path / f)
    side = json.loads((tmp_path / "part_load.json").read_text())
    side["unit_under_test"] = "RDU-2 sample 7"
    side["design"] = str(campaign_dir.parent / "design.toml")
    (tmp_path / "part_load.json").write_text(json.dumps(side))
    side = json.loads((tmp_path / "rated.json").read_text())
    side["design"] = str(campaign_dir.parent / "design.toml")
    (tmp_path / "rated.json").write_text(json.dumps(side))
    before = (tmp_path / "part_load.json").read_text()
    out = tmp_path / "out"
    rc = main(["fit", str(tmp_path / "rated.json"), str(tmp_path / "part_load.json"), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "unit_under_test" in err and "RDU-2 sample 7" in err
    assert not out.exists() and (tmp_path / "part_load.json").read_text() == before
