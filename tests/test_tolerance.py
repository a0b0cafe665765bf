"""Tolerance Monte Carlo: Sobol estimators against closed forms, the model study against the linearised estimate,
resonance probabilities against an independent count, and validation of the tolerance file."""

import math

import numpy as np
import pytest

import torsion_jax as tj
from torsion_jax import tolerance as tol
from torsion_jax.errors import InputError
from torsion_jax.model.orders import excitation_orders


def test_sobol_linear_function_closed_form():
    """f = Σ a_i x_i, independent x_i: S_i = S_Ti = a_i² σ_i² / Σ_j a_j² σ_j²."""
    dists = [tol.Distribution.normal("a.x1", 2.0, 0.5), tol.Distribution.uniform("a.x2", -1.0, 3.0),
             tol.Distribution.normal("a.x3", 0.0, 0.2), tol.Distribution.uniform("a.x4", 10.0, 10.5)]
    a = np.array([3.0, 1.0, -2.0, 0.5])
    sig = np.array([d.sigma for d in dists])
    exact = a**2 * sig**2 / np.sum(a**2 * sig**2)
    res = tol.sobol_indices(lambda x: (x @ a)[:, None], dists, n=8192, seed=1)
    np.testing.assert_allclose(res.first[0], exact, atol=0.01)
    np.testing.assert_allclose(res.total[0], exact, atol=0.01)
    assert np.all(res.first_se[0] < 0.02)
    np.testing.assert_allclose(tol.linearised_indices(a[None], sig)[0], exact, rtol=1e-13)
    assert sig[1] == pytest.approx(4.0 / math.sqrt(12.0), rel=1e-15)


def test_sobol_ishigami_closed_form():
    """Ishigami function (a = 7, b = 0.1, x_i ~ U(−π, π)): the classic non-additive check of the estimators."""
    aa, bb = 7.0, 0.1
    dists = [tol.Distribution.uniform(f"i.x{k}", -math.pi, math.pi) for k in range(3)]

    def f(x):
        return (np.sin(x[:, 0]) + aa * np.sin(x[:, 1]) ** 2 + bb * x[:, 2] ** 4 * np.sin(x[:, 0]))[:, None]

    V = aa**2 / 8 + bb * math.pi**4 / 5 + bb**2 * math.pi**8 / 18 + 0.5
    V1 = 0.5 * (1 + bb * math.pi**4 / 5) ** 2
    V2 = aa**2 / 8
    V13 = bb**2 * math.pi**8 * (1 / 18 - 1 / 50)
    res = tol.sobol_indices(f, dists, n=16384, seed=2)
    np.testing.assert_allclose(res.first[0], [V1 / V, V2 / V, 0.0], atol=0.03)
    np.testing.assert_allclose(res.total[0], [(V1 + V13) / V, V2 / V, V13 / V], atol=0.03)


def test_truncated_normal_and_uniform_moments():
    u = (np.arange(200000) + 0.5) / 200000
    d = tol.Distribution.normal("stiffness.mesh1", 8e6, 4e5)
    x = d.ppf(u)
    assert x.mean() == pytest.approx(8e6, rel=1e-9)
    assert x.std() == pytest.approx(4e5, rel=2e-4)  # truncation at ±5σ: −1.5e-5 relative in the variance
    assert x.min() >= 8e6 - 5 * 4e5 and x.max() <= 8e6 + 5 * 4e5
    d = tol.Distribution.uniform("stiffness.chain", 1.0, 3.0)
    assert d.ppf(u).std() == pytest.approx(d.sigma, rel=1e-6)


@pytest.fixture(scope="session")
def spec_small(rdu1):
    data = {
        "settings": {"samples": 512, "seed": 4, "band_pct": 3.0, "rpm": [900.0, 2600.0]},
        "stiffness": {"mesh1": {"distribution": "normal", "rel_std": 0.01},
                      "freewheel": {"distribution": "uniform", "rel": 0.02},
                      "chain": {"distribution": "normal", "std": 1.0e4}},
        "inertia": {"rotor": {"distribution": "uniform", "low": 1.48e-4, "high": 1.52e-4}},
    }
    return tol.parse_tolerances(data, rdu1, "test.toml")


@pytest.fixture(scope="session")
def study(rdu1, spec_small):
    return tol.tolerance_study(rdu1, spec_small)


def test_sobol_of_modes_matches_linearised_estimate_for_small_tolerances(study):
    """Small tolerances: f is near-linear over them, so first-order Sobol ≈ (∂f/∂p σ)²/Var f for every mode."""
    S = study.sobol.first[:7]
    np.testing.assert_allclose(S, study.linear, atol=0.03)
    np.testing.assert_allclose(study.sobol.total[:7], study.linear, atol=0.03)
    # the first-order indices of a near-additive response sum to ~1
    np.testing.assert_allclose(S.sum(axis=1), 1.0, atol=0.03)
    assert study.ranking[0]["parameter"] in study.names
    assert study.frequencies_hz.shape == (2 * 512, 7)


def test_frequency_gradient_against_finite_differences(rdu1):
    names = ["stiffness.mesh1", "inertia.rotor"]
    g = tol.frequency_gradient(rdu1, names)
    for j, n in enumerate(names):
        p = float(tj.get_param(rdu1, n))
        # h = 1e-3 p: truncation error ~ (h/p)² = 1e-6 relative; a smaller h drowns the low modes in the eigh
        # round-off (~ eps · λ_max, i.e. 1e-10 Hz on the 20 Hz mode)
        h = 1e-3 * p
        fp = np.asarray(tj.frequencies_hz(tj.set_params(rdu1, {n: p + h})))
        fm = np.asarray(tj.frequencies_hz(tj.set_params(rdu1, {n: p - h})))
        np.testing.assert_allclose(g[:, j], (fp - fm) / (2 * h), rtol=1e-5, atol=1e-9 * np.abs(g[:, j]).max())


def test_probability_near_order_against_independent_count(rdu1, study):
    orders = [o.order for o in excitation_orders(rdu1)]
    lo, hi = study.rpm[0] / 60, study.rpm[1] / 60
    band = study.band_pct / 100
    f = study.frequencies_hz
    # |f − kn| ≤ band·f for some n in [lo, hi]  ⇔  f(1 − band)/k ≤ hi and f(1 + band)/k ≥ lo
    near = np.zeros(f.shape, bool)
    for k in orders:
        near |= (f * (1 - band) / k <= hi) & (f * (1 + band) / k >= lo)
    np.testing.assert_array_equal(study.p_near, near.mean(axis=0))
    assert study.p_any == pytest.approx(near.any(axis=1).mean(), abs=1e-15)


def test_summary_is_json_ready(study):
    import json

    from torsion_jax.outputs import to_json

    s = json.loads(to_json(study.summary()))
    assert s["schema"] == "torsion-jax/tolerance/1" and len(s["modes"]) == 7
    m1 = s["modes"][0]
    assert m1["p05_hz"] <= m1["p50_hz"] <= m1["p95_hz"]


BASE = '[stiffness]\nmesh1 = { distribution = "normal", rel_std = 0.05 }\n'


@pytest.mark.parametrize(
    "text, match",
    [
        ('[stiffness]\nmesh9 = { distribution = "normal", rel_std = 0.05 }\n', "not a parameter"),
        ('[stiffness]\nmesh1 = { distribution = "gamma", rel_std = 0.05 }\n', "distribution"),
        ('[stiffness]\nmesh1 = { distribution = "normal" }\n', "exactly one"),
        ('[stiffness]\nmesh1 = { distribution = "normal", std = 1.0, rel_std = 0.1 }\n', "exactly one"),
        ('[stiffness]\nmesh1 = { distribution = "normal", rel_std = -0.1 }\n', "positive"),
        ('[stiffness]\nmesh1 = { distribution = "normal", rel_std = 0.3 }\n', "mean/5"),
        ('[stiffness]\nmesh1 = { distribution = "uniform", low = 2.0, high = 1.0 }\n', "low < high"),
        ('[stiffness]\nmesh1 = { distribution = "uniform", low = 1.0 }\n', "low and high"),
        ('[stiffness]\nmesh1 = { distribution = "uniform", rel = 1.5 }\n', "0 < rel < 1"),
        ('[stiffness]\nmesh1 = { distribution = "uniform", low = -1.0, high = 1.0 }\n', "positive"),
        ('[stiffness]\nmesh1 = { distribution = "normal", sd = 0.1 }\n', "unknown key"),
        ('[stiffness]\nmesh1 = 0.05\n', "inline table"),
        ('[stiffness]\nmesh1 = { distribution = "normal", std = "big" }\n', "finite number"),
        (BASE + '[settings]\nsamples = 3\n', "settings.samples"),
        (BASE + '[settings]\nrpm = [3000.0, 1000.0]\n', "settings.rpm"),
        (BASE + '[settings]\ncolour = 1\n', "unknown key"),
        ('[settings]\nseed = 1\n', "no parameter tolerances"),
        ('[stiffness\nmesh1 = 1', "not valid TOML"),
    ],
)
def test_bad_tolerance_files(tmp_path, rdu1, text, match):
    p = tmp_path / "tol.toml"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as ei:
        tol.load_tolerances(p, rdu1)
    assert str(p) in str(ei.value)
    assert p.read_text() == text


def test_missing_tolerance_file(tmp_path, rdu1):
    with pytest.raises(InputError, match="not found"):
        tol.load_tolerances(tmp_path / "none.toml", rdu1)
