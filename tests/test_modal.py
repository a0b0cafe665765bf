"""Modes and sensitivities: SciPy's generalised eigh, closed form vs autodiff vs central differences, jit/vmap,
no retrace, NaN-free gradients, degeneracy warnings, damped modes against proportional damping's closed form."""

import logging
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import torsion_jax as tj
from torsion_jax import modal


@pytest.fixture(scope="session")
def names(rdu1):
    return tj.param_names(rdu1, ("inertia", "stiffness"))


@pytest.fixture(scope="session")
def rdu1_modes(rdu1):
    return tj.modes(rdu1)


@pytest.fixture(scope="session")
def sens_cf(rdu1, names, rdu1_modes):
    return np.asarray(tj.sensitivity_closed_form(rdu1, names, rdu1_modes))


@pytest.fixture(scope="session")
def sens_ad(rdu1, names):
    return np.asarray(tj.sensitivity_autodiff(rdu1, names))


def scipy_freqs(model):
    M, C, _ = (np.asarray(x) for x in tj.model_matrices(model))
    lam = sl.eigh(C, M, eigvals_only=True)
    return np.sqrt(lam[1:]) / (2 * np.pi)


def test_frequencies_against_scipy(rdu1, rdu1_modes):
    np.testing.assert_allclose(np.asarray(rdu1_modes.frequency_hz), scipy_freqs(rdu1), rtol=1e-10)


def test_mode_shapes(rdu1, rdu1_modes):
    M, C, _ = (np.asarray(x) for x in tj.model_matrices(rdu1))
    V = np.asarray(rdu1_modes.shapes)
    w2 = np.asarray(rdu1_modes.omega2)
    np.testing.assert_allclose(V.T @ M @ V, np.eye(7), atol=1e-10)
    np.testing.assert_allclose(V.T @ C @ V, np.diag(w2), atol=1e-9 * w2.max())
    np.testing.assert_allclose(np.asarray(rdu1_modes.modal_mass), 1.0, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(rdu1_modes.modal_stiffness), w2, rtol=1e-9)
    # the rigid-body mode is reported apart and is the rigid motion of the ratios
    u = np.asarray(tj.model.drive_unit.rigid_mode(rdu1))
    vr = np.asarray(rdu1_modes.rigid_shapes[:, 0])
    np.testing.assert_allclose(vr / vr[0], u, rtol=1e-8)
    assert abs(float(rdu1_modes.rigid_omega2[0])) < 1e-10 * w2[0]


def test_energy_fractions(rdu1, rdu1_modes):
    frac = np.asarray(tj.energy_fractions(rdu1, rdu1_modes))
    assert frac.shape == (7, 7)
    np.testing.assert_allclose(frac.sum(axis=0), 1.0, rtol=1e-13)
    assert np.all(frac >= 0)
    # with mass-normalised shapes the strain energy of the mode is ω²/2: Σ_e k_e (g_e·v)² = ω²
    e = np.asarray(tj.model.drive_unit.element_energies(rdu1, rdu1_modes.shapes))
    np.testing.assert_allclose(e.sum(axis=0), np.asarray(rdu1_modes.omega2), rtol=1e-10)


def test_closed_form_vs_autodiff(sens_cf, sens_ad):
    assert sens_cf.shape == (7, 15)
    np.testing.assert_allclose(sens_ad, sens_cf, rtol=1e-8, atol=1e-12)


def test_sum_rules(sens_cf):
    """f ∝ √(stiffness/inertia): the stiffness sensitivities of each mode sum to ½, the inertia ones to −½."""
    np.testing.assert_allclose(sens_cf[:, 8:].sum(axis=1), 0.5, atol=1e-12)
    np.testing.assert_allclose(sens_cf[:, :8].sum(axis=1), -0.5, atol=1e-12)


def test_against_central_differences(rdu1, names, sens_cf, sens_ad):
    h = 1e-5
    fd = np.empty((7, len(names)))
    for j, n in enumerate(names):
        p = float(tj.get_param(rdu1, n))
        up = np.log(scipy_freqs(tj.set_params(rdu1, {n: p * np.exp(h)})))
        dn = np.log(scipy_freqs(tj.set_params(rdu1, {n: p * np.exp(-h)})))
        fd[:, j] = (up - dn) / (2 * h)
    np.testing.assert_allclose(sens_cf, fd, rtol=0, atol=1e-5 * np.abs(fd).max())
    np.testing.assert_allclose(sens_ad, fd, rtol=0, atol=1e-5 * np.abs(fd).max())


def test_autodiff_any_parameter_radius(rdu1):
    """Autodiff works for any parameter of the pytree, e.g. a radius (not covered by the closed form's table)."""
    n = "radius.sprocket"
    s = float(tj.sensitivity_autodiff(rdu1, [n])[1, 0])
    p = float(tj.get_param(rdu1, n))
    h = 1e-5
    fd = (np.log(scipy_freqs(tj.set_params(rdu1, {n: p * np.exp(h)}))[1])
          - np.log(scipy_freqs(tj.set_params(rdu1, {n: p * np.exp(-h)}))[1])) / (2 * h)
    assert s == pytest.approx(fd, abs=1e-7)
    assert s == pytest.approx(float(tj.sensitivity_closed_form(rdu1, [n])[1, 0]), rel=1e-8)


def test_jit_and_vmap_give_the_same_numbers(rdu1, names):
    rng = np.random.default_rng(11)
    p0 = np.array([float(tj.get_param(rdu1, n)) for n in names])
    P = p0 * rng.uniform(0.8, 1.2, (5, len(names)))

    def freqs(p):
        return tj.frequencies_hz(tj.set_params(rdu1, dict(zip(names, p, strict=True))))

    def sens(p):
        return tj.sensitivity_closed_form(tj.set_params(rdu1, dict(zip(names, p, strict=True))), names)

    loop_f = np.stack([np.asarray(freqs(p)) for p in P])
    loop_s = np.stack([np.asarray(sens(p)) for p in P])
    np.testing.assert_allclose(np.asarray(jax.vmap(freqs)(jnp.asarray(P))), loop_f, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(freqs))(jnp.asarray(P))), loop_f, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(jax.vmap(sens)(jnp.asarray(P))), loop_s, atol=1e-13)
    jit_ad = jax.jit(lambda p: tj.sensitivity_autodiff(tj.set_params(rdu1, dict(zip(names, p, strict=True))), names))
    np.testing.assert_allclose(np.asarray(jit_ad(jnp.asarray(P[0]))), loop_s[0], rtol=1e-8, atol=1e-12)
    for p, f in zip(P, loop_f, strict=True):  # and against SciPy for each perturbed design
        np.testing.assert_allclose(f, scipy_freqs(tj.set_params(rdu1, dict(zip(names, p, strict=True)))), rtol=1e-10)


def test_no_retrace_when_only_values_change(rdu1, names):
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def analysis(model):
        m = tj.modes(model)
        return m.frequency_hz, tj.energy_fractions(model, m), modal.sensitivity_of_modes(model, tuple(names), m)

    for scale in (1.0, 1.1, 0.9):
        analysis(tj.set_params(rdu1, {"stiffness.chain": 1e6 * scale, "inertia.rotor": 1.5e-4 / scale}))


def test_modes_entry_points_compile_once(rdu1, caplog):
    """The public, already-jitted `modes` and `sensitivity_closed_form` do not compile again for new values."""
    tj.modes(rdu1)
    tj.sensitivity_closed_form(rdu1)
    other = tj.set_params(rdu1, {"stiffness.mesh1": 9e6, "inertia.sprocket": 0.03})
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING, logger="jax"):
            caplog.clear()
            tj.modes(other).frequency_hz.block_until_ready()
            tj.sensitivity_closed_form(other).block_until_ready()
    finally:
        jax.config.update("jax_log_compiles", False)
    compiled = [r.getMessage() for r in caplog.records if "ompil" in r.getMessage()]
    assert compiled == []


def test_gradient_is_nan_free_at_the_rigid_mode(rdu1, names):
    p0 = jnp.array([float(tj.get_param(rdu1, n)) for n in names])

    def total(p):
        m = tj.modes(tj.set_params(rdu1, dict(zip(names, p, strict=True))))
        return jnp.sum(m.frequency_hz) + jnp.sum(m.rigid_omega2)  # the rigid eigenvalue, rounded near 0, included

    g = jax.grad(total)(p0)
    assert np.all(np.isfinite(np.asarray(g)))
    gr = jax.jacrev(lambda p: tj.frequencies_hz(tj.set_params(rdu1, dict(zip(names, p, strict=True)))))(p0)
    gf = jax.jacfwd(lambda p: tj.frequencies_hz(tj.set_params(rdu1, dict(zip(names, p, strict=True)))))(p0)
    assert np.all(np.isfinite(np.asarray(gr)))
    np.testing.assert_allclose(np.asarray(gr), np.asarray(gf), rtol=1e-9, atol=1e-12 * np.abs(np.asarray(gf)).max())


def near_degenerate_model(rdu1):
    """Two halves decoupled by a huge driveshaft inertia and tuned to the same frequency (gap ≈ 1e-8 relative)."""
    m = tj.set_params(rdu1, {"inertia.driveshaft": 1e9})
    M, C, _ = (np.asarray(x) for x in tj.model_matrices(m))
    left, right = [0, 1, 2, 3, 4], [6, 7]
    fl = sl.eigh(C[np.ix_(left, left)], M[np.ix_(left, left)], eigvals_only=True)
    fr = sl.eigh(C[np.ix_(right, right)], M[np.ix_(right, right)], eigvals_only=True)
    s = fl[1] / fr[0]
    return tj.set_params(m, {"stiffness.driveshaft": float(m.stiffness.driveshaft) * s,
                             "stiffness.chain": float(m.stiffness.chain) * s})


def test_near_degenerate_modes_warn(rdu1):
    m = near_degenerate_model(rdu1)
    f = np.asarray(tj.frequencies_hz(m))
    pairs = modal.degenerate_pairs(f)
    assert pairs, np.diff(f) / f[1:]
    with pytest.warns(UserWarning, match="near-degenerate"):
        modal.modal_summary(m)
    with pytest.warns(UserWarning, match="near-degenerate"):
        tj.sensitivity_autodiff(m, ["stiffness.chain"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        modal.modal_summary(rdu1)  # and RDU-1 itself is well separated: no warning


def test_damped_modes_proportional_damping(rdu1):
    """Stiffness-proportional damping D = βC has the closed form ζ_i = β ω_i / 2 and natural frequency ω_i."""
    beta = 2e-6
    m = tj.set_params(rdu1, {f"damping.{e}": beta * float(getattr(rdu1.stiffness, e)) for e in tj.ELEMENTS})
    f, zeta = tj.damped_modes(m)
    w = 2 * np.pi * np.asarray(tj.frequencies_hz(m))
    np.testing.assert_allclose(f, w / (2 * np.pi), rtol=1e-9)
    np.testing.assert_allclose(zeta, beta * w / 2, rtol=1e-8)


def test_modal_summary_contract(rdu1, sens_cf):
    s = tj.modal_summary(rdu1)
    assert s["design"] == "RDU-1" and s["rigid_body_modes"] == 1 and len(s["modes"]) == 7
    f = [x["frequency_hz"] for x in s["modes"]]
    assert f == sorted(f)
    first = s["modes"][0]
    assert first["dominant_element"] == "freewheel"
    assert set(first["energy_fraction"]) == set(tj.ELEMENTS)
    assert list(first["sensitivity"]) == tj.param_names(rdu1, ("inertia", "stiffness"))
    np.testing.assert_allclose(list(first["sensitivity"].values()), sens_cf[0], rtol=1e-12)
    # damping ratio and damped frequency are those of the state-space eigenvalues λ = −ζω ± iω√(1−ζ²)
    M, C, D = (np.asarray(x) for x in tj.model_matrices(rdu1))
    A = np.block([[np.zeros((8, 8)), np.eye(8)], [-np.linalg.solve(M, C), -np.linalg.solve(M, D)]])
    lam = np.linalg.eigvals(A)
    lam = lam[lam.imag > 1e-6 * np.abs(lam).max()]
    lam = lam[np.argsort(np.abs(lam))]
    assert len(lam) == 7  # RDU-1: every elastic mode is underdamped
    np.testing.assert_allclose([x["damped_frequency_hz"] for x in s["modes"]], lam.imag / (2 * np.pi), rtol=1e-9)
    np.testing.assert_allclose([x["damping_ratio"] for x in s["modes"]], -lam.real / np.abs(lam), rtol=1e-9)
