"""Element laws: sharp limits, physical properties, tangents, PCHIP against scipy, section parsing."""

import copy
import math
import tomllib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

import torsion_jax as tj
from torsion_jax.design import design_from_dict
from torsion_jax.model import elements as el

C, D, B = 8.0e6, 32.0, 20e-6  # N/m, N s/m, m


@pytest.fixture(scope="session")
def design_dict(rdu1_design_path):
    with open(rdu1_design_path, "rb") as fh:
        return tomllib.load(fh)


def with_sections(base, **sections):
    d = copy.deepcopy(base)
    d.update(sections)
    return d


# --- backlash -------------------------------------------------------------------------------------------------------


def test_backlash_converges_to_sharp_law():
    delta = jnp.linspace(-3 * B, 3 * B, 601)[None, :]
    vel = jnp.array([-2e-3, 0.0, 1e-3])[:, None]  # m/s
    sharp = el.backlash_force_sharp(delta, vel, C, D, B)
    errs = []
    for rel in (0.05, 0.01, 0.002, 0.0004):
        eps = rel * B
        smooth = el.backlash_force(delta, vel, C, D, B, eps)
        # away from the contact edges the smooth law must approach the sharp one (the sharp law jumps there when δ̇≠0)
        far = (jnp.abs(jnp.abs(delta) - B) > 10 * eps) & jnp.ones_like(vel, dtype=bool)
        errs.append(float(jnp.max(jnp.where(far, jnp.abs(smooth - sharp), 0.0))))
    scale = C * 2 * B
    assert all(b < a for a, b in zip(errs[:-1], errs[1:], strict=True))
    assert errs[-1] < 1e-3 * scale
    # with δ̇ = 0 the sharp law is continuous: uniform convergence, error O(ε)
    s0 = el.backlash_force_sharp(delta, 0.0, C, D, B)
    e_small = float(jnp.max(jnp.abs(el.backlash_force(delta, 0.0, C, D, B, 1e-3 * B) - s0)))
    assert e_small < 1.0 * C * 1e-3 * B  # ≤ c ε (ln 2 + tail)


def test_backlash_never_pulls_and_is_free_in_the_gap():
    eps = 0.02 * B
    delta = jnp.linspace(-4 * B, 4 * B, 801)[:, None]
    vel = jnp.linspace(-0.05, 0.05, 41)[None, :]  # fast separations and approaches
    F = el.backlash_force(delta, vel, C, D, B, eps)
    # drive flank (δ > 0) only pushes forward, back flank (δ < 0) only backward: a mesh never pulls
    assert float(jnp.min(jnp.where(delta > 0, F, 0.0))) >= -1e-9 * C * B
    assert float(jnp.max(jnp.where(delta < 0, F, 0.0))) <= 1e-9 * C * B
    # in the middle of the gap no spring and no damping acts
    gap = jnp.abs(delta) < 0.5 * B
    assert float(jnp.max(jnp.where(gap, jnp.abs(F), 0.0))) < 1e-12 * C * B
    # deep in contact: the linear spring–damper, up to the smooth max's s²/(4y) (s = c ε)
    deep, v = delta[-1, 0], 1e-3
    y = C * (deep - B) + D * v
    F_deep = el.backlash_force(deep, v, C, D, B, eps)
    assert 0.0 <= float(F_deep - y) <= 1.001 * (C * eps) ** 2 / (4 * float(y))


def test_mesh_tangent_matches_finite_difference(rdu1):
    m = eqx.tree_at(lambda m: m.backlash, rdu1, el.Backlash(mesh1=B, smoothing_rel=0.02), is_leaf=lambda x: x is None)
    for d in (-B, 0.9 * B, B, 1.05 * B, 3 * B):
        h = 1e-4 * B
        fd = (el.mesh_force(m, "mesh1", d + h, 0.0) - el.mesh_force(m, "mesh1", d - h, 0.0)) / (2 * h)
        np.testing.assert_allclose(el.mesh_tangent(m, "mesh1", d), fd, rtol=1e-6, atol=1e-6 * C)
    # deep in contact the tangent is the mesh stiffness, up to the smooth max: c ½(1 + y/√(y² + s²)), y = 4 c b
    y, s = C * 4 * B, C * 0.02 * B
    np.testing.assert_allclose(el.mesh_tangent(m, "mesh1", 5 * B), C * 0.5 * (1 + y / math.hypot(y, s)), rtol=1e-9)
    assert abs(float(el.mesh_tangent(m, "mesh1", 5 * B)) / C - 1) < 1e-5
    np.testing.assert_allclose(el.mesh_tangent(m, "mesh2", 1e-6), rdu1.stiffness.mesh2, rtol=1e-14)  # linear mesh


# --- mesh stiffness variation ---------------------------------------------------------------------------------------


def _mv(rdu1, **kw):
    return eqx.tree_at(lambda m: m.mesh_variation, rdu1, el.MeshVariation(**kw), is_leaf=lambda x: x is None)


def test_mesh_variation_rectangle_mean_and_sharp_limit(rdu1):
    z = rdu1.teeth.pinion1
    phi = jnp.linspace(0.0, 2 * math.pi / z, 20001)[:-1]  # one mesh cycle
    errs = []
    for sm in (0.04, 0.02, 0.005):
        m = _mv(rdu1, mesh1_depth=0.2, mesh1_contact_ratio=1.6, smoothing=sm)
        k = el.mesh_stiffness_factor(m, "mesh1", phi)
        np.testing.assert_allclose(jnp.mean(k), 1.0, atol=1e-10)  # the mean stiffness is the design value
        sharp = el.mesh_stiffness_factor_sharp(m, "mesh1", phi)
        errs.append(float(jnp.mean(jnp.abs(k - sharp))))
    # L1 distance to the sharp rectangle ∝ edge width
    assert errs[0] > errs[1] > errs[2]
    np.testing.assert_allclose(errs[1] / errs[2], 4.0, rtol=0.05)
    # double contact (stiff) over the fraction ε_α − 1 = 0.6 of the cycle, single contact elsewhere:
    # c_max = 1 + depth (1 − w̄), c_min = 1 − depth w̄ with w̄ → 0.6
    m = _mv(rdu1, mesh1_depth=0.2, mesh1_contact_ratio=1.6, smoothing=0.005)
    k = el.mesh_stiffness_factor(m, "mesh1", phi)
    wbar = float(el.smoothed_pulse_mean(0.6, 0.005))
    np.testing.assert_allclose(wbar, 0.6, atol=1e-4)
    np.testing.assert_allclose([float(k.max()), float(k.min())], [1 + 0.2 * (1 - wbar), 1 - 0.2 * wbar], atol=1e-12)
    np.testing.assert_allclose(float(jnp.mean(k > 1 + 0.2 * (0.5 - wbar))), 0.6, atol=1e-4)  # w > ½: double contact
    # exactly halfway at both contact-ratio edges, periodic with the mesh cycle
    edges = jnp.array([0.0, 0.6]) * 2 * math.pi / z
    np.testing.assert_allclose(el.mesh_stiffness_factor(m, "mesh1", edges), 1 + 0.2 * (0.5 - wbar), atol=1e-12)
    np.testing.assert_allclose(el.mesh_stiffness_factor(m, "mesh1", phi + 2 * math.pi / z), k, atol=1e-9)


def test_mesh_variation_fourier_form(rdu1):
    a, b = [0.05, -0.02, 0.01], [0.0, 0.03, 0.0]
    m = _mv(rdu1, mesh2_fourier_cos=a, mesh2_fourier_sin=b)
    phi = jnp.linspace(-1.0, 1.0, 777)
    th = np.asarray(phi) * rdu1.teeth.pinion2
    ref = 1 + sum(a[h] * np.cos((h + 1) * th) + b[h] * np.sin((h + 1) * th) for h in range(3))
    np.testing.assert_allclose(el.mesh_stiffness_factor(m, "mesh2", phi), ref, atol=1e-13)
    np.testing.assert_allclose(el.mesh_stiffness_factor(m, "mesh1", phi), 1.0)  # mesh1 untouched


# --- freewheel ------------------------------------------------------------------------------------------------------

TW = [0.0, 0.002, 0.004, 0.008, 0.016]
TQ = [0.0, 1.5, 4.0, 11.0, 30.0]


def _fw(rdu1, locked, **kw):
    m = eqx.tree_at(lambda m: m.freewheel_law, rdu1, el.FreewheelLaw(**kw), is_leaf=lambda x: x is None)
    return eqx.tree_at(lambda m: m.test_bench, m, tj.model.drive_unit.TestBench(freewheel_locked=locked))


def test_pchip_equals_scipy():
    x, y = np.array(TW), np.array(TQ)
    xq = np.linspace(0.0, 0.016, 1001)
    d = el.pchip_slopes(jnp.asarray(x), jnp.asarray(y))
    ours = el.pchip_eval(jnp.asarray(x), jnp.asarray(y), d, jnp.asarray(xq))
    np.testing.assert_allclose(ours, PchipInterpolator(x, y)(xq), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(d, PchipInterpolator(x, y).derivative()(x), rtol=1e-12)
    # non-uniform, steep data
    x2 = np.array([0.0, 0.1, 0.15, 0.6, 0.61, 1.0])
    y2 = np.array([0.0, 0.01, 0.5, 0.55, 3.0, 3.1])
    q2 = np.linspace(0, 1, 501)
    np.testing.assert_allclose(
        el.pchip_eval(
            jnp.asarray(x2), jnp.asarray(y2), el.pchip_slopes(jnp.asarray(x2), jnp.asarray(y2)), jnp.asarray(q2)
        ),
        PchipInterpolator(x2, y2)(q2),
        rtol=1e-12,
        atol=1e-13,
    )


def test_freewheel_table_locked_is_odd_and_stiffens(rdu1):
    m = _fw(rdu1, True, kind="table", twist_rad=TW, torque_Nm=TQ, smoothing_rad=2e-5)
    th = jnp.linspace(0.0, 0.02, 401)
    T = el.freewheel_torque(m, th)
    np.testing.assert_allclose(el.freewheel_torque(m, -th), -T, atol=1e-15)
    np.testing.assert_allclose(el.freewheel_torque(m, jnp.asarray(TW)), TQ, atol=1e-12)
    k = el.freewheel_tangent(m, th)
    assert float(jnp.min(jnp.diff(k))) > -1e-9  # stiffening: tangent non-decreasing (convex data)
    assert float(k[-1]) > 2.0 * float(k[0])
    np.testing.assert_allclose(el.freewheel_tangent(m, 0.0), el.pchip_slopes(jnp.asarray(TW), jnp.asarray(TQ))[0])


def test_freewheel_overrun_converges_to_sharp_one_way_law(rdu1):
    th = jnp.linspace(-0.01, 0.016, 521)
    errs = []
    for eps in (2e-4, 2e-5, 2e-6):
        m = _fw(rdu1, False, kind="table", twist_rad=TW, torque_Nm=TQ, smoothing_rad=eps, overrun_stiffness_rel=1e-3)
        errs.append(float(jnp.max(jnp.abs(el.freewheel_torque(m, th) - el.freewheel_torque_sharp(m, th)))))
    # first-order convergence: the error is at most (engagement stiffness) × ε ln 2
    k0 = float(el.freewheel_small_twist_stiffness(m))
    assert errs[0] / errs[1] > 7.0 and errs[1] / errs[2] > 7.0
    assert errs[-1] < 1.05 * math.log(2) * k0 * 2e-6
    # overrun carries almost nothing: −0.01 rad gives k_over·θ only
    np.testing.assert_allclose(el.freewheel_torque(m, -0.01), -1e-3 * k0 * 0.01, rtol=1e-6)
    np.testing.assert_allclose(el.freewheel_engagement(m, jnp.array([-0.01, 0.01])), [0.0, 1.0], atol=1e-12)


def test_parametric_freewheel_laws_and_tangents(rdu1):
    th = jnp.linspace(-0.02, 0.02, 81)
    m = _fw(rdu1, True, kind="power", k0=800.0, theta_ref_rad=0.005, exponent=1.5)
    T = el.freewheel_torque(m, th)
    np.testing.assert_allclose(T, 800.0 * th * (1 + (np.abs(th) / 0.005) ** 1.5), rtol=1e-13)
    np.testing.assert_allclose(el.freewheel_tangent(m, th), 800.0 * (1 + 2.5 * (np.abs(th) / 0.005) ** 1.5), rtol=1e-12)
    g = jax.grad(lambda p: el.freewheel_torque(eqx.tree_at(lambda m: m.freewheel_law.exponent, m, p), 0.0))(1.5)
    assert np.isfinite(g)  # no NaN gradient at zero twist
    m = _fw(rdu1, True, kind="exponential", k0=1000.0, torque_ref_Nm=5.0)
    T = el.freewheel_torque(m, th)
    # c(T) = k0 (1 + |T|/T_ref): the defining property of the law
    np.testing.assert_allclose(el.freewheel_tangent(m, th), 1000.0 * (1 + np.abs(T) / 5.0), rtol=1e-12)


def test_static_inversion_of_nonlinear_laws(rdu1):
    m = _fw(rdu1, False, kind="table", twist_rad=TW, torque_Nm=TQ, smoothing_rad=2e-5)
    for T in (0.3, 4.0, 22.0, 45.0):
        th = el.invert_monotone(lambda x: el.freewheel_torque(m, x), T, T / 1000.0)
        np.testing.assert_allclose(el.freewheel_torque(m, th), T, rtol=1e-12)
    f = lambda d: el.backlash_force(d, 0.0, C, D, B, 0.02 * B)  # noqa: E731
    for F in (1.0, 770.0, -50.0):
        d = el.invert_monotone(f, F, abs(F) / C + 2 * B)
        np.testing.assert_allclose(f(d), F, rtol=1e-10)


# --- ripple ---------------------------------------------------------------------------------------------------------


def test_ripple_orders_and_table(design_dict, tmp_path):
    d = with_sections(
        design_dict, torque_ripple={"orders": [24, 8], "amplitude_Nm": [0.02, 0.01], "phase_rad": [0.3, 0.0]}
    )
    m = design_from_dict(d, tmp_path / "d.toml")
    phi = jnp.linspace(0, 2 * math.pi, 1000)
    np.testing.assert_allclose(
        el.ripple_torque(m, phi), 0.02 * np.sin(24 * phi + 0.3) + 0.01 * np.sin(8 * phi), atol=1e-15
    )
    # table over one revolution: the trigonometric interpolant passes through every (zero-mean) table value
    n = 48
    ang = [2 * math.pi * i / n for i in range(n)]
    rng = np.random.default_rng(3)
    tq = list(0.05 * rng.standard_normal(n) + 0.2)
    m = design_from_dict(
        with_sections(design_dict, torque_ripple={"angle_rad": ang, "torque_Nm": tq}), tmp_path / "d.toml"
    )
    np.testing.assert_allclose(el.ripple_torque(m, jnp.asarray(ang)), np.asarray(tq) - np.mean(tq), atol=1e-14)


# --- sections and validation ----------------------------------------------------------------------------------------


def test_sections_parse_into_model(design_dict, tmp_path):
    d = with_sections(
        design_dict,
        backlash={"mesh1": 2e-5, "smoothing_rel": 0.01},
        mesh_variation={"mesh1_depth": 0.15, "mesh1_contact_ratio": 1.55, "mesh2_fourier_cos": [0.05]},
        freewheel_law={"twist_rad": TW, "torque_Nm": TQ},
        torque_ripple={"orders": [24], "amplitude_Nm": [0.02]},
    )
    m = design_from_dict(d, tmp_path / "d.toml")
    assert float(m.backlash.mesh1) == 2e-5 and m.backlash.mesh2 is None
    assert m.mesh_variation.form("mesh1") == "rectangle" and m.mesh_variation.form("mesh2") == "fourier"
    np.testing.assert_allclose(m.mesh_variation.mesh2_fourier_sin, [0.0])
    assert m.freewheel_law.kind == "table"
    assert tj.get_param(m, "backlash.mesh1") == 2e-5  # section.key names reach the extension parameters
    m0 = design_from_dict(design_dict, tmp_path / "d.toml")
    assert m0.backlash is None and m0.freewheel_law is None and m0.mesh_variation is None and m0.torque_ripple is None


BAD = [
    ({"backlash": {"mesh3": 1e-5}}, r"unknown key 'backlash.mesh3'"),
    ({"backlash": {"mesh1": -1e-5}}, r"backlash.mesh1.*-1e-05.*positive"),
    ({"backlash": {"mesh1": float("nan")}}, r"backlash.mesh1.*finite"),
    ({"backlash": {}}, r"names no mesh"),
    ({"backlash": {"mesh1": 0.01}}, r"backlash.mesh1.*below 1e-3"),
    ({"mesh_variation": {"mesh1_depth": 0.1}}, r"mesh1_contact_ratio' is missing"),
    ({"mesh_variation": {"mesh1_depth": 0.1, "mesh1_contact_ratio": 2.3}}, r"contact_ratio.*between 1 and 2"),
    ({"mesh_variation": {"mesh1_depth": 1.2, "mesh1_contact_ratio": 1.5}}, r"mesh1_depth.*\(0, 1\)"),
    ({"mesh_variation": {"mesh1_fourier_cos": [0.5, 0.6]}}, r"stays below 1"),
    ({"mesh_variation": {"mesh1_depth": 0.1, "mesh1_contact_ratio": 1.5, "smoothing": 0.001}}, r"smoothing.*0.005"),
    ({"freewheel_law": {"twist_rad": [0, 0.01, 0.005], "torque_Nm": [0, 1, 2]}}, r"strictly increasing twists"),
    ({"freewheel_law": {"twist_rad": [0, 0.01, 0.02], "torque_Nm": [0, 3, 2]}}, r"monotone"),
    ({"freewheel_law": {"twist_rad": [0, 0.01], "torque_Nm": [0, 1]}}, r"at least 3"),
    ({"freewheel_law": {"law": "cubic"}}, r"freewheel_law.law.*cubic"),
    ({"freewheel_law": {"law": "power", "theta_ref_rad": 0.01}}, r"freewheel_law.exponent' is missing"),
    (
        {"freewheel_law": {"law": "power", "theta_ref_rad": 0.01, "exponent": 1, "k0": -5}},
        r"freewheel_law.k0.*positive",
    ),
    ({"torque_ripple": {"orders": [24], "amplitude_Nm": [0.1, 0.2]}}, r"one amplitude per order"),
    ({"torque_ripple": {"orders": [-24], "amplitude_Nm": [0.1]}}, r"positive rotor orders|non-negative"),
    ({"torque_ripple": {"angle_rad": [0, 0.1, 0.5, 0.9], "torque_Nm": [0, 1, 0, 1]}}, r"equidistant"),
    ({"torque_ripple": {"orders": [24], "amplitude_Nm": [0.1], "gain": 2}}, r"unknown key 'torque_ripple.gain'"),
]


@pytest.mark.parametrize("extra,msg", BAD)
def test_bad_sections_raise_input_error(design_dict, tmp_path, extra, msg):
    with pytest.raises(tj.InputError, match=msg) as info:
        design_from_dict(with_sections(design_dict, **extra), tmp_path / "bad.toml")
    assert "bad.toml" in str(info.value) and "\n" not in str(info.value)
