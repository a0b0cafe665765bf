"""The accepted causes' estimates (`diagnosis.estimates`) against closed forms: the delta method and the ripple
orders' resolution on a stated covariance, and the clearance's profile refinement on a profile of known minimum and
curvature. (Their coverage of real sizes is tested on the calibration units, tests/test_diagnose_calibration.py.)"""

import math

import numpy as np
import pytest

from torsion_jax.diagnosis import estimates as E
from torsion_jax.diagnosis import parameters as dp
from torsion_jax.diagnosis.candidates import Candidate
from torsion_jax.model.drive_unit import ELEMENTS


def _entries_cov(z, entries, variances):
    """(index, cov) of `covariance`'s form: the given entries of `z`, independent, with the given variances."""
    index = np.asarray([_pos(z, e) for e in entries])
    order = np.argsort(index)
    return index[order], np.diag(np.asarray(variances, dtype=float)[order])


def _pos(z, entry):
    """The position of `entry` in the raveled `Theta`."""
    return int(np.flatnonzero(np.asarray(dp.ravel(dp.mask(dp.host(z), [entry]))) > 0)[0])


def test_ratio_and_its_interval_by_the_delta_method():
    z = dp.host(dp.neutral_theta(2))
    j = ELEMENTS.index("rotorshaft")
    z = dp.set_entries(z, {("log_stiffness", (j,)): math.log(0.8)})
    cand = Candidate("parameter_error", "stiffness.rotorshaft", free=[("log_stiffness", (j,))])
    index, cov = _entries_cov(z, [("log_stiffness", (j,))], [0.01**2])
    (e,) = E.cause_estimates(cand, z, index, cov, None, (24.0, 48.0))
    assert e["name"] == "ratio" and e["unit"] == "1"
    assert e["value"] == pytest.approx(0.8, rel=1e-12)
    assert e["std_error"] == pytest.approx(0.8 * 0.01, rel=1e-12)  # d exp(θ) = exp(θ) dθ
    lo, hi = e["interval_95"]
    assert lo == pytest.approx(0.8 * math.exp(-1.959964 * 0.01), rel=1e-6)
    assert hi == pytest.approx(0.8 * math.exp(1.959964 * 0.01), rel=1e-6)


def test_only_the_ripple_orders_resolved_from_zero_are_listed():
    """Order 24 at (3, 4) with unit variances: |a| = 5, Wald 25 > χ²₂(0.999) = 13.8, listed with σ_a = 1 (the
    gradient of |a| is the unit vector). Order 48 at (0.5, 0): Wald 0.25, not listed."""
    z = dp.host(dp.neutral_theta(2))
    z = dp.replace(z, ripple=np.array([[3.0, 4.0], [0.5, 0.0]]), ripple_law=np.array(1.0))
    entries = [("ripple", (0, 0)), ("ripple", (0, 1)), ("ripple", (1, 0)), ("ripple", (1, 1))]
    index, cov = _entries_cov(z, entries, [1.0, 1.0, 1.0, 1.0])
    cand = Candidate("motor_torque_ripple", "motor", free=entries)
    est = E.cause_estimates(cand, z, index, cov, None, (24.0, 48.0))
    assert [e["name"] for e in est] == ["order_24_rel"]
    assert est[0]["value"] == pytest.approx(5 * dp.RIPPLE_REL_UNIT)
    assert est[0]["std_error"] == pytest.approx(1 * dp.RIPPLE_REL_UNIT)


def test_the_clearance_from_a_profile_of_known_minimum_and_curvature():
    """nll(b) = A (ln b − ln b*)² with b* = 27 µm between grid points: the refinement finds b* to its tolerance, and
    Var(ln b) = c·φ/(2A) + CLEARANCE_MODEL_SD² (the closed form of the parabola's curvature)."""
    grid = 2e-6 * 10 ** (np.arange(5) / 2)
    A, b_star, c, phi = 800.0, 27e-6, 1.9, 2.0
    est, b = E.refine_clearance(lambda x: A * (math.log(x) - math.log(b_star)) ** 2, grid, c_bins=c, phi=phi)
    assert abs(math.log(b / b_star)) < E.CLEARANCE_XATOL
    assert est["value"] == b and est["unit"] == "m"
    s = math.sqrt(c * phi / (2 * A) + E.CLEARANCE_MODEL_SD**2)
    assert est["std_error"] == pytest.approx(b * s, rel=1e-3)


def test_a_clearance_at_the_grid_edge_is_not_resolved():
    grid = 2e-6 * 10 ** (np.arange(5) / 2)
    est, b = E.refine_clearance(lambda x: -math.log(x), grid, c_bins=1.9, phi=1.0)  # falls all the way to 200 µm
    assert b == pytest.approx(grid[-1]) and est["std_error"] is None
    assert "not resolved" in E.estimate_text(est)


def test_the_stiffness_variation_depth_carries_its_shape_uncertainty():
    """depth = half the rectangle's step p₀, Var(ln depth) = Var(p₀)/p₀² + MSV_SHAPE_SD² (closed form)."""
    z = dp.host(dp.neutral_theta(2))
    z = dp.set_entries(z, {("msv", (1, 0)): 0.2})
    index, cov = _entries_cov(z, [("msv", (1, 0))], [0.01**2])
    cand = Candidate("mesh_stiffness_variation", "mesh2", free=[("msv", (1, 0))])
    (e,) = E.cause_estimates(cand, z, index, cov, None, (24.0,))
    s = math.sqrt((0.01 / 0.2) ** 2 + E.MSV_SHAPE_SD**2)
    assert e["name"] == "depth" and e["value"] == pytest.approx(0.1)
    assert e["std_error"] == pytest.approx(0.1 * s)
    assert e["interval_95"][0] == pytest.approx(0.1 * math.exp(-1.959964 * s), rel=1e-6)


def test_the_bearing_stiffness_carries_its_law_uncertainty():
    """k_b = exp(θ), Var(ln k_b) = Var(θ) + BEARING_MODEL_SD² (closed form), the interval in log space."""
    z = dp.host(dp.neutral_theta(2))
    z = dp.set_entries(z, {("log_bearing", (0,)): math.log(5e7)})
    index, cov = _entries_cov(z, [("log_bearing", (0,))], [0.003**2])
    cand = Candidate("bearing_compliance", "mesh1", free=[("log_bearing", (0,))])
    (e,) = E.cause_estimates(cand, z, index, cov, None, (24.0,))
    s = math.sqrt(0.003**2 + E.BEARING_MODEL_SD**2)
    assert e["name"] == "bearing_stiffness_N_per_m" and e["value"] == pytest.approx(5e7)
    assert e["std_error"] == pytest.approx(5e7 * s)
    assert e["interval_95"][1] == pytest.approx(5e7 * math.exp(1.959964 * s), rel=1e-6)


def test_a_refinement_whose_simulations_fail_keeps_the_grid_point():
    """Every clearance off the grid fails (inf): the estimate is the grid's best point, evaluated at the grid's own
    value (so the search finds the simulation it made for it)."""
    grid = [2e-6 * 10 ** (k / 2) for k in range(5)]
    seen = []

    def nll(b):
        seen.append(b)
        return 100.0 * (math.log(b) - math.log(20e-6)) ** 2 if b in grid else float("inf")

    est, b = E.refine_clearance(nll, grid, c_bins=1.9, phi=1.0)
    assert b == grid[2] and est["value"] == grid[2]
    assert seen[:5] == grid  # the grid's own floats, not exp(log(b))


def test_the_clearance_does_not_move_with_a_chaotic_simulation():
    """The rattle of a clearance is a chaotic transient: a clearance 1e-12 away simulates other impacts. Modelled by
    a profile whose fine structure depends on the exact clearance; two profiles 1e-9 apart in their smooth part (a
    perturbed start) give the same clearance and estimate, because the refinement evaluates on its lattice."""
    grid = [2e-6 * 10 ** (k / 2) for k in range(5)]

    def profile(eps):
        return lambda b: (800.0 * (math.log(b) - math.log(27e-6)) ** 2 * (1.0 + eps)
                          + 3.0 * math.sin(1e12 * b))  # the chaotic part: changes at 1e-12 m

    (e0, b0), (e1, b1) = (E.refine_clearance(profile(eps), grid, c_bins=1.9, phi=2.0) for eps in (0.0, 1e-9))
    assert b0 == b1 and e0["value"] == e1["value"]
    assert e1["std_error"] == pytest.approx(e0["std_error"], rel=1e-6)  # the curvature scales with 1 + 1e-9
    x = math.log(b0) / E.CLEARANCE_LATTICE
    assert b0 in grid or abs(x - round(x)) < 1e-9  # on the lattice (or a grid point)


def test_other_optima_the_data_do_not_reject_widen_the_interval():
    est = [{"name": "torque_ref_Nm", "value": 80.0, "std_error": 4.0, "unit": "N m", "interval_95": [72.0, 88.0]},
           {"name": "k0_Nm_per_rad", "value": 1000.0, "std_error": 20.0, "unit": "N m/rad",
            "interval_95": [960.0, 1040.0]}]
    again = [{"name": "torque_ref_Nm", "value": 81.0}, {"name": "k0_Nm_per_rad", "value": 1004.0}]  # within ½ SE
    other = [{"name": "torque_ref_Nm", "value": 61.0}, {"name": "k0_Nm_per_rad", "value": 1000.0000001}]
    E.cover_other_optima(est, [again, other])
    t, k = est
    assert t["other_optima"] == [61.0] and t["interval_95"] == [61.0, 88.0]
    assert t["std_error"] == pytest.approx(19.0 / 1.959964, rel=1e-5)
    # the other optimum's k0 is the estimate's own value: listed (it belongs to another optimum) but within the interval
    assert k["other_optima"] == [1000.0000001] and k["std_error"] == 20.0 and k["interval_95"] == [960.0, 1040.0]
    assert E.other_optimum_threshold(2) == pytest.approx(5.991, abs=1e-3)
