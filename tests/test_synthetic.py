"""Tests of the hidden-effect campaign generator: the design it writes, the effect sizes it draws, and the spectral
signature that an effect leaves in the project's transient (checked against the same unit without the effect)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.signal

import torsion_jax as tj
from torsion_jax import synthetic as syn
from torsion_jax.model.drive_unit import DOFS, ELEMENTS


def test_design_toml_round_trips(rdu1, tmp_path):
    m = syn.perturbed_design(rdu1, seed=3)
    p = tmp_path / "d.toml"
    p.write_text(syn.design_toml(m, name="X"))
    back = tj.load_design(p)
    for sec, keys in (("inertia", DOFS), ("stiffness", ELEMENTS), ("damping", ELEMENTS)):
        for k in keys:
            assert float(getattr(getattr(back, sec), k)) == pytest.approx(float(getattr(getattr(m, sec), k)), rel=1e-15)
    np.testing.assert_allclose(np.asarray(back.excitation.transmission_error_mesh1_m),
                               np.asarray(rdu1.excitation.transmission_error_mesh1_m), rtol=1e-15)


def test_perturbation_is_seeded_and_within_its_spread(rdu1):
    a, b, c = (syn.perturbed_design(rdu1, seed=s, spread=0.15) for s in (1, 1, 2))
    ra = np.array([float(a.stiffness.__getattribute__(k)) / float(rdu1.stiffness.__getattribute__(k)) for k in ELEMENTS])
    rb = np.array([float(b.stiffness.__getattribute__(k)) / float(rdu1.stiffness.__getattribute__(k)) for k in ELEMENTS])
    rc = np.array([float(c.stiffness.__getattribute__(k)) / float(rdu1.stiffness.__getattribute__(k)) for k in ELEMENTS])
    np.testing.assert_array_equal(ra, rb)
    assert not np.allclose(ra, rc)
    assert np.all(ra >= 1 / 1.15 - 1e-12) and np.all(ra <= 1.15 + 1e-12)
    assert np.max(np.abs(np.log(ra))) > 0.01  # it does perturb


@pytest.mark.parametrize("cause,location", [
    ("parameter_error", "stiffness.chain"), ("motor_torque_ripple", "motor"), ("gear_backlash", "mesh2"),
    ("mesh_stiffness_variation", "mesh1"), ("freewheel_nonlinear_stiffness", "freewheel"),
])
def test_effect_sizes_lie_in_the_documented_ranges(rdu1, cause, location):
    for seed in range(20):
        rng = np.random.default_rng(seed)
        m, p = syn.add_effect(rdu1, cause, location, rng)
        lo_hi = syn.RANGES[cause]
        if cause == "parameter_error":
            r = max(p["ratio"], 1 / p["ratio"])
            assert lo_hi[0] <= r <= lo_hi[1]
            assert float(m.stiffness.chain) == pytest.approx(float(rdu1.stiffness.chain) * p["ratio"], rel=1e-12)
        elif cause == "motor_torque_ripple":
            assert all(lo_hi[0] * 4.0 <= a <= lo_hi[1] * 4.0 for a in p["amplitude_Nm"])
            assert m.torque_ripple is not None
        elif cause == "gear_backlash":
            assert lo_hi[0] <= p["half_clearance_m"] <= lo_hi[1]
            assert m.backlash.mesh1 is None and float(m.backlash.mesh2) == pytest.approx(p["half_clearance_m"])
        elif cause == "mesh_stiffness_variation":
            assert lo_hi[0][0] <= p["depth"] <= lo_hi[0][1] and lo_hi[1][0] <= p["contact_ratio"] <= lo_hi[1][1]
        else:
            from torsion_jax.model import elements as el

            # the tangent stiffness at the rated freewheel torque is the drawn factor times the small-twist value
            t_fw = float(tj.model.drive_unit.static_element_loads(rdu1, 4.0)[4])
            twist = float(el.invert_monotone(lambda x: el.freewheel_torque(m, x), t_fw, 1e-2))
            k = float(el.freewheel_tangent(m, twist))
            assert k / float(rdu1.stiffness.freewheel) == pytest.approx(p["stiffening_at_rated"], rel=1e-3)
            assert lo_hi[0] <= p["stiffening_at_rated"] <= lo_hi[1]


def test_ripple_effect_puts_lines_at_its_orders(tmp_path):
    """The transient with hidden ripple has lines at the ripple orders that the same unit without it lacks."""
    t0 = syn.make_campaign(tmp_path / "none", [], seed=5, duration_s=1.0, runs=(("rated", 4.0),))
    t1 = syn.make_campaign(tmp_path / "rip", [("motor_torque_ripple", "motor")], seed=5, duration_s=1.0,
                           runs=(("rated", 4.0),))
    from torsion_jax.measurement import read_measurement

    a = read_measurement(t0["sidecars"][0])
    b = read_measurement(t1["sidecars"][0])
    f_rot = np.mean(a.channel("rotor_speed")) / (2 * math.pi)
    fa, Pa = scipy.signal.welch(a.channel("rotor_speed"), fs=a.sample_rate_hz, nperseg=8192)
    fb, Pb = scipy.signal.welch(b.channel("rotor_speed"), fs=b.sample_rate_hz, nperseg=8192)
    for o in t1["effects"][0]["parameters"]["orders"]:
        k = int(np.argmin(np.abs(fa - o * f_rot)))
        sl = slice(k - 2, k + 3)
        # 2.5 Hz bins: a ripple line of ≥ 16 mN m stands ≥ 6 dB above the broadband level of the unit without it
        assert 10 * np.log10(Pb[sl].max() / Pa[sl].max()) > 6.0
    assert json.loads((tmp_path / "rip" / "truth.txt").read_text())["effects"][0]["cause"] == "motor_torque_ripple"
    # the design handed to the diagnosis carries no trace of the effect
    assert "torque_ripple" not in (tmp_path / "rip" / "design.toml").read_text()


def test_trapezoid_form_is_the_ramped_rectangle():
    """The trapezoid's Fourier coefficients against closed forms: a sharp rectangle of the same depth and contact
    ratio times the transform of a ramp of length r, sinc(π h r) (convolution of the rectangle with a box of width r)."""
    depth, eps, ramp = 0.2, 1.55, 0.1
    a, b = syn.trapezoid_fourier(depth, eps, ramp, n_harm=10)
    h = np.arange(1, 11)
    alpha = 2 * depth * (1 - np.exp(-2j * np.pi * h * (eps - 1))) / (2j * np.pi * h) * np.sinc(h * ramp)
    np.testing.assert_allclose(a, alpha.real, atol=1e-6)
    np.testing.assert_allclose(b, -alpha.imag, atol=1e-6)


def test_cubic_freewheel_form_has_the_drawn_stiffening(rdu1):
    """The cubic law's tangent stiffness at the rated freewheel torque is the drawn factor × k₀ (finite differences
    of the law, a root found by SciPy)."""
    import jax.numpy as jnp
    import scipy.optimize

    from torsion_jax.model import elements as el
    from torsion_jax.model.drive_unit import static_element_loads

    m, p = syn.add_effect(rdu1, "freewheel_nonlinear_stiffness", "freewheel", np.random.default_rng(3), form="cubic")
    assert p["law"] == "cubic" and syn.RANGES["freewheel_nonlinear_stiffness"][0] <= p["stiffening_at_rated"] <= 3.0
    t = float(static_element_loads(rdu1, 4.0)[ELEMENTS.index("freewheel")])
    T = lambda x: float(el._drive_torque(m.freewheel_law, jnp.asarray(x)))  # noqa: E731
    th = scipy.optimize.brentq(lambda x: T(x) - t, 1e-9, 1.0, xtol=1e-15)
    k = (T(th * (1 + 1e-6)) - T(th * (1 - 1e-6))) / (2e-6 * th)
    assert k / float(rdu1.stiffness.freewheel) == pytest.approx(p["stiffening_at_rated"], rel=1e-5)
    with pytest.raises(tj.InputError, match="form 'square'"):
        syn.add_effect(rdu1, "freewheel_nonlinear_stiffness", "freewheel", np.random.default_rng(3), form="square")


def test_two_stage_freewheel_form_has_its_knee_and_the_drawn_stiffening(rdu1):
    """The two-stage law: the design stiffness k₀ well below its knee, the drawn factor × k₀ at the rated freewheel
    torque (finite differences of the law, the twist found by SciPy), and its tangent is not the candidate's
    k₀ (1 + T/T_ref), which rises linearly from zero torque."""
    import jax.numpy as jnp
    import scipy.optimize

    from torsion_jax.model import elements as el
    from torsion_jax.model.drive_unit import static_element_loads

    m, p = syn.add_effect(rdu1, "freewheel_nonlinear_stiffness", "freewheel", np.random.default_rng(3),
                          form="two_stage")
    assert p["law"] == "two_stage"
    k0 = float(rdu1.stiffness.freewheel)
    T = lambda x: float(el._drive_torque(m.freewheel_law, jnp.asarray(x)))  # noqa: E731

    def tangent(torque):
        th = scipy.optimize.brentq(lambda x: T(x) - torque, 1e-12, 1.0, xtol=1e-15)
        return (T(th * (1 + 1e-6)) - T(th * (1 - 1e-6))) / (2e-6 * th)

    t = float(static_element_loads(rdu1, 4.0)[ELEMENTS.index("freewheel")])
    assert tangent(t) / k0 == pytest.approx(p["stiffening_at_rated"], rel=1e-4)
    assert tangent(0.1 * p["knee_torque_Nm"]) / k0 == pytest.approx(1.0, rel=1e-3)
    assert tangent(0.5 * p["knee_torque_Nm"]) / k0 == pytest.approx(1.0, rel=0.05)  # flat below the knee
