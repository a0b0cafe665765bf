"""Design sweeps: batched results equal the single-design functions, chunking/sharding/resume change nothing,
margins and crossings against hand-computed cases, sampling properties, validation and the CLI."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import torsion_jax as tj
from torsion_jax import sweep as sw
from torsion_jax.cli import main as cli_main
from torsion_jax.errors import InputError
from torsion_jax.model.orders import excitation_orders

SPECS = ["stiffness.mesh1=5e6:1.2e7", "inertia.rotor=1e-4:2.5e-4:log", "stiffness.freewheel=600:1600",
         "radius.wheel1=0.0265:0.027"]
RPM = (900.0, 2600.0)


@pytest.fixture(scope="session")
def ranges(rdu1):
    return sw.parse_param_ranges(SPECS, rdu1)


@pytest.fixture(scope="session")
def swept(rdu1, ranges):
    """A 96-design LHS sweep in one chunk (reference for the chunked / sharded / resumed runs)."""
    table, summary = sw.sweep(rdu1, ranges, 96, method="lhs", seed=3, rpm=RPM, chunk=96)
    return table, summary


def _margin_loop(freq, orders, rpm):
    """Independent reference: plain Python over modes and orders (docs/formats.md §4 definition)."""
    lo, hi = rpm[0] / 60.0, rpm[1] / 60.0
    best = np.inf
    per_mode = []
    for f in freq:
        mm = np.inf
        for o in orders:
            a, b = o.order * lo, o.order * hi
            d = 0.0 if a <= f <= b else min(abs(f - a), abs(f - b))
            mm = min(mm, 100.0 * d / f)
        per_mode.append(mm)
        best = min(best, mm)
    return best, per_mode


def test_swept_designs_equal_single_design_functions(rdu1, ranges, swept):
    table, _ = swept
    names = [r.name for r in ranges]
    sens_names = tj.param_names(rdu1, ("inertia", "stiffness"))
    orders = excitation_orders(rdu1)
    for i in (0, 17, 58, 95):
        mdl = tj.set_params(rdu1, {n: table[n][i] for n in names})
        f = np.asarray(tj.frequencies_hz(mdl))
        s = np.asarray(tj.sensitivity_closed_form(mdl, sens_names))
        got_f = np.array([table[f"f{k + 1}_hz"][i] for k in range(7)])
        np.testing.assert_allclose(got_f, f, rtol=1e-10, atol=0)
        got_s = np.array([[table[f"dlnf{k + 1}/dln[{p}]"][i] for p in sens_names] for k in range(7)])
        np.testing.assert_allclose(got_s, s, rtol=1e-10, atol=1e-10)
        best, per_mode = _margin_loop(f, orders, RPM)
        assert table["min_margin_pct"][i] == pytest.approx(best, rel=1e-10, abs=1e-10)
        np.testing.assert_allclose([table[f"margin{k + 1}_pct"][i] for k in range(7)], per_mode, rtol=1e-10,
                                   atol=1e-10)


def test_fast_path_without_tracking_equals_single_design_functions(rdu1):
    """track=False takes `batched.batched_modes` (the fast formulation, no shapes): same numbers as modal.py.

    All 15 inertias and stiffnesses vary within ±25 %, so the designs cover near-coincident modes too."""
    names = tj.param_names(rdu1, ("inertia", "stiffness"))
    nominal = [float(tj.get_param(rdu1, n)) for n in names]
    r = [sw.ParamRange(n, 0.75 * v, 1.25 * v) for n, v in zip(names, nominal, strict=True)]
    table, _ = sw.sweep(rdu1, r, 64, method="random", seed=0, rpm=RPM, chunk=64, track=False)
    for i in range(0, 64, 7):
        mdl = tj.set_params(rdu1, {n: table[n][i] for n in names})
        m = tj.modes(mdl)
        s = np.asarray(tj.sensitivity_closed_form(mdl, names, m))
        np.testing.assert_allclose([table[f"f{k + 1}_hz"][i] for k in range(7)], np.asarray(m.frequency_hz),
                                   rtol=1e-10)
        got = np.array([[table[f"dlnf{k + 1}/dln[{p}]"][i] for p in names] for k in range(7)])
        np.testing.assert_allclose(got, s, rtol=1e-10, atol=1e-10, err_msg=f"design {i}")


def test_generic_path_equals_batched_8dof_path(rdu1, ranges, swept):
    """The vmap-of-modal.modes path (used for extended models) gives the batched path's numbers."""
    table, _ = swept
    vals = np.stack([table[r.name][:24] for r in ranges], axis=1)
    cfg = sw.SweepConfig(tuple(r.name for r in ranges), RPM, path="generic")
    gen = sw.DesignEvaluator(rdu1, cfg)(vals)
    for k in ["min_margin_pct"] + [f"f{i}_hz" for i in range(1, 8)] + [f"mode{i}_hz" for i in range(1, 8)]:
        np.testing.assert_allclose(gen[k], table[k][:24], rtol=1e-10, atol=1e-10, err_msg=k)
    np.testing.assert_allclose(gen["dlnf3/dln[stiffness.mesh1]"], table["dlnf3/dln[stiffness.mesh1]"][:24],
                               rtol=1e-9, atol=1e-10)


def test_chunked_equals_unchunked(rdu1, ranges, swept):
    table, _ = swept
    chunked, _ = sw.sweep(rdu1, ranges, 96, method="lhs", seed=3, rpm=RPM, chunk=25)
    for k in table:
        if table[k].dtype == object:
            assert list(chunked[k]) == list(table[k]), k
        else:
            np.testing.assert_array_equal(chunked[k], table[k], err_msg=k)


def test_hand_computed_crossings():
    # orders 2 and 3 over a rotor speed of 10–30 rev/s: lines span [20, 60] Hz and [30, 90] Hz
    f = np.array([[100.0, 50.0, 15.0]])
    pct, mode, nearest, mn, ncross = (np.asarray(x) for x in sw.resonance_margins(f, [2.0, 3.0], 10.0, 30.0))
    np.testing.assert_allclose(pct[0], [[40.0, 10.0], [0.0, 0.0], [100 * 5 / 15, 100 * 15 / 15]], rtol=1e-14)
    np.testing.assert_allclose(mode[0], [10.0, 0.0, 100 / 3], rtol=1e-14)
    assert nearest[0].tolist() == [1, 0, 0]
    assert mn[0] == 0.0 and ncross[0] == 2
    # mode at 50 Hz crosses order 2 at 1500 rpm and order 3 at 1000 rpm; not order 1 (3000 rpm > 1800)
    assert sw.crossing_speeds_rpm(50.0, 2.0, 600.0, 1800.0) == pytest.approx(1500.0)
    assert sw.crossing_speeds_rpm(50.0, 3.0, 600.0, 1800.0) == pytest.approx(1000.0)
    assert sw.crossing_speeds_rpm(50.0, 1.0, 600.0, 1800.0) is None


def test_crossing_on_a_two_inertia_design(rdu1):
    """A two-inertia chain f = √(k(J1+J2)/(J1J2))/2π against rotor order 1 decided by hand."""
    J1, J2, k = 1e-3, 3e-3, 400.0
    f = np.sqrt(k * (J1 + J2) / (J1 * J2)) / (2 * np.pi)  # 115.9 Hz
    # order 1 at 2000–6000 rpm spans 33.3–100 Hz: margin (f − 100)/f; at 6000–7200 rpm (100–120 Hz) it crosses
    _, _, _, mn, nc = sw.resonance_margins(np.array([[f]]), [1.0], 2000 / 60, 6000 / 60)
    assert float(mn[0]) == pytest.approx(100 * (f - 100.0) / f, rel=1e-12)
    _, _, _, mn, nc = sw.resonance_margins(np.array([[f]]), [1.0], 6000 / 60, 7200 / 60)
    assert float(mn[0]) == 0.0 and int(nc[0]) == 1


def test_sharded_equals_single_device(tmp_path, ranges, swept):
    """Same sweep on 4 (virtual CPU) devices, in a subprocess, against the single-device run of this process."""
    table, _ = swept
    out = tmp_path / "sharded.npz"
    code = textwrap.dedent(f"""
        import numpy as np, jax, torsion_jax as tj
        from torsion_jax import sweep as sw
        assert len(jax.devices()) == 4, jax.devices()
        m = tj.load_design("rdu1")
        r = sw.parse_param_ranges({SPECS!r}, m)
        t4, s4 = sw.sweep(m, r, 96, method="lhs", seed=3, rpm={RPM!r}, chunk=30)   # 30 → padded to 32 per chunk
        t1, _ = sw.sweep(m, r, 96, method="lhs", seed=3, rpm={RPM!r}, chunk=30, devices=jax.devices()[:1])
        assert s4["devices"] == 4
        np.savez({str(out)!r}, **{{k: v for k, v in t4.items() if v.dtype != object}},
                 **{{"one__" + k: v for k, v in t1.items() if v.dtype != object}})
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    got = np.load(out)
    for k in table:
        if table[k].dtype == object:
            continue
        np.testing.assert_allclose(got[k], got["one__" + k], rtol=1e-12, atol=1e-12, err_msg=k)
        np.testing.assert_allclose(got[k], table[k], rtol=1e-12, atol=1e-12, err_msg=k)


def test_replicated_inputs_give_the_same_numbers(rdu1, ranges, swept):
    """The multi-host input path (the nominal model as global arrays replicated on the mesh) changes no number."""
    table, _ = swept
    names = tuple(r.name for r in ranges)
    vals = np.stack([table[n][:8] for n in names], axis=1)
    ev = sw.get_evaluator(rdu1, sw.SweepConfig(names, RPM))
    mesh = sw.design_mesh()
    here = ev.raw(vals)
    there = ev.raw(vals, sw.devices.replicate_on_mesh(ev.inputs, mesh))
    for k in here:
        np.testing.assert_array_equal(np.asarray(there[k]), np.asarray(here[k]), err_msg=k)


def test_resume_skips_finished_chunks(tmp_path, rdu1, ranges, swept, monkeypatch):
    table, _ = swept
    out = tmp_path / "run"
    real = sw.evaluate_sharded
    calls = {"n": 0}

    def failing(*a, **k):
        if calls["n"] == 2:
            raise KeyboardInterrupt
        calls["n"] += 1
        return real(*a, **k)

    monkeypatch.setattr(sw.run, "evaluate_sharded", failing)  # where `sweep` looks it up
    with pytest.raises(KeyboardInterrupt):
        sw.sweep(rdu1, ranges, 96, method="lhs", seed=3, rpm=RPM, chunk=20, out=out)
    assert not (out / "sweep.parquet").exists()
    assert len(list((out / ".sweep-chunks").glob("chunk_*.parquet"))) == 2
    counting = {"n": 0}

    def counted(*a, **k):
        counting["n"] += 1
        return real(*a, **k)

    monkeypatch.setattr(sw.run, "evaluate_sharded", counted)
    path, summary = sw.sweep(rdu1, ranges, 96, method="lhs", seed=3, rpm=RPM, chunk=20, out=out)
    assert counting["n"] == 5 - 2 and summary["resumed_chunks"] == 2
    df = sw.read_table(path)
    assert len(df) == 96
    for k in ("f1_hz", "f4_hz", "min_margin_pct", "stiffness.mesh1", "dlnf2/dln[stiffness.chain]"):
        np.testing.assert_array_equal(df[k].to_numpy(), table[k], err_msg=k)
    assert df["critical_order"].tolist() == list(table["critical_order"])
    # complete: a third run computes nothing
    path2, s2 = sw.sweep(rdu1, ranges, 96, method="lhs", seed=3, rpm=RPM, chunk=20, out=out)
    assert counting["n"] == 3 and s2["args_hash"] == summary["args_hash"]
    # other arguments, same folder: refused, nothing changed
    before = (out / "sweep.parquet").read_bytes()
    with pytest.raises(InputError, match="other arguments"):
        sw.sweep(rdu1, ranges, 96, method="lhs", seed=4, rpm=RPM, chunk=20, out=out)
    assert (out / "sweep.parquet").read_bytes() == before


def test_lhs_is_latin_and_feistel_is_a_bijection():
    for n in (1, 7, 100, 1000, 4097):
        p = sw.feistel_permutation(np.arange(n), n, key=11)
        assert sorted(p.tolist()) == list(range(n))
    u = sw.sample_unit("lhs", 500, 3, seed=5, start=0, stop=500)
    for d in range(3):
        assert sorted(np.floor(u[:, d] * 500).astype(int).tolist()) == list(range(500))
    # a window of the same sweep is the same rows
    np.testing.assert_array_equal(sw.sample_unit("lhs", 500, 3, seed=5, start=123, stop=321), u[123:321])
    r = sw.sample_unit("random", 500, 3, seed=5, start=0, stop=500)
    assert 0.0 <= r.min() and r.max() < 1.0 and abs(r.mean() - 0.5) < 0.05


def test_grid_and_log_scale(rdu1):
    r = sw.parse_param_ranges(["stiffness.chain=1e5:1e7:log", "inertia.sprocket=0.01:0.03"], rdu1)
    v = sw.sample_designs(r, 9, "grid")
    np.testing.assert_allclose(sorted(set(v[:, 0])), [1e5, 1e6, 1e7], rtol=1e-12)
    np.testing.assert_allclose(sorted(set(v[:, 1])), [0.01, 0.02, 0.03], rtol=1e-12)
    with pytest.raises(InputError, match="not a full grid"):
        sw.sample_designs(r, 10, "grid")


def test_mac_tracking_recovers_a_permutation():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(8, 8)))
    ref = q[:, :7]
    perm = np.array([1, 0, 2, 4, 3, 6, 5])
    y = ref[:, perm] * np.array([1, -1, 1, 1, -1, 1, 1.0])
    p, mac = sw.mac_tracking(ref, y[None])
    # design mode p[j] is reference mode j
    assert np.asarray(p)[0][perm].tolist() == list(range(7))
    np.testing.assert_allclose(np.asarray(mac), 1.0, rtol=1e-12)


@pytest.mark.parametrize(
    "spec, match",
    [
        ("stiffness.mesh9=1:2", "not a parameter"),
        ("stiffness.mesh1=2e6", "not LO:HI"),
        ("stiffness.mesh1=3e6:2e6", "LO < HI"),
        ("stiffness.mesh1=-1:2e6", "positive"),
        ("stiffness.mesh1=a:2e6", "expected a number"),
        ("stiffness.mesh1=1:nan", "finite"),
        ("mesh1=1:2", "not a parameter"),
        ("radius.wheel1=0.02:0.03", "teeth ratio"),
        ("stiffness.mesh1", "NAME=LO:HI"),
    ],
)
def test_bad_ranges_raise_input_error(rdu1, spec, match):
    with pytest.raises(InputError, match=match):
        sw.parse_param_ranges([spec], rdu1)


def test_cli_sweep_writes_table_and_summary(tmp_path):
    out = tmp_path / "sw"
    rc = cli_main(["sweep", "rdu1", "--param", "stiffness.mesh1=6e6:1e7", "--param", "stiffness.chain=5e5:2e6",
                   "--samples", "40", "--rpm", "1000:2500", "--chunk", "16", "--out", str(out)])
    assert rc == 0
    import pandas as pd

    df = pd.read_parquet(out / "sweep.parquet")
    s = json.loads((out / "summary.json").read_text())
    assert s["schema"] == "torsion-jax/sweep/1" and s["designs"] == 40 == len(df)
    assert s["columns"] == list(df.columns)
    for c in ("stiffness.mesh1", "stiffness.chain", "f1_hz", "f7_hz", "min_margin_pct"):
        assert c in df.columns
    assert df["stiffness.mesh1"].between(6e6, 1e7).all()
    assert (np.diff(df[[f"f{i}_hz" for i in range(1, 8)]].to_numpy(), axis=1) > 0).all()
    assert s["rpm_range"] == [1000.0, 2500.0]


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--param", "stiffness.nope=1:2", "--samples", "4"], "stiffness.nope"),
        (["--param", "stiffness.mesh1=1:2", "--samples", "0"], "--samples"),
        (["--param", "stiffness.mesh1=1:2", "--samples", "4", "--rpm", "3000:1000"], "--rpm"),
        (["--param", "stiffness.mesh1=1:2", "--samples", "5", "--method", "grid", "--param",
          "stiffness.chain=1:2"], "full grid"),
    ],
)
def test_cli_bad_input_exit_2_no_output(tmp_path, capsys, argv, match):
    out = tmp_path / "bad"
    rc = cli_main(["sweep", "rdu1", *argv, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and match in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_csv_fallback_without_pyarrow(tmp_path, rdu1, monkeypatch):
    monkeypatch.setenv("TORSION_JAX_NO_PYARROW", "1")
    r = sw.parse_param_ranges(["stiffness.mesh2=5e7:2e8"], rdu1)
    path, s = sw.sweep(rdu1, r, 12, method="random", seed=1, rpm=RPM, chunk=5, out=tmp_path / "c")
    assert path.name == "sweep.csv" and s["table"] == "sweep.csv"
    df = sw.read_table(tmp_path / "c")
    mem, _ = sw.sweep(rdu1, r, 12, method="random", seed=1, rpm=RPM, chunk=12)
    np.testing.assert_allclose(df["f3_hz"].to_numpy(), mem["f3_hz"], rtol=1e-15)
    assert df["critical_order"].tolist() == list(mem["critical_order"])


def test_extended_model_sweep_equals_single_design(rdu1):
    """The generic path on the eMBD model (lateral bearing DOFs): a swept design equals `frequencies_hz`."""
    embd = pytest.importorskip("torsion_jax.model.embd")
    x = embd.build_extended(rdu1)
    r = sw.parse_param_ranges(["stiffness.mesh1=6e6:1e7", "bearings.pinion1_stiffness=1e7:1e8:log"], x)
    table, s = sw.sweep(x, r, 6, method="random", seed=2, rpm=RPM, chunk=6, track=False)
    n_modes = len(s["nominal_frequencies_hz"])
    assert n_modes > 7  # the lateral DOFs add modes
    for i in (0, 5):
        mdl = tj.set_params(x, {n.name: table[n.name][i] for n in r})
        f = np.asarray(tj.frequencies_hz(mdl))
        np.testing.assert_allclose([table[f"f{k + 1}_hz"][i] for k in range(n_modes)], f, rtol=1e-10)
        best, _ = _margin_loop(f, excitation_orders(x), RPM)
        assert table["min_margin_pct"][i] == pytest.approx(best, rel=1e-10, abs=1e-10)


def test_margin_improvements_are_exact_and_ranked(rdu1):
    base, changes = sw.margin_improvements(rdu1, RPM, top=5)
    assert len(changes) == 5 and len({c["parameter"] for c in changes}) == 5
    scores = [c["score_pct"] for c in changes]
    assert scores == sorted(scores, reverse=True)
    orders = excitation_orders(rdu1)
    for c in changes:
        p = float(tj.get_param(rdu1, c["parameter"]))
        f = np.asarray(tj.frequencies_hz(tj.set_params(rdu1, {c["parameter"]: p * c["factor"]})))
        best, per_mode = _margin_loop(f, orders, RPM)
        np.testing.assert_allclose(c["mode_margin_pct"], per_mode, rtol=1e-10, atol=1e-10)
        assert c["score_pct"] == pytest.approx(np.minimum(per_mode, sw.MARGIN_CAP_PCT).sum(), rel=1e-12)
        assert c["gain_pct"] == pytest.approx(c["score_pct"] - base["score_pct"], rel=1e-12, abs=1e-12)
    _, per0 = _margin_loop(np.asarray(tj.frequencies_hz(rdu1)), orders, RPM)
    assert base["score_pct"] == pytest.approx(np.minimum(per0, sw.MARGIN_CAP_PCT).sum(), rel=1e-12)


def test_response_levels_equal_single_design_psd(rdu1):
    freqresp = pytest.importorskip("torsion_jax.freqresp")
    r = sw.parse_param_ranges(["stiffness.chain=6e5:1.4e6"], rdu1)
    table, _ = sw.sweep(rdu1, r, 2, method="random", seed=0, rpm=RPM, chunk=2, operating_points=[(4.0, 1680.0)],
                        sensitivities=False, track=False)
    f = sw.response_grid_hz()
    for i in range(2):
        mdl = tj.set_params(rdu1, {"stiffness.chain": table["stiffness.chain"][i]})
        S = np.asarray(freqresp.response_psd(mdl, 4.0, 1680.0, f, dofs=("rotor", "driveshaft")))
        lv = 10 * np.log10(S.sum(axis=0) * (f[1] - f[0]))
        np.testing.assert_allclose([table["op1_rotor_rms_db"][i], table["op1_driveshaft_rms_db"][i]], lv,
                                   rtol=1e-10, atol=1e-10)


@pytest.mark.slow
def test_sensitivity_report_study(tmp_path, rdu1):
    """studies/sensitivity_report.py: the crossings it reports are the hand-computable ones f_i/k ∈ speed range."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = tmp_path / "rep"
    res = subprocess.run([sys.executable, os.path.join(root, "studies", "sensitivity_report.py"), "rdu1", "--out",
                          str(out), "--rpm", "900:2600", "--samples", "64"], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    f = np.asarray(tj.frequencies_hz(rdu1))
    expected = sorted((i + 1, o.name) for i, fi in enumerate(f) for o in excitation_orders(rdu1)
                      if 900 <= 60 * fi / o.order <= 2600)
    assert sorted((c["mode"], c["order"]) for c in rep["crossings"]) == expected
    assert len(rep["margin_changes"]["changes"]) == 5
    for png in ("campbell.png", "sensitivities.png", "tolerance_histograms.png", "sobol.png", "margin_changes.png"):
        assert (out / png).stat().st_size > 10_000
    md = (out / "report.md").read_text()
    assert "![Campbell diagram](campbell.png)" in md and "five design changes" in md.lower()
    bad = subprocess.run([sys.executable, os.path.join(root, "studies", "sensitivity_report.py"), "rdu1", "--out",
                          str(tmp_path / "bad"), "--rpm", "3000:100"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "--rpm" in bad.stderr and not (tmp_path / "bad").exists()


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(
    f=st.lists(st.floats(1.0, 1e4), min_size=1, max_size=6),
    orders=st.lists(st.floats(0.05, 80.0), min_size=1, max_size=8),
    lo_rpm=st.floats(60.0, 6000.0),
    span=st.floats(0.0, 3.0),
)
def test_margins_property_against_loop_and_crossings(f, orders, lo_rpm, span):
    """Both margin kernels (the public one and the evaluator's running minimum) equal the plain loop, and
    min_margin is 0 exactly when some mode has a crossing speed in the range."""
    hi_rpm = lo_rpm * (1.0 + span)
    lo, hi = lo_rpm / 60.0, hi_rpm / 60.0
    fa = np.array([f])
    _, mode, nearest, mn, nc = (np.asarray(x) for x in sw.resonance_margins(fa, orders, lo, hi))
    lines = sw.order_lines_hz(np.array(orders), lo, hi)
    mode2, nearest2, mn2, nc2, crit2 = (np.asarray(x) for x in sw.margins_soa(fa.T, *lines))
    ords = [type("O", (), {"order": o})() for o in orders]
    best, per_mode = _margin_loop(f, ords, (lo_rpm, hi_rpm))
    np.testing.assert_allclose(mode[0], per_mode, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(mode2[:, 0], per_mode, rtol=1e-12, atol=1e-12)
    assert nearest2[:, 0].tolist() == nearest[0].tolist() and int(nc2[0]) == int(nc[0])
    assert mn[0] == pytest.approx(best, rel=1e-12, abs=1e-12)
    assert mn2[0] == pytest.approx(best, rel=1e-12, abs=1e-12)
    assert per_mode[int(crit2[0])] == pytest.approx(best, rel=1e-12, abs=1e-12)
    crossing = [sw.crossing_speeds_rpm(fi, o, lo_rpm, hi_rpm) for fi in f for o in orders]
    n_cross = sum(c is not None for c in crossing)
    assert int(nc[0]) == n_cross
    assert (mn[0] == 0.0) == (n_cross > 0)


def test_compiled_once_per_structure(rdu1, ranges):
    """All chunks (the last one padded), a second sweep over other ranges, another speed range and a design with
    other values (same structure) reuse one compiled program: the model's numbers are its arguments."""
    from torsion_jax.sweep import evaluate

    cache_size = evaluate._compiled._cache_size
    names = tuple(r.name for r in ranges)
    sw.sweep(rdu1, ranges, 50, method="random", seed=9, rpm=(1000.0, 2000.0), chunk=16, sensitivities=False)
    compiled = cache_size()
    assert compiled >= 1  # the sweep ran through the compiled evaluator (else the equalities below say nothing)
    other = [sw.ParamRange(r.name, r.lo, 0.5 * (r.lo + r.hi), r.log) for r in ranges]
    sw.sweep(rdu1, other, 40, method="lhs", seed=1, rpm=(800.0, 2600.0), chunk=16, sensitivities=False)
    changed = tj.set_params(rdu1, {"stiffness.chain": 1.3 * float(tj.get_param(rdu1, "stiffness.chain")),
                                   "inertia.sprocket": 0.7 * float(tj.get_param(rdu1, "inertia.sprocket"))})
    assert cache_size() == compiled
    sw.sweep(changed, ranges, 16, method="random", seed=9, rpm=(1000.0, 2000.0), chunk=16, sensitivities=False)
    assert cache_size() == compiled
    # the shared program computes each design's own numbers (unsharded input: one more entry, for its placement)
    vals = sw.sample_designs(ranges, 16, "random", seed=9)
    cfg = sw.SweepConfig(names, (1000.0, 2000.0), sensitivities=False)
    f_nominal = sw.get_evaluator(rdu1, cfg)(vals)["f1_hz"]
    f_changed = sw.get_evaluator(changed, cfg)(vals)["f1_hz"]
    assert cache_size() <= compiled + 1
    assert not np.array_equal(f_nominal, f_changed)
    mdl = tj.set_params(changed, {n: vals[3, j] for j, n in enumerate(names)})
    assert f_changed[3] == pytest.approx(float(tj.frequencies_hz(mdl)[0]), rel=1e-10)


def test_path_selects_the_formulation_and_fast_is_deprecated(rdu1, ranges, swept):
    """`path="8dof-eigh"` (the dense eigh reference) gives the batched path's numbers; the deprecated `fast=False`
    selects it with a warning; an unknown path or an 8-DOF path on the eMBD model is refused."""
    table, _ = swept
    names = tuple(r.name for r in ranges)
    vals = np.stack([table[n][:24] for n in names], axis=1)
    ref = sw.DesignEvaluator(rdu1, sw.SweepConfig(names, RPM, path="8dof-eigh"))
    assert ref.formulation == "8dof-eigh"
    got = ref(vals)
    for k in ["min_margin_pct"] + [f"f{i}_hz" for i in range(1, 8)] + [f"mode{i}_hz" for i in range(1, 8)]:
        np.testing.assert_allclose(got[k], table[k][:24], rtol=1e-10, atol=1e-10, err_msg=k)
    with pytest.warns(DeprecationWarning, match="fast"):
        cfg = sw.SweepConfig(names, RPM, fast=False)
    dep = sw.DesignEvaluator(rdu1, cfg)
    assert dep.formulation == "8dof-eigh"
    np.testing.assert_array_equal(dep(vals)["f3_hz"], got["f3_hz"])
    assert sw.DesignEvaluator(rdu1, sw.SweepConfig(names, RPM)).formulation == "8dof"
    with pytest.raises(ValueError, match="expected one of"):
        sw.SweepConfig(names, RPM, path="fast")
    embd = pytest.importorskip("torsion_jax.model.embd")
    x = embd.build_extended(rdu1)
    assert sw.DesignEvaluator(x, sw.SweepConfig(("stiffness.mesh1",), RPM, track=False)).formulation == "generic"
    with pytest.raises(ValueError, match="8-DOF chain"):
        sw.DesignEvaluator(x, sw.SweepConfig(("stiffness.mesh1",), RPM, path="8dof"))
