"""`torsion-jax modes`: the docs/formats.md §4 JSON object, the table, and exit status 2 with one line for bad design files."""

import hashlib
import os
import json

import numpy as np
import pytest
import scipy.linalg as sl
from test_design import BAD_CASES, write_bad

import torsion_jax as tj
from torsion_jax.cli import main


@pytest.fixture(scope="session")
def modes_json():
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["modes", "rdu1", "--json"])
    assert rc == 0
    return json.loads(buf.getvalue())


def test_json_is_the_contract_object(modes_json, rdu1):
    obj = modes_json
    assert obj["schema"] == "torsion-jax/modes/1"
    assert obj["design"] == "RDU-1"
    assert obj["rigid_body_modes"] == 1
    assert len(obj["modes"]) == 7
    names = tj.param_names(rdu1, ("inertia", "stiffness"))
    for m in obj["modes"]:
        assert {"frequency_hz", "damping_ratio", "dominant_element", "energy_fraction", "sensitivity"} <= set(m)
        assert set(m["energy_fraction"]) == set(tj.ELEMENTS)
        assert sum(m["energy_fraction"].values()) == pytest.approx(1.0, abs=1e-12)
        assert m["dominant_element"] == max(m["energy_fraction"], key=m["energy_fraction"].get)
        assert list(m["sensitivity"]) == names
        # Euler sum rule (f ∝ √stiffness); 1e-10: the 8×8 eigh has mode-shape errors of about eps·‖A‖/gap
        assert sum(m["sensitivity"][n] for n in names if n.startswith("stiffness.")) == pytest.approx(0.5, abs=1e-10)
    f = [m["frequency_hz"] for m in obj["modes"]]
    assert f == sorted(f)


def test_json_frequencies_against_independent_eigh(modes_json, rdu1):
    M, C, _ = (np.asarray(x) for x in tj.model_matrices(rdu1))
    ref = np.sqrt(sl.eigh(C, M, eigvals_only=True)[1:]) / (2 * np.pi)
    np.testing.assert_allclose([m["frequency_hz"] for m in modes_json["modes"]], ref, rtol=1e-8)


def test_json_sensitivities_against_finite_differences(modes_json, rdu1):
    """Two representative entries per mode against central differences of SciPy eigenvalues."""
    M, _, _ = (np.asarray(x) for x in tj.model_matrices(rdu1))
    h = 1e-5
    for n in ("stiffness.freewheel", "inertia.chainring", "stiffness.mesh2"):
        p = float(tj.get_param(rdu1, n))
        lf = []
        for s in (1, -1):
            m = tj.set_params(rdu1, {n: p * np.exp(s * h)})
            Mm, Cm, _ = (np.asarray(x) for x in tj.model_matrices(m))
            lf.append(0.5 * np.log(sl.eigh(Cm, Mm, eigvals_only=True)[1:]))
        fd = (lf[0] - lf[1]) / (2 * h)
        np.testing.assert_allclose([m["sensitivity"][n] for m in modes_json["modes"]], fd, atol=1e-6)


def test_table(capsys):
    assert main(["modes", "rdu1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("RDU-1: 7 elastic modes, 1 rigid-body mode")
    rows = [ln.split() for ln in out[2:]]
    assert len(rows) == 7 and [int(r[0]) for r in rows] == list(range(1, 8))
    assert float(rows[0][1]) == pytest.approx(20.06, abs=0.01) and rows[0][3] == "freewheel"


def test_design_by_path_equals_bundled_name(capsys, rdu1_design_path):
    assert main(["modes", str(rdu1_design_path), "--json"]) == 0
    a = json.loads(capsys.readouterr().out)
    assert main(["modes", "rdu1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == a


def test_second_call_in_process_does_not_compile(capsys, caplog):
    import logging

    import jax

    assert main(["modes", "rdu1", "--json"]) == 0
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING, logger="jax"):
            caplog.clear()
            assert main(["modes", "rdu1", "--json"]) == 0
    finally:
        jax.config.update("jax_log_compiles", False)
    capsys.readouterr()
    assert [r.getMessage() for r in caplog.records if "ompil" in r.getMessage()] == []


@pytest.mark.parametrize("case", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_design_exit_2(tmp_path, capsys, case):
    p = write_bad(tmp_path, case)
    digest = hashlib.sha256(p.read_bytes()).hexdigest()
    assert main(["modes", str(p), "--json"]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""  # no partial output
    lines = cap.err.strip("\n").split("\n")
    assert len(lines) == 1 and "Traceback" not in cap.err
    assert str(p) in lines[0]
    import re

    assert re.search(case[2], lines[0])
    assert hashlib.sha256(p.read_bytes()).hexdigest() == digest


def test_missing_design_and_unknown_bundled_name(tmp_path, capsys):
    assert main(["modes", str(tmp_path / "missing.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not found" in err
    assert main(["modes", "rdu9"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "rdu9" in err and "rdu1" in err  # names the bundled examples


def test_usage_error_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["modes"])
    assert exc.value.code == 2
    assert "Traceback" not in capsys.readouterr().err


def test_modes_imports_neither_diffrax_nor_matplotlib(tmp_path):
    """`torsion-jax modes` in a fresh interpreter, as the program (persistent cache on, in a temporary folder)."""
    import subprocess
    import sys

    code = (
        "import sys; sys.argv = ['torsion-jax', 'modes', 'rdu1']\n"
        "from torsion_jax.cli import main\n"
        "rc = main()\n"
        "heavy = sorted(m for m in ('diffrax', 'matplotlib', 'optax', 'lineax') if m in sys.modules)\n"
        "print('HEAVY', heavy, rc)\n"
    )
    env = dict(os.environ, TORSION_JAX_CACHE_DIR=str(tmp_path / "jax"))
    env.pop("TORSION_JAX_NO_CACHE", None)
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "HEAVY [] 0" in res.stdout
    assert "RDU-1: 7 elastic modes" in res.stdout
    assert any((tmp_path / "jax").iterdir())  # the compiled programs went to the persistent cache


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    from torsion_jax.jaxcache import cache_dir

    monkeypatch.delenv("TORSION_JAX_CACHE_DIR", raising=False)
    monkeypatch.delenv("TORSION_JAX_NO_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache_dir() == tmp_path / "torsion-jax" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "torsion-jax" / "jax"
    monkeypatch.setenv("TORSION_JAX_CACHE_DIR", str(tmp_path / "elsewhere"))
    assert cache_dir() == tmp_path / "elsewhere"
    monkeypatch.setenv("TORSION_JAX_NO_CACHE", "1")
    assert cache_dir() is None
