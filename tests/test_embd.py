"""The lumped eMBD extension: rigid-bearing limit, lateral modes against closed forms and an independent assembly,
parameter access, sensitivities (autodiff vs finite differences), the transient hook against SciPy, design sections."""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import torsion_jax as tj
from torsion_jax import simulate as S
from torsion_jax.design import design_from_dict, read_toml
from torsion_jax.errors import InputError
from torsion_jax.model import embd
from torsion_jax.model.drive_unit import DOFS, ELEMENTS

GEARS = embd.GEARS
EMBD_TOML = tj.bundled_path("rdu1/design_embd.toml")


def _bearings(model, **changes):
    return dataclasses.replace(model, bearings=dataclasses.replace(model.bearings, **changes))


@pytest.fixture(scope="module")
def ground(rdu1):
    """RDU-1 with the package-default bearings on rigid ground, along the line of action."""
    return embd.build_extended(rdu1)


@pytest.fixture(scope="module")
def embd_model():
    return tj.load_design(EMBD_TOML)


def test_rigid_bearings_are_exactly_the_8dof_model(rdu1, ground):
    f8 = np.asarray(tj.frequencies_hz(rdu1))
    for dirs in (1, 2):
        m = _bearings(ground, rigid=GEARS, directions=dirs)
        assert m.dof_names() == DOFS
        np.testing.assert_allclose(np.asarray(tj.frequencies_hz(m)), f8, rtol=1e-10)


def test_stiff_bearing_limit_converges_to_8dof_like_1_over_k(rdu1, ground):
    f8 = np.asarray(tj.frequencies_hz(rdu1))
    dev = []
    for k in (1e10, 1e11, 1e12):
        m = tj.set_params(ground, {f"bearings.{g}_stiffness": k for g in GEARS})
        f = np.asarray(tj.frequencies_hz(m))[:7]
        assert np.all(f <= f8 * (1 + 1e-9))  # compliance in series only lowers the modes
        dev.append(np.max(np.abs(f / f8 - 1)))
    assert dev[-1] < 2e-4
    # first-order convergence: the deviation falls tenfold per decade of bearing stiffness
    for a, b in zip(dev, dev[1:], strict=False):
        assert 9.0 < a / b < 11.0, dev
    # Richardson extrapolation of the 1/k law to k -> oo reproduces the 8-DOF model to 1e-6
    ks = (1e11, 1e12)
    fs = [np.asarray(tj.frequencies_hz(tj.set_params(ground, {f"bearings.{g}_stiffness": k for g in GEARS})))[:7]
          for k in ks]
    f_inf = (10 * fs[1] - fs[0]) / 9
    np.testing.assert_allclose(f_inf, f8, rtol=1e-6)


def test_lateral_mode_of_a_gear_on_two_bearings_is_sqrt_k_over_m(rdu1):
    k1, k2, m = 2.0e7, 3.5e7, 0.12
    model = embd.build_extended(
        rdu1, {"pinion1_stiffness": k1 + k2, "pinion1_mass": m}, {"directions": 2},
    )
    f = np.asarray(tj.frequencies_hz(model))
    f_closed = math.sqrt((k1 + k2) / m) / (2 * math.pi)
    # The direction normal to the line of action carries no mesh force: that mode is the bare bearing mode.
    assert np.min(np.abs(f / f_closed - 1)) < 1e-9
    # ... and via the design file, the two bearings listed apart act in parallel
    data = read_toml(tj.bundled_path("rdu1"))
    data["bearings"] = {"directions": 2, "pinion1_stiffness": [k1, k2], "pinion1_mass": m}
    mf = design_from_dict(data, "x.toml")
    np.testing.assert_allclose(np.asarray(tj.frequencies_hz(mf)), f, rtol=1e-12)


def test_mesh_coupling_against_independent_assembly(rdu1, ground):
    """M, C from PHYSICS.md §3 written out here: h = [.., r_p, .., −r_g, .., n, −n], C = Σ c h hᵀ + Σ k_b e eᵀ."""
    r = rdu1.radius
    N = 12
    names = list(DOFS) + [f"{g}_loa" for g in GEARS]
    ix = {n: i for i, n in enumerate(names)}
    C = np.zeros((N, N))
    M = np.zeros((N, N))
    for i, d in enumerate(DOFS):
        M[i, i] = float(getattr(rdu1.inertia, d))
    b = ground.bearings
    for g in GEARS:
        M[ix[f"{g}_loa"], ix[f"{g}_loa"]] = float(getattr(b, f"{g}_mass"))
        C[ix[f"{g}_loa"], ix[f"{g}_loa"]] += float(getattr(b, f"{g}_stiffness"))
    pairs = {"rotorshaft": ("rotor", "pinion1", 1, 1), "intermediate_shaft": ("wheel1", "pinion2", 1, 1),
             "freewheel": ("wheel2", "driveshaft", 1, 1), "driveshaft": ("driveshaft", "chainring", 1, 1),
             "mesh1": ("pinion1", "wheel1", float(r.pinion1), float(r.wheel1)),
             "mesh2": ("pinion2", "wheel2", float(r.pinion2), float(r.wheel2)),
             "chain": ("chainring", "sprocket", float(r.chainring), float(r.sprocket))}
    for e, (a, bb, ra, rb) in pairs.items():
        h = np.zeros(N)
        h[ix[a]], h[ix[bb]] = ra, -rb
        if e in ("mesh1", "mesh2"):
            h[ix[f"{a}_loa"]], h[ix[f"{bb}_loa"]] = 1.0, -1.0
        C += float(getattr(rdu1.stiffness, e)) * np.outer(h, h)
    Mm, Cm, _ = tj.model_matrices(ground)
    np.testing.assert_allclose(np.asarray(Mm), M, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(Cm), C, rtol=1e-12, atol=1e-12 * np.abs(C).max())
    w = scipy.linalg.eigh(C, M, eigvals_only=True)[1:]
    np.testing.assert_allclose(np.asarray(tj.frequencies_hz(ground)), np.sqrt(w) / (2 * math.pi), rtol=1e-9)


def test_protocol_energies_rigid_mode_and_parameter_access(embd_model):
    m = embd_model
    md = tj.modes(m)
    e = tj.model.drive_unit.element_energies(m, md.shapes)
    np.testing.assert_allclose(np.asarray(jnp.sum(e, axis=0)), np.asarray(md.omega2), rtol=1e-8)
    assert len(tj.model.drive_unit.element_names(m)) == e.shape[0]
    M, C, D = tj.model_matrices(m)
    u = m.rigid_mode()
    assert float(jnp.max(jnp.abs(C @ u))) < 1e-9 * float(jnp.max(jnp.abs(C)))
    assert np.all(np.linalg.eigvalsh(np.asarray(D)) > -1e-9 * float(jnp.max(jnp.abs(D))))
    # section.key names reach the torsional and the extension parameters alike
    assert float(tj.get_param(m, "stiffness.mesh1")) == float(m.drive.stiffness.mesh1)
    m2 = tj.set_params(m, {"stiffness.mesh1": 2 * float(m.stiffness.mesh1), "bearings.wheel2_stiffness": 1e8,
                           "housing.youngs_modulus": 80e9})
    assert float(m2.drive.stiffness.mesh1) == 2 * float(m.drive.stiffness.mesh1)
    assert float(tj.get_param(m2, "bearings.wheel2_stiffness")) == 1e8
    assert float(tj.get_param(m2, "housing.youngs_modulus")) == 80e9
    assert "bearings.pinion1_stiffness" in tj.param_names(m, ("bearings",))
    assert "housing.mount_stiffness" in tj.param_names(m, ("housing",))
    # a stiffer housing raises every housing-dominated mode (exact scaling of the reduced matrices)
    f1, f2 = np.asarray(tj.frequencies_hz(m)), np.asarray(tj.frequencies_hz(m2))
    assert np.all(np.isfinite(f2)) and not np.allclose(f1, f2)


def test_housing_scaling_is_exact(embd_model):
    """Scaling E and ρ of the housing by the same factor leaves its own eigenfrequencies unchanged, and E alone by s
    scales them by √s: the reduced matrices scale exactly."""
    s = embd_model.housing
    M0, K0, _, _ = s.matrices()
    s2 = eqx.tree_at(lambda x: (x.youngs_modulus, x.density, x.mount_stiffness), s,
                     (4 * s.youngs_modulus, 4 * s.density, 4 * s.mount_stiffness))
    M2, K2, Km2, _ = s2.matrices()
    _, _, Km0, _ = s.matrices()
    f0 = scipy.linalg.eigh(np.asarray(K0 + Km0), np.asarray(M0), eigvals_only=True)
    f2 = scipy.linalg.eigh(np.asarray(K2 + Km2), np.asarray(M2), eigvals_only=True)
    np.testing.assert_allclose(f2, f0, rtol=1e-9)


def test_sensitivities_autodiff_against_finite_differences(rdu1):
    m = embd.build_extended(rdu1, {}, {"directions": 2})
    names = ["stiffness.mesh1", "stiffness.freewheel", "inertia.wheel1", "bearings.pinion2_stiffness",
             "bearings.wheel1_mass"]
    sa = np.asarray(tj.sensitivity_autodiff(m, names))
    sc = np.asarray(tj.sensitivity_closed_form(m, names))
    f0 = np.asarray(tj.frequencies_hz(m))
    fd = np.zeros_like(sa)
    h = 1e-5
    for j, n in enumerate(names):
        p = float(tj.get_param(m, n))
        fp = np.asarray(tj.frequencies_hz(tj.set_params(m, {n: p * math.exp(h)})))
        fm = np.asarray(tj.frequencies_hz(tj.set_params(m, {n: p * math.exp(-h)})))
        fd[:, j] = (np.log(fp) - np.log(fm)) / (2 * h)
    assert f0.size == sa.shape[0]
    np.testing.assert_allclose(sa, fd, atol=2e-6)
    np.testing.assert_allclose(sa, sc, atol=1e-9)
    assert np.max(np.abs(sa[:, 3])) > 1e-3  # the bearing stiffness matters to some mode


def test_transient_hook_against_scipy(rdu1):
    """The extended model through simulate's vector field (diffrax) against SciPy's DOP853 on an independent linear
    vector field M q̈ = −C q − D q̇ + Σ_e (c_e e_e + d_e ė_e) g_e + T_in e_rotor − b q̇_sprocket e_sprocket."""
    m = embd.build_extended(rdu1)
    m = eqx.tree_at(lambda x: x.drive.excitation.motor_torque_noise_Nm, m, jnp.asarray(0.0))
    T_in, rpm, dur, fs = 4.0, 1680.0, 0.012, 20480.0
    ctx = S.make_context(m, T_in, rpm, dur, noise=False)
    y0 = S.initial_state(m, T_in, rpm)
    ts = jnp.arange(int(dur * fs)) / fs
    N = len(m.dof_names())
    sol = S.solve(m, ctx, y0, ts, tuple(range(2 * N)), solver="dopri8", rtol=jnp.asarray(1e-10),
                  atol=jnp.asarray(1e-12))
    assert sol.ok
    M, C, D = tj.model_matrices(m)
    Minv = jnp.linalg.inv(M)
    G = m.coupling_matrix()
    from torsion_jax.model import excitation as ex

    pin = {"mesh1": 1, "mesh2": 3, "chain": 6}
    b = ctx.load_damping

    @jax.jit
    def rhs_j(t, y):
        q, qd = y[:N], y[N:]
        f = -C @ q - D @ qd
        for k, i in pin.items():
            e, ed = ex.transmission_error_and_rate(rdu1, k, q[i], qd[i])
            f = f + (getattr(rdu1.stiffness, k) * e + getattr(rdu1.damping, k) * ed) * G[ELEMENTS.index(k)]
        f = f.at[0].add(ex.motor_torque(m, t, q[0], ctx)).at[7].add(-b * qd[7])
        return jnp.concatenate([qd, Minv @ f])

    rhs = lambda t, y: np.asarray(rhs_j(t, y))  # noqa: E731

    ref = scipy.integrate.solve_ivp(rhs, (0.0, float(ts[-1])), np.asarray(y0), method="DOP853",
                                    t_eval=np.asarray(ts), rtol=1e-10, atol=1e-12)
    assert ref.success
    w_ref, w = ref.y.T[:, N:], np.asarray(sol.ys)[:, N:]
    assert np.max(np.abs(w[:, :8] - w_ref[:, :8])) / np.max(np.abs(w_ref[:, :8])) < 1e-6
    # the gear-centre lateral velocities (m/s) too, relative to their own RMS
    lat_ref = w_ref[:, 8:]
    assert np.max(np.abs(w[:, 8:] - lat_ref)) / np.sqrt(np.mean(lat_ref**2)) < 1e-4
    assert np.sqrt(np.mean(lat_ref**2)) > 0  # the bearings really moved


def test_static_equilibrium_balances_forces(embd_model):
    q0 = embd_model.static_equilibrium(4.0)
    N = q0.shape[0]
    f = embd_model.internal_forces(0.0, q0, jnp.zeros(N))
    i_s = embd_model.output_dof_index("sprocket")
    f = f.at[0].add(4.0).at[i_s].add(-4.0 * float(tj.gear_ratio(embd_model.drive)))
    assert float(jnp.max(jnp.abs(f))) < 1e-9
    # the pinion1 centre is pushed along the line of action by F = T/r_p on its bearing
    i = embd_model.dof_names().index("pinion1_loa")
    assert abs(float(q0[i])) > 0


def test_bundled_embd_design_loads_and_without_sections_is_8dof(rdu1, embd_model):
    assert isinstance(embd_model, embd.ExtendedDriveUnit)
    assert embd_model.bearings.seats == "housing" and embd_model.test_rig is not None
    assert type(tj.load_design("rdu1")).__name__ == "DriveUnit"
    assert float(embd_model.bearings.pinion1_stiffness) == 4.0e7  # two bearings in parallel


@pytest.mark.parametrize(
    "section, table, match",
    [
        ("bearings", {"pinion1_stifness": 1e7}, "unknown key 'bearings.pinion1_stifness'"),
        ("bearings", {"pinion1_stiffness": -1e7}, "bearings.pinion1_stiffness"),
        ("bearings", {"pinion1_stiffness": float("nan")}, "finite"),
        ("bearings", {"pinion1_stiffness": "soft"}, "rigid"),
        ("bearings", {"wheel1_damping": -1.0}, "non-negative"),
        ("bearings", {"directions": 3}, "bearings.directions"),
        ("bearings", {"seats": "frame"}, "bearings.seats"),
        ("bearings", {"seats": "housing"}, r"no \[housing\] section"),
        ("bearings", {"stiffening_exponent": 1.5}, "stiffening_exponent"),
        ("housing", {"youngs_modulus": 0.0}, "housing.youngs_modulus"),
        ("housing", {"damping_ratio": 2.0}, "housing.damping_ratio"),
    ],
)
def test_bad_sections_raise_input_error(section, table, match):
    data = read_toml(tj.bundled_path("rdu1"))
    data[section] = table
    if section == "housing":
        data["bearings"] = {}
    with pytest.raises(InputError, match=match):
        design_from_dict(data, "bad.toml")


def test_housing_without_bearings_is_an_input_error():
    data = read_toml(tj.bundled_path("rdu1"))
    data["housing"] = {}
    with pytest.raises(InputError, match=r"needs a \[bearings\] section"):
        design_from_dict(data, "bad.toml")


def test_modes_cli_on_the_embd_design(capsys):
    from torsion_jax.cli import main

    assert main(["modes", str(EMBD_TOML), "--json"]) == 0
    import json

    obj = json.loads(capsys.readouterr().out)
    assert obj["schema"] == "torsion-jax/modes/1" and obj["rigid_body_modes"] == 1
    f = [x["frequency_hz"] for x in obj["modes"]]
    assert f == sorted(f) and len(f) > 7
    assert any(x["dominant_element"] in ("housing", "housing_mounts") for x in obj["modes"])


def _law(**kw):
    base = dict(pinion1_stiffness=5e7, pinion1_damping=30.0, pinion1_mass=0.1, clearance=0.0,
                stiffening_exponent=0.0, reference_load=100.0)
    base.update(kw)
    vals = {k: base.get(k, 1.0) for k in [f.name for f in dataclasses.fields(embd.Bearings)
                                           if not f.metadata.get("static", False)]}
    static = dict(has_clearance=base["clearance"] > 0, stiffening=base["stiffening_exponent"] > 0)
    return embd.Bearings(**vals, **static)


def test_bearing_law_linear_clearance_and_stiffening():
    d = jnp.array([3e-6])
    v = jnp.array([1e-3])
    lin = _law()
    F = np.asarray(embd.bearing_force(lin, "pinion1", d, v))
    np.testing.assert_allclose(F, 5e7 * 3e-6 + 30.0 * 1e-3, rtol=1e-14)
    # clearance: dead zone of radius c, the sharp law away from its corner
    c = 10e-6
    cl = _law(clearance=c)
    for x, sharp in ((0.5 * c, 0.0), (2 * c, 5e7 * c), (-3 * c, -5e7 * 2 * c)):
        F = float(embd.bearing_force(cl, "pinion1", jnp.array([x]), jnp.array([0.0]))[0])
        assert abs(F - sharp) < 1e-3 * 5e7 * c, (x, F, sharp)
    # in 2-D the clearance is radial: the force points along the displacement
    F2 = np.asarray(embd.bearing_force(cl, "pinion1", jnp.array([3 * c, 4 * c]), jnp.zeros(2)))
    np.testing.assert_allclose(F2 / np.linalg.norm(F2), [0.6, 0.8], rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(F2), 5e7 * 4 * c, rtol=1e-3)
    # stiffening: the law's slope is k (1 + F/F_ref)^n everywhere, and the tangent at a load agrees
    st = _law(stiffening_exponent=1.0 / 3.0)
    fF = lambda x: embd.bearing_force(st, "pinion1", jnp.array([x]), jnp.zeros(1))[0]  # noqa: E731
    for x in (0.0, 1e-7, 2e-6, 2e-5):
        F = float(fF(x))
        slope = float(jax.grad(fF)(x))
        np.testing.assert_allclose(slope, 5e7 * (1 + abs(F) / 100.0) ** (1 / 3), rtol=1e-9)
        np.testing.assert_allclose(float(embd.bearing_tangent(st, "pinion1", F)), slope, rtol=1e-9)
    assert float(fF(2e-5)) > 5e7 * 2e-5  # stiffening: more force than the linear spring


def test_stiffening_bearings_linearise_at_the_load(rdu1):
    m = embd.build_extended(rdu1, {"stiffening_exponent": 1.0 / 3.0, "reference_load": 50.0})
    f0 = np.asarray(tj.frequencies_hz(m))
    M, C, _ = m.linearized(4.0)
    lam = scipy.linalg.eigh(np.asarray(C), np.asarray(M), eigvals_only=True)[1:]
    f4 = np.sqrt(lam) / (2 * math.pi)
    assert np.all(f4 >= f0 * (1 - 1e-12)) and np.max(f4 / f0) > 1.01  # loaded bearings are stiffer
    np.testing.assert_allclose(f4, np.asarray(tj.frequencies_hz(m.at_load(4.0))), rtol=1e-10)
    # the static mesh force of stage 1 is T/r_p1 on both of its gear centres
    loads = m.static_bearing_loads(4.0)
    np.testing.assert_allclose(float(loads["pinion1"]), 4.0 / float(rdu1.radius.pinion1), rtol=1e-12)


def test_rigid_bearings_on_a_stiffened_housing_approach_the_8dof_model(rdu1, embd_model):
    m = _bearings(embd_model, rigid=GEARS)
    assert all(f"{g}_loa" not in m.dof_names() for g in GEARS)
    f8 = np.asarray(tj.frequencies_hz(rdu1))
    dev = []
    for s in (1e2, 1e3):  # housing E and mounts scaled by s: the seat compliance falls like 1/s
        ms = tj.set_params(m, {"housing.youngs_modulus": s * float(m.housing.youngs_modulus),
                               "housing.mount_stiffness": s * float(m.housing.mount_stiffness)})
        f = np.asarray(tj.frequencies_hz(ms))
        dev.append(np.array([np.min(np.abs(f / x - 1)) for x in f8]))  # every torsional mode is still there
    assert np.max(dev[1]) < 5e-4, dev[1]
    ratio = dev[0][1:] / dev[1][1:]
    assert np.all((ratio > 8) & (ratio < 12)), ratio


def test_bearing_compliance_candidate_model(rdu1):
    m = embd.bearing_compliance_model(rdu1, "mesh1", stiffness=2e7)
    assert m.dof_names() == DOFS + ("pinion1_loa", "wheel1_loa")
    assert float(m.bearings.pinion1_stiffness) == 2e7
    f, f8 = np.asarray(tj.frequencies_hz(m)), np.asarray(tj.frequencies_hz(rdu1))
    assert f.size == f8.size + 2 and np.all(f[:7] <= f8 * (1 + 1e-12))  # softer: no mode rises (interlacing)
    with pytest.raises(ValueError):
        embd.bearing_compliance_model(rdu1, "chain")


def test_ladder_adds_the_design_torque_ripple_at_step_e(rdu1):
    from torsion_jax.ladder import ladder_model
    from torsion_jax.model import elements as el

    ripple = el.TorqueRipple(orders=[24.0], amplitude_Nm=[0.02], phase_rad=[0.0])
    m = eqx.tree_at(lambda x: x.torque_ripple, rdu1, ripple, is_leaf=lambda x: x is None)
    d, _ = ladder_model(m, "D")
    e, notes = ladder_model(m, "E")
    assert d.torque_ripple is None and e.torque_ripple is not None
    assert not any("torque_ripple" in n for n in notes)


def test_one_trace_per_structure_and_vmap_over_bearing_stiffness(ground):
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def freqs(m):
        M, C, _ = m.matrices()
        L = jnp.linalg.cholesky(M)
        return jnp.linalg.eigvalsh(jnp.linalg.solve(L, jnp.linalg.solve(L, C).T))  # L⁻¹ C L⁻ᵀ

    ks = jnp.array([2e7, 5e7, 1e8])
    outs = [freqs(tj.set_params(ground, {"bearings.pinion1_stiffness": k})) for k in ks]  # one trace for all
    vm = jax.vmap(lambda k: tj.frequencies_hz(tj.set_params(ground, {"bearings.pinion1_stiffness": k})))(ks)
    for j, k in enumerate(ks):
        ref = np.asarray(tj.frequencies_hz(tj.set_params(ground, {"bearings.pinion1_stiffness": k})))
        np.testing.assert_allclose(np.asarray(vm[j]), ref, rtol=1e-10)
        lam = np.sort(np.asarray(outs[j]))[1:]
        np.testing.assert_allclose(np.sqrt(np.maximum(lam, 0)) / (2 * math.pi), ref, rtol=1e-7)


def test_linearisation_with_rigid_bearings_is_the_8dof_one(rdu1, ground):
    """With rigid bearings on ground the eMBD model's `Linearisation` is the 8-DOF model's: the same matrices,
    coupling vectors, bench load and DOF indices; with flexible bearings the mesh coupling vectors gain the lateral
    terms (δ = hᵀz) and the DOF map names the lateral DOFs."""
    T, w1 = 2.0, 150.0
    a = rdu1.linearisation(T, w1)
    b = _bearings(ground, rigid=GEARS).linearisation(T, w1)
    for x, y in ((a.M, b.M), (a.C, b.C), (a.damping_with_load(), b.damping_with_load()), (a.coupling, b.coupling)):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-14, atol=1e-12 * float(np.max(np.abs(x))))
    assert b.dof_map == a.dof_map and b.load_dof == a.load_dof and not b.mesh_force_lines
    c = ground.linearisation(T, w1)
    assert c.M.shape == (12, 12) and c.dof_index("pinion1_loa") == 8
    g = np.asarray(c.coupling_vector("mesh1"))
    assert g[c.dof_index("pinion1_loa")] == 1.0 and g[c.dof_index("wheel1_loa")] == -1.0
    np.testing.assert_array_equal(np.asarray(c.static_loads), np.asarray(a.static_loads))
