"""Labelled results (frf, mode shapes, sensitivities) against exact facts, and set_params validating like the loader."""

import json

import jax
import numpy as np
import pytest

import torsion_jax as tj
from torsion_jax.model.drive_unit import DOFS, rigid_mode


@pytest.fixture(scope="module")
def rdu1():
    return tj.load_design("rdu1")


def test_frf_low_frequency_limit_is_the_rigid_body(rdu1):
    """A free drive (no load damping): H_angle(ω) → −u_k / (ω² J_red), J_red = Σ J_i u_i² (u: rigid-body mode)."""
    u = np.asarray(rigid_mode(rdu1))
    J = np.array([float(getattr(rdu1.inertia, d)) for d in DOFS])
    j_red = float(np.sum(J * u**2))
    f = np.array([1e-3, 1e-2])
    h = tj.frf(rdu1, f, quantity="angle")
    assert h.outputs == DOFS and h.H.shape == (2, 8)
    w = 2 * np.pi * f
    np.testing.assert_allclose(h.H.real, -u[None, :] / (w[:, None] ** 2 * j_red), rtol=1e-4)
    # angular velocity is iω times the angle
    hv = tj.frf(rdu1, f, outputs=["sprocket"])
    np.testing.assert_allclose(hv["sprocket"], 1j * w * h["sprocket"], rtol=1e-12)


def test_frf_is_reciprocal(rdu1):
    """Maxwell–Betti: M, C, D symmetric, so the response at b to a torque at a equals the response at a to b."""
    f = np.linspace(5.0, 3000.0, 40)
    ab = tj.frf(rdu1, f, input="rotor", outputs=["sprocket"], motor_torque_Nm=4.0, rotor_speed_rpm=1680.0)
    ba = tj.frf(rdu1, f, input="sprocket", outputs=["rotor"], motor_torque_Nm=4.0, rotor_speed_rpm=1680.0)
    np.testing.assert_allclose(ab["sprocket"], ba["rotor"], rtol=1e-9)


def test_frf_bad_names(rdu1):
    with pytest.raises(ValueError, match="output 'motor'; expected one of the model's DOFs: rotor, pinion1"):
        tj.frf(rdu1, [10.0], outputs=["motor"])


def test_mode_shapes_solve_the_eigenproblem(rdu1):
    M, C, _ = (np.asarray(x) for x in tj.model_matrices(rdu1))
    f = np.asarray(tj.frequencies_hz(rdu1))
    shapes = tj.mode_shapes(rdu1)
    assert len(shapes) == f.size and all(tuple(s) == DOFS for s in shapes)
    for fi, s in zip(f, shapes, strict=True):
        v = np.array([s[d] for d in DOFS])
        assert max(v, key=abs) == 1.0
        w2 = (2 * np.pi * fi) ** 2
        np.testing.assert_allclose(C @ v, w2 * (M @ v), atol=1e-9 * np.abs(C @ v).max())
    a, b = (np.array([s[d] for d in DOFS]) for s in tj.mode_shapes(rdu1, normalise="mass")[:2])
    assert a @ M @ a == pytest.approx(1.0, rel=1e-10) and abs(a @ M @ b) < 1e-10


def test_sensitivities_are_labelled_and_homogeneous(rdu1):
    """f ∝ √(k/J): scaling every stiffness by λ scales f by √λ, so the stiffness sensitivities of a mode sum to +½
    and the inertia ones to −½ (Euler's theorem on homogeneous functions)."""
    s = tj.sensitivities(rdu1)
    names = tj.param_names(rdu1, ("inertia", "stiffness"))
    assert list(s) == names
    k = sum(v for n, v in s.items() if n.startswith("stiffness."))
    j = sum(v for n, v in s.items() if n.startswith("inertia."))
    np.testing.assert_allclose(k, 0.5, atol=1e-9)
    np.testing.assert_allclose(j, -0.5, atol=1e-9)
    np.testing.assert_allclose(s["stiffness.chain"], np.asarray(tj.sensitivity_closed_form(rdu1))[:, names.index(
        "stiffness.chain")], rtol=1e-12)
    with pytest.raises(ValueError, match="did you mean 'stiffness.chain'"):
        tj.sensitivities(rdu1, ["stiffnes.chain"])


def test_set_params_validates_like_the_design_loader(rdu1):
    with pytest.raises(ValueError, match=r"parameter 'stiffness.chain' has value -1000000.0; expected a positive"):
        tj.set_params(rdu1, {"stiffness.chain": -1e6})
    with pytest.raises(ValueError, match=r"'damping.chain' has value -1.0; expected a non-negative number"):
        tj.set_params(rdu1, {"damping.chain": -1.0})
    with pytest.raises(ValueError, match=r"'inertia.rotor' has value nan; expected a finite number"):
        tj.set_params(rdu1, {"inertia.rotor": float("nan")})
    with pytest.raises(ValueError) as exc:
        tj.set_params(rdu1, {"stifness.chain": 1e6})
    msg = str(exc.value)
    assert "did you mean 'stiffness.chain'" in msg and "expected one of: inertia.rotor," in msg
    assert msg.count(".") >= 30 and msg.endswith(".") and "\n" not in msg
    # the same names the CLI and the design file use, and traced values (a fit, a sweep) are not checked
    assert float(tj.get_param(tj.set_params(rdu1, {"stiffness.chain": 2e6}), "stiffness.chain")) == 2e6
    f = jax.jit(lambda k: tj.frequencies_hz(tj.set_params(rdu1, {"stiffness.chain": k})))
    np.testing.assert_allclose(f(2e6), tj.frequencies_hz(tj.set_params(rdu1, {"stiffness.chain": 2e6})), rtol=1e-12)


def test_modes_json_holds_labelled_shapes(capsys, rdu1):
    from torsion_jax.cli import main

    assert main(["modes", "rdu1", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    shapes = [m["shape"] for m in obj["modes"]]
    assert all(list(s) == list(DOFS) for s in shapes)
    M = np.asarray(tj.mass_matrix(rdu1))
    a, b = (np.array([s[d] for d in DOFS]) for s in shapes[:2])
    assert abs(a @ M @ b) < 1e-9 * np.sqrt((a @ M @ a) * (b @ M @ b))  # M-orthogonal
    assert max(abs(x) for x in a) == 1.0
