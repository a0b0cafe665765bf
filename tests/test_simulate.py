"""The transient simulator against independent references: scipy's DOP853, energy conservation, the frequency-domain
PSD of the linear model, the static equilibrium, ramp tracking, no retrace, failure reporting."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.signal

import torsion_jax as tj
from torsion_jax import simulate as S
from torsion_jax.model import elements as el
from torsion_jax.model.drive_unit import TestBench

T_IN, RPM = 4.0, 1680.0


def _set(m, where, value):
    return eqx.tree_at(where, m, value, is_leaf=lambda x: x is None)


@pytest.fixture(scope="session")
def nonlinear(rdu1):
    """RDU-1 with every nonlinear element on (moderate values)."""
    m = _set(rdu1, lambda m: m.backlash, el.Backlash(mesh1=2e-5, mesh2=1.5e-5, smoothing_rel=0.02))
    m = _set(
        m,
        lambda m: m.mesh_variation,
        el.MeshVariation(mesh1_depth=0.15, mesh1_contact_ratio=1.6, mesh2_fourier_cos=[0.05, 0.01]),
    )
    m = _set(
        m,
        lambda m: m.freewheel_law,
        el.FreewheelLaw(
            kind="table", twist_rad=[0.0, 0.002, 0.004, 0.008, 0.016], torque_Nm=[0.0, 1.5, 4.0, 11.0, 30.0]
        ),
    )
    return _set(
        m,
        lambda m: m.torque_ripple,
        el.TorqueRipple(orders=[24.0, 8.0], amplitude_Nm=[0.02, 0.01], phase_rad=[0.0, 1.0]),
    )


def test_transient_matches_scipy_dop853(nonlinear):
    """Same vector field, deterministic excitation (TE, chain polygon, rotor order, ripple, all nonlinear laws)."""
    m = nonlinear
    dur, fs = 0.2, 5120.0
    ctx = S.make_context(m, T_IN, RPM, dur, noise=False)
    y0 = S.initial_state(m, T_IN, RPM)
    ts = jnp.arange(int(dur * fs)) / fs
    idx = tuple(range(16))
    sol = S.solve(m, ctx, y0, ts, idx, solver="auto", rtol=jnp.asarray(1e-11), atol=jnp.asarray(1e-13))
    assert sol.ok
    f = jax.jit(lambda t, y: S.vector_field(t, y, (m, ctx)))
    ref = scipy.integrate.solve_ivp(
        lambda t, y: np.asarray(f(t, y)),
        (0.0, float(ts[-1])),
        np.asarray(y0),
        method="DOP853",
        t_eval=np.asarray(ts),
        rtol=1e-10,
        atol=1e-12,
    )
    assert ref.success
    yr = ref.y.T
    ys = np.asarray(sol.ys)
    # speeds: relative to the speed of each DOF; the oscillating part too (relative to its own RMS)
    w_ref, w = yr[:, 8:], ys[:, 8:]
    rel = np.max(np.abs(w - w_ref)) / np.max(np.abs(w_ref))
    assert rel < 1e-6, rel
    fl = w_ref - w_ref.mean(axis=0)
    rel_fluct = np.max(np.abs(w - w_ref), axis=0) / np.sqrt(np.mean(fl**2, axis=0))
    assert np.max(rel_fluct) < 1e-4, rel_fluct
    # angles: relative to their range
    assert np.max(np.abs(ys[:, :8] - yr[:, :8])) / np.max(np.abs(yr[:, :8])) < 1e-6
    # the nonlinear elements were really on: mesh1 force varies with the stiffness variation
    assert float(jnp.std(sol.ys[:, 9])) > 0.0


def _energy(m, y):
    M, C, _ = tj.model_matrices(m)
    q, qd = y[..., :8], y[..., 8:]
    return 0.5 * jnp.einsum("...i,ij,...j->...", qd, M, qd) + 0.5 * jnp.einsum("...i,ij,...j->...", q, C, q)


def test_undamped_unforced_run_conserves_energy(rdu1):
    m = tj.set_params(rdu1, {f"damping.{e}": 0.0 for e in tj.ELEMENTS})
    ex = m.excitation
    m = eqx.tree_at(
        lambda m: (
            m.excitation.rotor_order1_torque_rel,
            m.excitation.transmission_error_mesh1_m,
            m.excitation.transmission_error_mesh2_m,
            m.excitation.chain_polygon_m,
        ),
        m,
        (
            0.0 * ex.rotor_order1_torque_rel,
            0.0 * ex.transmission_error_mesh1_m,
            0.0 * ex.transmission_error_mesh2_m,
            0.0 * ex.chain_polygon_m,
        ),
    )
    ctx = S.make_context(m, 0.0, RPM, 1.0, noise=False)  # T_in = 0: no load damping, no motor torque
    assert float(ctx.load_damping) == 0.0
    rng = np.random.default_rng(1)
    # elastic deflections and velocities of every DOF; the rigid part of the motion is a small share of the energy
    y0 = jnp.concatenate([jnp.asarray(1e-3 * rng.standard_normal(8)), jnp.asarray(rng.standard_normal(8))])
    ts = jnp.linspace(0.0, 1.0, 2001)
    sol = S.solve(m, ctx, y0, ts, tuple(range(16)), solver="dopri8", rtol=jnp.asarray(1e-12), atol=jnp.asarray(1e-12))
    assert sol.ok
    E = _energy(m, sol.ys)
    assert float(jnp.max(jnp.abs(E / E[0] - 1.0))) < 1e-8
    # ... and a spread-out state: the elastic part carries a real share of the energy
    M, C, _ = tj.model_matrices(m)
    assert float(0.5 * y0[:8] @ C @ y0[:8]) > 0.1 * float(E[0])


def test_noise_psd_matches_frequency_domain(rdu1):
    """Linear model, broadband motor noise only: Welch PSD vs |iω H(ω)|² S_T with H from M, C, D, b (numpy)."""
    ex = rdu1.excitation
    m = eqx.tree_at(
        lambda m: (
            m.excitation.rotor_order1_torque_rel,
            m.excitation.transmission_error_mesh1_m,
            m.excitation.transmission_error_mesh2_m,
            m.excitation.chain_polygon_m,
        ),
        rdu1,
        (
            0.0 * ex.rotor_order1_torque_rel,
            0.0 * ex.transmission_error_mesh1_m,
            0.0 * ex.transmission_error_mesh2_m,
            0.0 * ex.chain_polygon_m,
        ),
    )
    fs, dur = 20480.0, 3.0
    meas = S.simulate(m, T_IN, RPM, dur, sample_rate_hz=fs, seed=7, rtol=1e-7)
    nper = 2048
    f, P = scipy.signal.welch(meas.data, fs=fs, nperseg=nper, noverlap=nper // 2, window="hann", axis=0)
    M, C, _ = (np.asarray(a) for a in tj.model_matrices(m))
    b = float(tj.load_damping(m, T_IN, RPM * S.RPM))
    D = np.asarray(tj.damping_matrix(m, b))
    rms, bw = float(ex.motor_torque_noise_Nm), float(ex.noise_bandwidth_hz)
    band = (f >= 50.0) & (f <= 5000.0)
    e1 = np.zeros(8)
    e1[0] = 1.0
    for col, dof in ((0, 0), (1, 5)):
        H = np.array(
            [np.linalg.solve(C - (2 * np.pi * fk) ** 2 * M + 1j * 2 * np.pi * fk * D, e1)[dof] for fk in f[band]]
        )
        S_model = np.abs(1j * 2 * np.pi * f[band] * H) ** 2 * rms**2 / bw
        ratio = P[band, col] / S_model
        med = float(np.median(ratio))
        assert 0.8 < med < 1.25, (col, med)
        # and no band is systematically off: medians over each of 5 sub-bands within Welch scatter
        for chunk in np.array_split(ratio, 5):
            assert 0.7 < float(np.median(chunk)) < 1.4, (col, float(np.median(chunk)))


def test_static_equilibrium_balances_all_elements(nonlinear):
    for locked in (True, False):
        m = eqx.tree_at(lambda m: m.test_bench, nonlinear, TestBench(freewheel_locked=locked))
        q0 = S.static_equilibrium(m, T_IN)
        ctx = S.make_context(m, T_IN, RPM, 0.1, noise=False)
        G = float(tj.gear_ratio(m))
        f = S.internal_forces(m, 0.0, q0, jnp.zeros(8), ctx)
        f = f.at[0].add(T_IN).at[7].add(-T_IN * G)
        # residual torque small against the transmitted torques (T_in … T_in G)
        assert float(jnp.max(jnp.abs(f))) < 1e-9 * T_IN * G, f
        assert float(q0[0]) == 0.0
    # twists grow with load through the stiffening freewheel less than linearly
    q_lo, q_hi = S.static_equilibrium(nonlinear, 1.0), S.static_equilibrium(nonlinear, 4.0)
    tw_lo, tw_hi = float(q_lo[4] - q_lo[5]), float(q_hi[4] - q_hi[5])
    assert tw_hi < 4.0 * tw_lo


def test_steady_start_needs_no_long_settling(rdu1):
    """Started from the static equilibrium with (TE-consistent) rigid rotation, a deterministic run is close to its
    periodic steady state from the first samples on; a start from zero twist rings for many time constants."""
    m = rdu1
    fs, dur = 5120.0, 0.5
    ctx = S.make_context(m, T_IN, RPM, dur, noise=False)
    ts = jnp.arange(int(dur * fs)) / fs
    rtol, atol = jnp.asarray(1e-9), jnp.asarray(1e-11)
    naive = jnp.concatenate([jnp.zeros(8), RPM * S.RPM * S.rigid_mode(m)])
    out = {}
    for name, y0 in (("equilibrium", S.initial_state(m, T_IN, RPM)), ("naive", naive)):
        sol = S.solve(m, ctx, y0, ts, (8,), rtol=rtol, atol=atol)
        w = np.asarray(sol.ys[:, 0]).reshape(5, -1)  # five 0.1 s windows
        out[name] = (w.mean(axis=1), w.std(axis=1))
    mean, std = out["equilibrium"]
    steady = std[-2:].mean()  # the periodic response to TE, chain polygon and rotor order
    assert abs(std[0] / steady - 1.0) < 0.2
    np.testing.assert_allclose(mean, RPM * S.RPM, rtol=1e-3)
    assert out["naive"][1][0] > 20 * std[0]  # what the equilibrium start saves


def test_ramp_up_follows_the_speed_ramp(rdu1):
    lo, hi, dur = 1500.0, 1800.0, 0.5
    # deterministic excitation only: the tracking is checked to a fraction of an rpm (with motor noise the
    # low-frequency modes wander by several rpm)
    meas = S.simulate(rdu1, T_IN, (lo, hi), dur, sample_rate_hz=4096.0, noise=False)
    assert meas.run == "ramp" and meas.rotor_speed_rpm == (lo, hi)
    w = meas.channel("rotor_speed") / S.RPM
    t = meas.time
    slope, icpt = np.polyfit(t, w, 1)
    np.testing.assert_allclose(slope, (hi - lo) / dur, rtol=0.03)
    np.testing.assert_allclose(icpt, lo, rtol=2e-3)
    # the speed averaged over 50 ms (vibration averaged out) stays on the reference once the ramp's onset (a step in
    # acceleration, which rings the 16 Hz freewheel mode by about α/ω_n ≈ 5 rpm) has decayed
    k = 205
    avg = np.convolve(w, np.ones(k) / k, mode="valid")
    ref = lo + (hi - lo) * np.convolve(t, np.ones(k) / k, mode="valid") / dur
    later = np.convolve(t, np.ones(k) / k, mode="valid") > 0.2
    # what is left is the periodic response to TE and chain polygon at 36–53 Hz (±2 rpm), no lag
    assert np.max(np.abs(avg - ref)[later]) < 2.5e-3 * hi
    assert abs(np.mean((avg - ref)[later])) < 0.5
    assert np.max(np.abs(avg - ref)) < 5e-3 * hi
    # the driveshaft follows through the two gear stages
    s2 = float(tj.model.drive_unit.rigid_mode(rdu1)[5])
    np.testing.assert_allclose(np.mean(meas.channel("driveshaft_speed")[-k:]) / S.RPM, s2 * avg[-1], rtol=3e-3)


def test_compiled_once_across_parameter_values(nonlinear):
    fn = eqx.filter_jit(eqx.debug.assert_max_traces(S._solve_impl, max_traces=1))
    ts = jnp.arange(256) / 5120.0
    for k_scale, torque, rpm, seed, rtol in ((1.0, 4.0, 1680.0, 0, 1e-6), (1.3, 2.0, 2400.0, 5, 1e-7)):
        m = tj.set_params(nonlinear, {"stiffness.mesh1": 8e6 * k_scale, "inertia.rotor": 1.5e-4 * k_scale})
        m = eqx.tree_at(lambda m: m.backlash.mesh1, m, jnp.asarray(2e-5 * k_scale))
        ctx = S.make_context(m, torque, rpm, 0.05, seed=seed)
        y0 = S.initial_state(m, torque, rpm)
        sol = fn(m, ctx, y0, ts, (8, 13), solver="dopri8", rtol=jnp.asarray(rtol), atol=jnp.asarray(rtol * 1e-2))
        assert sol.ok
    assert eqx.debug.get_num_traces(fn) == 1
    # and the library's own entry point: simulate twice with other values, one trace
    n0 = eqx.debug.get_num_traces(S._solve_traced)
    S.simulate(nonlinear, 4.0, 1680.0, 0.05, sample_rate_hz=5120.0, settle_s=0.01, seed=1)
    n1 = eqx.debug.get_num_traces(S._solve_traced)
    S.simulate(
        tj.set_params(nonlinear, {"stiffness.chain": 1.2e6}),
        3.0,
        2000.0,
        0.05,
        sample_rate_hz=5120.0,
        settle_s=0.01,
        seed=2,
        rtol=1e-6,
    )
    assert eqx.debug.get_num_traces(S._solve_traced) == n1 and n1 <= n0 + 1


def test_operating_points_with_other_settling_times_share_one_program(rdu1):
    """The automatic settling time differs with the load (here 0.12 s against 0.22 s); the default step budget, a
    static argument of diffrax, is rounded (`default_max_steps`), so both runs use one compiled program."""
    pts = ((4.0, 1680.0), (1.0, 1680.0))
    settle = [S.auto_settle_time(rdu1, T, n) for T, n in pts]
    assert settle[1] > 1.5 * settle[0]
    n0 = eqx.debug.get_num_traces(S._solve_traced)
    for T, n in pts:
        meas = S.simulate(rdu1, T, n, 0.05, sample_rate_hz=5120.0, seed=3)
        assert np.all(np.isfinite(meas.data))
    assert eqx.debug.get_num_traces(S._solve_traced) <= n0 + 1
    # the budget: 400 steps per simulated ms, at least 10,000, rounded up to 10,000·4^k
    assert [S.default_max_steps(s) for s in (0.0, 0.17, 0.265, 2.02, 4.0, 6.41)] == [
        10_000, 160_000, 160_000, 2_560_000, 2_560_000, 10_240_000]


def test_solve_program_has_no_host_callback(rdu1):
    """Output times checked on the host leave diffrax's checks of them (equinox host callbacks, which keep JAX from
    writing the program to its persistent cache) out of the program, with the same numbers (the same loop saving at
    the same times); traced times keep them; bad times are refused on the host with one sentence."""
    ctx = S.make_context(rdu1, T_IN, RPM, 0.01, settle_s=0.0, seed=1)
    y0 = S.initial_state(rdu1, T_IN, RPM)
    ts = jnp.arange(51) / 5120.0
    kw = dict(rtol=jnp.asarray(1e-7), atol=jnp.asarray(1e-9), max_steps=10_000)

    def hlo(checked):
        return S._solve_jit.lower(rdu1, ctx, y0, ts, (8,), ts_checked=checked, **kw).lowered.as_text()

    assert "callback" not in hlo(True)
    assert "callback" in hlo(False)  # the check this test makes can fail
    assert S.check_output_times(ts) is True
    # the program without diffrax's checks gives bitwise the numbers of the program with them
    a = S.solve(rdu1, ctx, y0, ts, (8,), **kw)
    b = S._solve_jit(rdu1, ctx, y0, ts, (8,), ts_checked=False, **kw)
    assert a.ok and int(a.num_steps) == int(b.num_steps) > 0
    np.testing.assert_array_equal(np.asarray(a.ys), np.asarray(b.ys))
    np.testing.assert_array_equal(np.asarray(a.ts), np.asarray(b.ts))
    with pytest.raises(ValueError, match="non-decreasing"):
        S.solve(rdu1, ctx, y0, ts[::-1], (8,), **kw)
    with pytest.raises(ValueError, match="expected ts.0. ≥ 0"):
        S.solve(rdu1, ctx, y0, ts - 0.001, (8,), **kw)
    with pytest.raises(ValueError, match="non-empty one-dimensional"):
        S.solve(rdu1, ctx, y0, ts[:0], (8,), **kw)


def test_solver_failure_is_reported_with_advice(rdu1):
    with pytest.raises(S.SimulationError, match="max_steps.*implicit"):
        S.simulate(rdu1, T_IN, RPM, 0.05, sample_rate_hz=5120.0, settle_s=0.0, max_steps=20)


@pytest.mark.slow  # Kvaerno5's compile alone takes ~15 s
def test_implicit_solver_agrees(rdu1):
    a = S.simulate(
        rdu1, T_IN, RPM, 0.03, sample_rate_hz=5120.0, settle_s=0.0, solver="kvaerno5", rtol=1e-8, noise=False
    )
    b = S.simulate(rdu1, T_IN, RPM, 0.03, sample_rate_hz=5120.0, settle_s=0.0, solver="dopri8", rtol=1e-10, noise=False)
    fl = b.data - b.data.mean(axis=0)
    assert np.max(np.abs(a.data - b.data)) < 1e-3 * np.max(np.abs(fl)) + 1e-9


def test_bad_operating_point_is_input_error(rdu1):
    for kw in (
        dict(motor_torque_Nm=-1.0),
        dict(rotor_speed_rpm=0.0),
        dict(duration_s=0.0),
        dict(rotor_speed_rpm=(1000.0, float("nan"))),
    ):
        args = dict(motor_torque_Nm=T_IN, rotor_speed_rpm=RPM, duration_s=0.1) | kw
        with pytest.raises(tj.InputError):
            S.simulate(rdu1, **args)


def test_batched_solve_matches_individual_solves(nonlinear):
    """B operating points as one system (vmapped field, shared step, worst-member norm) = B separate solves."""
    ts = jnp.arange(256) / 5120.0
    ops = ((4.0, 1680.0, 0), (2.0, 2400.0, 5), (1.0, 1200.0, 9))
    ctxs = [S.make_context(nonlinear, a, b, 0.05, seed=s) for a, b, s in ops]
    y0s = [S.initial_state(nonlinear, a, b) for a, b, _ in ops]
    kw = dict(solver="dopri8", rtol=jnp.asarray(1e-7), atol=jnp.asarray(1e-9))
    bsol = S.solve_batch(nonlinear, S.stack_contexts(ctxs), jnp.stack(y0s), ts, (8, 13), **kw)
    assert bsol.ok and bsol.ys.shape == (3, 256, 2)
    for i, (c, y) in enumerate(zip(ctxs, y0s, strict=True)):
        one = S.solve(nonlinear, c, y, ts, (8, 13), **kw)
        ref = np.asarray(one.ys)
        fl = np.sqrt(np.mean((ref - ref.mean(axis=0)) ** 2, axis=0))
        # both within their tolerance of the exact solution: far below the vibration level
        assert np.max(np.abs(np.asarray(bsol.ys[i]) - ref) / fl) < 1e-3


def test_simulate_uses_diffrax_and_equinox_by_their_public_api():
    """No private module or name of diffrax, equinox or JAX is imported or read by simulate.py (a private one may
    change with any release), and no module is replaced at run time (`sys.modules`)."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(S))
    aliases = {"diffrax", "eqx", "equinox", "jax", "jnp"}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in ("diffrax", "equinox"):
            found.append(f"from {node.module} import ...")
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if a.name.split(".")[0] in ("diffrax", "equinox", "sys")
                      and (a.name.count(".") or a.name == "sys")]
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases:
            if node.attr.startswith("_"):
                found.append(f"{node.value.id}.{node.attr}")
    assert not found, found
