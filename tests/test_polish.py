"""The diagnosis's fits converged to their stated tolerance (`likelihood.polish_fit`), checked against an independent
optimiser: SciPy's `least_squares` (trust-region reflective) on the same residuals reaches the same optimum."""

import numpy as np
import pytest
import scipy.optimize

import torsion_jax as tj
from torsion_jax.diagnosis import core
from torsion_jax.diagnosis import likelihood as lk
from torsion_jax.diagnosis import parameters as dp
from torsion_jax.model.drive_unit import ELEMENTS


@pytest.fixture(scope="module")
def one_run(rdu1):
    """The RDU-1 campaign's first steady run as a likelihood problem, its measurement chain started as the diagnosis
    starts it."""
    folder = tj.bundled_path("rdu1/campaign")
    meas = [tj.read_measurement(p) for p in sorted(folder.glob("*.json"))]
    steady = [m for m in meas if m.run == "steady"][:1]
    prob, _, _ = core.build_problem(rdu1, steady)
    return prob


def test_polish_reaches_the_optimum_of_scipy_least_squares(one_run):
    """The measurement chain and the freewheel stiffness freed, from a start 20 % off in the stiffness and after a
    short Adam run (as a fold fit is made): the polish ends with its decrement under `POLISH_TOL`, and SciPy's
    least_squares started at the polished point, run to its own tight tolerance, finds no lower likelihood there
    (within 2e-3 nats) and the same stiffness (within 1e-3 in log): a local optimum by an independent optimiser.
    (Started at the Adam point instead, SciPy's trust region jumps to another basin, the freewheel ×2.5 against
    ×1.34, 1,900 nats lower: the polish converges where the fit's start put it; choosing among basins is the start
    grid's job.)"""
    prob = one_run
    z0 = dp.host(dp.neutral_theta(len(prob.ctx.emag), prob.log_floor0, prob.noise0))
    j = ELEMENTS.index("freewheel")
    entry = ("log_stiffness", (j,))
    start = dp.set_entries(z0, {entry: np.log(0.8)})
    mask = dp.union(dp.nuisance_mask(z0), dp.mask(z0, [entry]))
    W = lk.all_weights(prob)
    adam, v_adam = lk.fit(start, mask, prob, W, 20, polish=False)
    pol, v_pol, info = lk.polish_fit(adam, mask, prob, W)
    assert info["converged"] and info["decrement"] < lk.POLISH_TOL
    assert v_pol <= v_adam

    like = dp.host(pol)
    x0 = np.asarray(dp.ravel(like), dtype=np.float64)
    index = np.flatnonzero(np.asarray(dp.ravel(mask)) > 0)

    def fun(x):
        z = x0.copy()
        z[index] = x
        return lk.standardised_residuals(z, prob, like, W)

    ref = scipy.optimize.least_squares(fun, x0[index], method="trf", ftol=1e-12, xtol=1e-12, gtol=1e-12,
                                       max_nfev=400)
    v_ref = 0.5 * float(ref.fun @ ref.fun)
    assert v_pol <= v_ref + 2e-3, (v_pol, v_ref)
    k = int(np.flatnonzero(index == np.flatnonzero(np.asarray(dp.ravel(dp.mask(z0, [entry]))) > 0)[0])[0])
    assert float(dp.get(pol, entry)) == pytest.approx(ref.x[k], abs=1e-3)
    # the value it reports is the likelihood's own (`nll` on the compiled program)
    assert v_pol == pytest.approx(lk.nll_host(pol, prob, W), rel=1e-10)


def test_the_sensor_floors_share_one_pair_of_evaluations(one_run):
    """The grouped Jacobian (all floors perturbed together, each column cut to its run and channel) equals the
    column-by-column one exactly: a floor changes its own channel only."""
    prob = one_run
    z0 = dp.host(dp.neutral_theta(len(prob.ctx.emag), prob.log_floor0, prob.noise0))
    W = lk.all_weights(prob)
    x = np.asarray(dp.ravel(z0), dtype=np.float64)
    index = np.flatnonzero(np.asarray(dp.ravel(dp.nuisance_mask(z0))) > 0)
    grouped = lk.jacobian(x, index, prob, z0, W)
    cols = []
    for j in index:
        e = np.zeros_like(x)
        e[j] = lk.FD_STEP
        cols.append((lk.standardised_residuals(x + e, prob, z0, W) - lk.standardised_residuals(x - e, prob, z0, W))
                    / (2 * lk.FD_STEP))
    np.testing.assert_allclose(grouped, np.stack(cols, axis=1), rtol=0, atol=1e-9 * np.max(np.abs(grouped)))
