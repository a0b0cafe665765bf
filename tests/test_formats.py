"""The formats are documented in the repository: the shipped JSON Schemas accept every example of docs/formats.md and
every bundled file, the reader takes its keys from the schema, and the docs cite nothing outside the repository."""

import json
import re
import subprocess
import tomllib
from pathlib import Path

import pytest

import torsion_jax as tj
from torsion_jax.schemas import NAMES, load_schema, validate

jsonschema = pytest.importorskip("jsonschema")
ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "formats.md"


def _schema_of(obj: dict) -> str:
    if obj.get("format") == "drive-unit-measurement/1":
        return "drive-unit-measurement-1"
    return obj["schema"].removeprefix("torsion-jax/").replace("/", "-")


def _doc_examples():
    blocks = re.findall(r"```json\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)
    return [json.loads(b) for b in blocks]


@pytest.mark.parametrize("name", NAMES)
def test_every_schema_is_a_valid_draft_2020_12_schema(name):
    jsonschema.Draft202012Validator.check_schema(load_schema(name))


def test_every_documented_example_follows_its_schema():
    examples = _doc_examples()
    covered = {_schema_of(e) for e in examples}
    assert covered == set(NAMES) - {"design-1"}  # every JSON format has an example in the docs
    for e in examples:
        validate(e, _schema_of(e))


def test_schemas_reject_what_the_formats_forbid():
    ex = {_schema_of(e): e for e in _doc_examples()}
    side = json.loads(json.dumps(ex["drive-unit-measurement-1"]))
    side["channels"][0]["unit"] = "rpm"
    with pytest.raises(jsonschema.ValidationError):
        validate(side, "drive-unit-measurement-1")
    diag = dict(ex["diagnosis-1"], accepted=[{"cause": "gremlins", "location": "mesh1", "gain_db": 1.0}])
    with pytest.raises(jsonschema.ValidationError):
        validate(diag, "diagnosis-1")
    good = ex["diagnosis-1"]["accepted"][0]
    for bad in ({k: v for k, v in good.items() if k != "estimates"},  # an accepted cause without estimates
                dict(good, estimates=[dict(good["estimates"][0], name="size")]),  # a name outside the vocabulary
                dict(good, estimates=[dict(good["estimates"][0], std_error=-1.0)])):
        with pytest.raises(jsonschema.ValidationError):
            validate(dict(ex["diagnosis-1"], accepted=[bad]), "diagnosis-1")
    fit = {k: v for k, v in ex["fit-1"].items() if k != "misfit_after_db"}
    with pytest.raises(jsonschema.ValidationError, match="misfit_after_db"):
        validate(fit, "fit-1")


def test_bundled_files_follow_the_schemas():
    for p in sorted(tj.bundled_path("rdu1/campaign").glob("*.json")):
        validate(json.loads(p.read_text()), "drive-unit-measurement-1")
    for name in ("rdu1", "rdu1-embd"):
        with open(tj.bundled_path(name), "rb") as fh:
            validate(tomllib.load(fh), "design-1")


def test_the_design_loader_and_the_reader_agree_with_the_schemas():
    from torsion_jax import design, measurement

    sch = load_schema("design-1")["properties"]
    for sec, keys in design.REQUIRED.items():
        if sec != "test_bench":  # its keys are optional
            assert tuple(sch[sec]["required"]) == tuple(keys), sec
    m = load_schema("drive-unit-measurement-1")
    assert set(measurement._TOP_REQUIRED) | set(measurement._TOP_OPTIONAL) == set(m["properties"])
    assert measurement.QUANTITY_UNITS == {"angular_velocity": "rad/s", "angle": "rad"}


def test_written_sidecars_follow_the_schema(tmp_path):
    m = tj.read_measurement(tj.bundled_path("rdu1/campaign/rated.json"))
    for fmt in ("csv", "uff58"):
        p = tj.write_measurement(m, tmp_path / fmt / "run.json", fmt)
        validate(json.loads(p.read_text()), "drive-unit-measurement-1")


def test_modes_json_follows_the_schema(capsys):
    from torsion_jax.cli import main

    assert main(["modes", "rdu1", "--json"]) == 0
    validate(json.loads(capsys.readouterr().out), "modes-1")


def test_docs_cite_nothing_outside_the_repository():
    files = subprocess.run(["git", "ls-files", "README.md", "docs", "src/torsion_jax/measurement",
                            "src/torsion_jax/importer.py", "src/torsion_jax/cli.py", "src/torsion_jax/design.py",
                            "src/torsion_jax/outputs.py", "src/torsion_jax/spectra"],
                           cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    bad = []
    for f in files:
        if not f.endswith((".md", ".py")) or f.endswith("SESSION_NOTES.md"):
            continue
        for i, line in enumerate((ROOT / f).read_text(encoding="utf-8").splitlines(), 1):
            if "CONTRACT" in line or "../shared" in line:
                bad.append(f"{f}:{i}")
    assert not bad, bad
