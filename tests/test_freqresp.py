"""Frequency-domain model: response PSD against independent references (numpy assembly, the transient simulator seen
through the JAX Welch, brute-force kernel quadrature), gradients against finite differences, jit/vmap equality."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import torsion_jax as tj
from torsion_jax import freqresp as fr
from torsion_jax.problem import narrow_mode_region

FS = 20480.0
NPERSEG = 8192
DF = FS / NPERSEG


def _numpy_matrices(model):
    """M, C, D of the 8-DOF chain assembled in numpy straight from the design values (PHYSICS.md §1 element rule)."""
    J = np.array([float(getattr(model.inertia, d)) for d in tj.DOFS])
    r = {k: float(getattr(model.radius, k)) for k in ("pinion1", "wheel1", "pinion2", "wheel2", "chainring", "sprocket")}
    elems = [
        ("rotorshaft", 0, 1, 1.0, 1.0),
        ("mesh1", 1, 2, r["pinion1"], r["wheel1"]),
        ("intermediate_shaft", 2, 3, 1.0, 1.0),
        ("mesh2", 3, 4, r["pinion2"], r["wheel2"]),
        ("freewheel", 4, 5, 1.0, 1.0),
        ("driveshaft", 5, 6, 1.0, 1.0),
        ("chain", 6, 7, r["chainring"], r["sprocket"]),
    ]
    C = np.zeros((8, 8))
    D = np.zeros((8, 8))
    for name, a, b, ra, rb in elems:
        blk = np.array([[ra * ra, -ra * rb], [-ra * rb, rb * rb]])
        C[np.ix_([a, b], [a, b])] += float(getattr(model.stiffness, name)) * blk
        D[np.ix_([a, b], [a, b])] += float(getattr(model.damping, name)) * blk
    G = (r["wheel1"] / r["pinion1"]) * (r["wheel2"] / r["pinion2"]) * (r["sprocket"] / r["chainring"])
    return np.diag(J), C, D, G


def test_response_psd_matches_numpy(rdu1):
    T, rpm = 4.0, 1680.0
    f = np.linspace(3.0, 4900.0, 701)
    S = np.asarray(fr.response_psd(rdu1, T, rpm, f, dofs=("rotor", "driveshaft", "sprocket"), include_tones=False))
    M, C, D, G = _numpy_matrices(rdu1)
    w1 = rpm * 2 * math.pi / 60
    D[7, 7] += T * G**2 / w1  # bench load b = T G / ω8 = T G² / ω1
    ex = rdu1.excitation
    ST = float(ex.motor_torque_noise_Nm) ** 2 / float(ex.noise_bandwidth_hz)
    ref = np.empty((f.size, 3))
    b = np.zeros(8)
    b[0] = 1.0
    for k, fk in enumerate(f):
        w = 2 * math.pi * fk
        x = np.linalg.solve(C - w * w * M + 1j * w * D, b)
        ref[k] = np.abs(1j * w * x[[0, 5, 7]]) ** 2 * ST
    np.testing.assert_allclose(S, ref, rtol=1e-9)
    # angle channel: |H|² S_T, i.e. the velocity PSD / ω²
    Sa = np.asarray(fr.response_psd(rdu1, T, rpm, f, dofs=("rotor",), quantity="angle", include_tones=False))
    np.testing.assert_allclose(Sa[:, 0], ref[:, 0] / (2 * math.pi * f) ** 2, rtol=1e-9)
    # above the noise bandwidth there is no broadband response
    assert np.all(np.asarray(fr.response_psd(rdu1, T, rpm, [5200.0, 7000.0], include_tones=False)) == 0.0)


def test_hann_kernel_properties():
    u0 = np.linspace(-0.5, 0.5, 11)
    k = np.arange(-400, 401)
    sums = np.array([np.sum(np.asarray(fr.hann_kernel(k - u))) for u in u0])
    np.testing.assert_allclose(sums, 1.0, atol=1e-6)  # a tone's bins hold its power wherever it sits
    # against the exact finite-N periodic Hann |W|² / (N Σw²)
    N = 4096
    n = np.arange(N)
    w = 0.5 - 0.5 * np.cos(2 * np.pi * n / N)
    u = np.array([0.0, 0.3, 0.5, 1.0, 1.7, 2.5, 3.2])
    W = np.array([np.sum(w * np.exp(-2j * np.pi * uu * n / N)) for uu in u])
    exact = np.abs(W) ** 2 / (N * np.sum(w * w))
    np.testing.assert_allclose(np.asarray(fr.hann_kernel(u)), exact, rtol=2e-3, atol=1e-9)


def test_tone_line_matches_jax_welch_of_a_tone():
    spectra = pytest.importorskip("torsion_jax.spectra")
    rng = np.random.default_rng(3)
    t = np.arange(int(2.0 * FS)) / FS
    f0, A = 371.3, 0.7  # off-bin on purpose (bin 2.5 Hz)
    x = A * np.sin(2 * np.pi * f0 * t + rng.uniform(0, 2 * np.pi))
    f, P = spectra.welch(jnp.asarray(x), FS, NPERSEG)
    P = np.asarray(P)
    near = np.abs(f - f0) < 4 * DF
    line = (A**2 / 2) * np.asarray(fr.hann_kernel((f[near] - f0) / DF)) / DF
    np.testing.assert_allclose(P[near], line, rtol=2e-2, atol=1e-6 * line.max())
    # a one-bin line gets the neighbouring bins wrong by far more
    k = np.argmin(np.abs(f - f0))
    assert abs(P[k] - (A**2 / 2) / DF) / P[k] > 0.3


@pytest.fixture(scope="session")
def sims(rdu1):
    sim = pytest.importorskip("torsion_jax.simulate")
    quiet = sim.simulate(rdu1, 4.0, 1680.0, 2.0, seed=5, noise=False, name="quiet")
    noisy = sim.simulate(rdu1, 4.0, 1680.0, 2.0, seed=6, name="noisy")
    return quiet, noisy


def test_order_lines_match_transient_simulator(rdu1, sims):
    """Noise-free transient (TE, chain polygon, rotor order 1 only) through the JAX Welch vs the modelled lines."""
    spectra = pytest.importorskip("torsion_jax.spectra")
    quiet, _ = sims
    f, P = spectra.welch(jnp.asarray(quiet.data.T), FS, NPERSEG)
    P = np.asarray(P).T
    # the lines alone: the noise-free run has no broadband part
    S = np.asarray(fr.response_psd(rdu1, 4.0, 1680.0, f[1:], df_hz=DF)) - np.asarray(
        fr.response_psd(rdu1, 4.0, 1680.0, f[1:], df_hz=DF, include_tones=False)
    )
    lines = fr.tonal_forcing(rdu1, 4.0, 1680.0 * 2 * math.pi / 60)
    checked = 0
    for name, f0, _ in lines:
        f0 = float(f0)
        near = np.abs(f[1:] - f0) <= 1.5 * DF
        for c in range(2):
            meas = P[1:][near, c].sum()
            model = S[near, c].sum()
            if meas < 1e3 * P[1:][:, c].min():  # a line buried in the leakage of others: nothing to compare
                continue
            assert abs(math.log(model / meas)) < 0.035, (name, c, model, meas)  # 0.15 dB
            checked += 1
    assert checked >= 8


def test_broadband_psd_matches_transient_simulator(rdu1, sims):
    """Noisy transient through the JAX Welch: the Welch-consistent model PSD is unbiased (log-PSD residual mean ≈ the
    known Welch bias ψ(K) − ln K) and its scatter is the Welch log-variance."""
    from scipy.special import digamma, polygamma

    spectra = pytest.importorskip("torsion_jax.spectra")
    _, noisy = sims
    f, P = spectra.welch(jnp.asarray(noisy.data.T), FS, NPERSEG)
    P = np.asarray(P).T
    band = (f > 10.0) & (f < 4800.0)
    S = np.asarray(fr.response_psd(rdu1, 4.0, 1680.0, f[band], df_hz=DF, fine_below_hz=60.0, oversample=16))
    r = np.log(P[band]) - np.log(S)
    K = 1 + (noisy.n_samples - NPERSEG) // (NPERSEG // 2)
    bias = digamma(K) - math.log(K)
    for c in range(2):
        assert abs(np.median(r[:, c]) - bias) < 0.12, c
        assert np.sqrt(np.mean((r[:, c] - bias) ** 2)) < 2.0 * np.sqrt(polygamma(1, K)), c


def test_kernel_smoothing_against_brute_force(rdu1):
    """The plan's fine quadrature of a narrow resonance equals a brute-force convolution with the Hann kernel, also
    in the drive shaft's dip at 30 Hz, 4 bins above the light-load freewheel mode (3.4 % lost when the kernel was cut
    at ±4 bins; 0.17 % at ±8); and the diagnosis's entry (`welch_psd_model` with `fine_bins`) gives the same."""
    T, rpm = 0.03, 1680.0  # light load: the freewheel mode near 20 Hz is narrow (ζf ≈ 0.35 Hz ≪ df)
    fb = np.arange(5, 30) * DF
    S = np.asarray(fr.response_psd(rdu1, T, rpm, fb, df_hz=DF, fine_below_hz=80.0, oversample=32, include_tones=False))
    nu = np.arange(0.01, 100.0, 0.005)
    Sn = np.asarray(fr.response_psd(rdu1, T, rpm, nu, include_tones=False))
    ref = np.array([np.trapezoid(Sn * fr.hann_kernel_np((fk - nu) / DF)[:, None], nu, axis=0) / DF for fk in fb])
    np.testing.assert_allclose(S, ref, rtol=5e-3)
    D = fr.welch_psd_model(rdu1, T, rpm * 2 * math.pi / 60, jnp.asarray(fb), dofs=("rotor", "driveshaft"),
                           quantities=("angular_velocity",) * 2, segment_s=1.0 / DF, record_s=4.0,
                           include_tones=False, fine_bins=fb.size, oversample=32)
    np.testing.assert_allclose(np.asarray(D), ref, rtol=5e-3)
    # at the bins' centres (no kernel) the 15 Hz bin, two bins under the mode, is 16 dB short
    C = fr.welch_psd_model(rdu1, T, rpm * 2 * math.pi / 60, jnp.asarray(fb), dofs=("rotor", "driveshaft"),
                           quantities=("angular_velocity",) * 2, segment_s=1.0 / DF, record_s=4.0, include_tones=False)
    k15 = int(np.argmin(np.abs(fb - 15.0)))
    assert 10 * np.log10(ref[k15, 0] / float(C[k15, 0])) > 10.0


def test_gradient_matches_finite_differences(rdu1):
    f = np.arange(4, 2000, 7) * DF

    def loss(logk):
        m = tj.set_params(rdu1, {"stiffness.chain": jnp.exp(logk[0]), "damping.mesh1": jnp.exp(logk[1])})
        S = fr.response_psd(m, 4.0, 1680.0, f, df_hz=DF, fine_below_hz=60.0)
        return jnp.sum(jnp.log(S + 1e-12))

    x0 = jnp.log(jnp.asarray([1.0e6, 32.0]))
    g = np.asarray(jax.grad(loss)(x0))
    h = 1e-5
    fd = np.array([(loss(x0.at[i].add(h)) - loss(x0.at[i].add(-h))) / (2 * h) for i in range(2)])
    np.testing.assert_allclose(g, fd, rtol=1e-5)


def test_jit_vmap_equal_eager(rdu1):
    plan = fr.make_plan(np.arange(4, 400) * DF, DF, fine_below_hz=40.0, oversample=8)

    def S(k):
        m = tj.set_params(rdu1, {"stiffness.freewheel": k})
        return fr.psd_from_plan(m, 1.0, 1680.0, plan)

    ks = jnp.asarray([800.0, 1000.0, 1300.0])
    eager = np.stack([np.asarray(S(k)) for k in ks])
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(S))(ks)), eager, rtol=1e-12)


def test_linearized_linear_model(rdu1):
    M, C, D = fr.linearized(rdu1, 4.0, 1680.0)
    M0, C0, D0 = tj.model_matrices(rdu1)
    b = float(tj.load_damping(rdu1, 4.0, 1680.0 * 2 * math.pi / 60))
    np.testing.assert_array_equal(np.asarray(C), np.asarray(C0))
    expect = np.zeros((8, 8))
    expect[7, 7] = b
    np.testing.assert_allclose(np.asarray(D - D0), expect, atol=1e-15)


def test_linearized_nonlinear_freewheel_uses_tangent():
    """With a stiffening freewheel law the tangent stiffness at the static load is the law's slope there, and the
    static twist carries the transmitted torque."""
    el = pytest.importorskip("torsion_jax.model.elements")
    from torsion_jax.design import design_from_dict, read_toml
    from torsion_jax.model.drive_unit import coupling_matrix, static_element_loads

    data = read_toml(tj.bundled_path("rdu1"))
    data["freewheel_law"] = {"law": "exponential", "k0": 600.0, "torque_ref_Nm": 20.0}
    model = design_from_dict(data)
    for T in (0.5, 4.0):
        k_t, _ = fr.element_tangents(model, T)
        twist = fr.static_deflections(model, T)[4]
        Tfw = float(static_element_loads(model, T)[4])
        assert abs(float(el.freewheel_torque(model, twist)) - Tfw) <= 1e-8 * abs(Tfw)
        kf = float(el.freewheel_tangent(model, twist))
        assert abs(float(k_t[4]) - kf) <= 1e-9 * kf
        M, C, D = fr.linearized(model, T)
        G = np.asarray(coupling_matrix(model))
        np.testing.assert_allclose(np.asarray(C), G.T @ (np.asarray(k_t)[:, None] * G), rtol=1e-12)
    # the tangent stiffens with load
    assert float(fr.element_tangents(model, 4.0)[0][4]) > float(fr.element_tangents(model, 0.5)[0][4])


# --- order lines under rotor-speed fluctuation --------------------------------------------------------------------


def test_wandering_lines_reduce_to_hann_lines_without_noise_and_keep_line_power(rdu1):
    """Without motor noise the speed does not wander: the lag-domain line shape equals the Hann-kernel line bin for
    bin. With noise (light load: weak bench damping, strong wander) every line keeps its power and spreads."""
    f = np.arange(1, 1200) * 2.5
    quiet = tj.set_params(rdu1, {"excitation.motor_torque_noise_Nm": 1e-12})
    fixed = fr.psd_from_plan(quiet, 0.03, 1680.0, fr.make_plan(f, 2.5))
    wander = fr.psd_from_plan(quiet, 0.03, 1680.0, fr.make_plan(f, 2.5, record_s=2.0))
    # (the lag-domain shape is computed within ±LINE_LAGS/2 bins of a line; the Hann tails beyond are < 1e-8 of it)
    np.testing.assert_allclose(np.asarray(wander), np.asarray(fixed), rtol=1e-6, atol=1e-8 * float(np.max(fixed)))
    bb = fr.psd_from_plan(rdu1, 0.03, 1680.0, fr.make_plan(f, 2.5), include_tones=False)
    fixed = fr.psd_from_plan(rdu1, 0.03, 1680.0, fr.make_plan(f, 2.5)) - bb
    wander = fr.psd_from_plan(rdu1, 0.03, 1680.0, fr.make_plan(f, 2.5, record_s=2.0)) - bb
    np.testing.assert_allclose(np.sum(wander, 0), np.sum(fixed, 0), rtol=1e-3)
    # the mesh1 fundamental (a high order of the rotor) loses peak height to its skirts
    f_mesh = float(rdu1.teeth.pinion1) * 1680.0 / 60.0
    k = int(np.argmin(np.abs(f - f_mesh)))
    assert float(wander[k, 1]) < 0.9 * float(fixed[k, 1])
    assert float(wander[k + 6, 1]) > 10.0 * float(fixed[k + 6, 1])


# --- one forward model: the fit's and the diagnosis's entry, extensions, topologies ---------------------------------


def test_fit_and_diagnosis_entries_are_one_model(rdu1):
    """The fit's entry (`psd_from_plan`, bins fixed in a plan) and the diagnosis's (`welch_psd_model`, bins as arrays)
    compute the same expected Welch PSD on the same bins, with the measurement chain's noise shape and floors."""
    f = np.arange(8, 3000) * 2.5
    noise = jnp.asarray([0.1, -0.05, 1.4])
    floor = jnp.asarray([1e-9, 3.5e-11])
    for T in (0.03, 4.0):
        a = fr.psd_from_plan(rdu1, T, 1680.0, fr.make_plan(f, 2.5, record_s=2.0), noise=noise, floor=floor)
        b = fr.welch_psd_model(rdu1, T, 1680.0 * 2 * math.pi / 60, jnp.asarray(f), dofs=("rotor", "driveshaft"),
                               quantities=("angular_velocity",) * 2, segment_s=0.4, record_s=2.0, noise=noise,
                               floor=floor)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9)
        # with the kernel quadrature of the narrow modes (the fit's `fine_below_hz`, the diagnosis's `fine_bins`)
        f_fine, over = narrow_mode_region(rdu1, [(T, 1680.0)], 2.5)
        a2 = fr.psd_from_plan(rdu1, T, 1680.0, fr.make_plan(f, 2.5, fine_below_hz=f_fine, oversample=over,
                                                             record_s=2.0), noise=noise, floor=floor)
        b2 = fr.welch_psd_model(rdu1, T, 1680.0 * 2 * math.pi / 60, jnp.asarray(f), dofs=("rotor", "driveshaft"),
                                quantities=("angular_velocity",) * 2, segment_s=0.4, record_s=2.0, noise=noise,
                                floor=floor, fine_bins=int(np.sum(f < f_fine)), oversample=over)
        np.testing.assert_allclose(np.asarray(a2), np.asarray(b2), rtol=1e-9)
        # a band with a gap (the fit's `bands`) takes the same values on its bins
        sel = (f < 1500) | (f > 2500)
        c = fr.psd_from_plan(rdu1, T, 1680.0, fr.make_plan(f[sel], 2.5, record_s=2.0), noise=noise, floor=floor)
        np.testing.assert_allclose(np.asarray(c), np.asarray(a)[sel], rtol=1e-9)


def test_bearing_extension_equals_the_embd_model(rdu1):
    """The diagnosis's `bearing_compliance` (bearings condensed exactly into the meshes, on the 8-DOF model) against
    the lumped eMBD model with the same bearings along the line of action on ground (lateral DOFs kept in its full
    matrices; its tone lines from its own coupling vectors): the expected PSD with every line, at rated and light
    load. The condensed transmission-error force c_eff(ω)·e is what makes the lines agree."""
    import equinox as eqx

    from torsion_jax.model.embd import GEARS, ExtendedDriveUnit, make_bearings

    k = 3e7
    em = ExtendedDriveUnit(drive=rdu1, bearings=make_bearings(rdu1, {f"{g}_stiffness": k for g in GEARS}))
    ext = fr.neutral_extension(rdu1)
    ext = eqx.tree_at(lambda e: (e.bearing_on, e.bearing_k), ext, (jnp.ones(2), jnp.full(2, k)))
    f = np.arange(8, 3600) * 2.5
    plan = fr.make_plan(f, 2.5, record_s=2.0)
    for T in (0.03, 4.0):
        a = np.asarray(fr.psd_from_plan(em, T, 1680.0, plan))
        b = np.asarray(fr.psd_from_plan(rdu1, T, 1680.0, plan, extension=ext))
        np.testing.assert_allclose(b, a, rtol=1e-7)
        # and the bearings matter here: the rigid-bearing model differs by more than 3 dB somewhere
        c = np.asarray(fr.psd_from_plan(rdu1, T, 1680.0, plan))
        pos = (a > 0) & (c > 0)
        assert np.max(np.abs(10 * np.log10(c[pos] / a[pos]))) > 3.0


def test_extension_is_neutral_at_its_defaults(rdu1):
    """The neutral extension (every cause off, ripple lines of amplitude 0) changes nothing."""
    f = np.arange(8, 2000) * 2.5
    plan = fr.make_plan(f, 2.5, record_s=2.0)
    ext = fr.neutral_extension(rdu1, ripple_orders=(24.0, 48.0))
    a = np.asarray(fr.psd_from_plan(rdu1, 1.0, 1680.0, plan))
    b = np.asarray(fr.psd_from_plan(rdu1, 1.0, 1680.0, plan, extension=ext))
    np.testing.assert_allclose(b, a, rtol=1e-10)
