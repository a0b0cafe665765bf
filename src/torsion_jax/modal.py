"""Eigen-analysis (Eqs. 7–8), modal energy per element, and eigenfrequency sensitivities (Eq. 9).

The generalised problem C v = ω² M v is reduced with the Cholesky factor of M (`jnp.linalg.eigh` has no generalised
form): A = L⁻¹ C L⁻ᵀ, v = L⁻ᵀ y, so that the mode shapes are mass-normalised, vᵀ M v = 1. The rigid-body modes
(zero eigenvalues of the free chain; their number is a static property of the model) are dropped *before* the square
root, so ω = √λ and every gradient through it stay NaN-free.

Sensitivities, mass-normalised v_i (docs/physics.md §1, Eq. 9 corrected):

    ∂(ω_i²)/∂p = v_iᵀ (∂C/∂p − ω_i² ∂M/∂p) v_i,        ∂ln f_i/∂ln p = p/(2 ω_i²) · ∂(ω_i²)/∂p.

For an element stiffness that is k_e (g_eᵀ v_i)² / (2 ω_i²), half the element's strain-energy share; for an inertia
J_j it is −J_j v_ij² / 2.
"""

from __future__ import annotations

import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .model.drive_unit import (
    element_energies,
    element_names,
    get_param,
    model_matrices,
    n_rigid_modes,
    param_names,
    set_params,
)

TWO_PI = 2.0 * math.pi


class Modes(eqx.Module):
    """Undamped elastic modes, ascending.

    **Fields:**
    - `omega2`: eigenvalues ω² [rad²/s²], shape (m,).
    - `frequency_hz`: f = √ω² / 2π [Hz], shape (m,).
    - `shapes`: mass-normalised mode shapes, shape (N, m), vᵀ M v = 1.
    - `rigid_shapes`: mass-normalised rigid-body modes, shape (N, r).
    - `modal_mass`: vᵀ M v (1 by construction), `modal_stiffness`: vᵀ C v = ω².
    """

    omega2: Float[Array, " m"]
    frequency_hz: Float[Array, " m"]
    shapes: Float[Array, "N m"]
    rigid_shapes: Float[Array, "N r"]
    rigid_omega2: Float[Array, " r"]
    modal_mass: Float[Array, " m"]
    modal_stiffness: Float[Array, " m"]


def _reduce(M, C):
    L = jnp.linalg.cholesky(M)
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(M.shape[0], dtype=M.dtype), lower=True)
    A = Linv @ C @ Linv.T
    return 0.5 * (A + A.T), Linv


@eqx.filter_jit
def modes(model) -> Modes:
    """Undamped eigenfrequencies and mass-normalised mode shapes of `model` (rigid-body modes reported apart).

    Pure and differentiable in every array of the model (jit, grad, vmap).
    """
    M, C, _ = model_matrices(model)
    A, Linv = _reduce(M, C)
    lam, Y = jnp.linalg.eigh(A)
    V = Linv.T @ Y
    # Sign convention: the largest-magnitude entry of each mode is positive (stable across sweeps).
    idx = jnp.argmax(jnp.abs(V), axis=0)
    sign = jnp.sign(V[idx, jnp.arange(V.shape[1])])
    V = V * jnp.where(sign == 0, 1.0, sign)[None, :]
    r = n_rigid_modes(model)
    omega2 = lam[r:]
    v = V[:, r:]
    freq = jnp.sqrt(jnp.maximum(omega2, 0.0)) / TWO_PI
    return Modes(
        omega2=omega2,
        frequency_hz=freq,
        shapes=v,
        rigid_shapes=V[:, :r],
        rigid_omega2=lam[:r],
        modal_mass=jnp.einsum("im,ij,jm->m", v, M, v),
        modal_stiffness=jnp.einsum("im,ij,jm->m", v, C, v),
    )


def frequencies_hz(model) -> Float[Array, " m"]:
    """Elastic eigenfrequencies [Hz], ascending."""
    return modes(model).frequency_hz


def energy_fractions(model, m: Modes | None = None) -> Float[Array, "E m"]:
    """Strain-energy share of each element in each elastic mode: k_e (g_eᵀ v)² / (vᵀ C v); columns sum to 1."""
    m = modes(model) if m is None else m
    return _energy_fractions(model, m.shapes)


@eqx.filter_jit
def _energy_fractions(model, shapes):
    e = element_energies(model, shapes)
    return e / jnp.sum(e, axis=0, keepdims=True)


_matrices = eqx.filter_jit(model_matrices)  # one compiled assembly instead of dozens of dispatched small ops


def sensitivity_closed_form(model, names: list[str] | None = None, m: Modes | None = None) -> Float[Array, "m P"]:
    """Normalised sensitivities ∂ln f_i/∂ln p_j by Eq. 9 with the matrix derivatives ∂C/∂p, ∂M/∂p.

    The matrix derivatives are exact derivatives of the assembly (forward mode through `model_matrices`), the
    eigen-solution is *not* differentiated: this is the closed form against which the autodiff is checked.
    """
    names = tuple(param_names(model, ("inertia", "stiffness")) if names is None else names)
    m = modes(model) if m is None else m
    return sensitivity_of_modes(model, names, m)


@eqx.filter_jit
def sensitivity_of_modes(model, names: tuple[str, ...], m: Modes):
    """Eq. 9 for the given eigen-solution `m` (jit-compiled; traceable under vmap): ∂ln f/∂ln p of `names`."""
    p0 = jnp.stack([get_param(model, n) for n in names])

    def mats(p):
        M, C, _ = model_matrices(set_params(model, dict(zip(names, p))))
        return M, C

    dM, dC = jax.jacfwd(mats)(p0)  # (N, N, P)
    v = m.shapes
    dw2 = jnp.einsum("im,ijp,jm->mp", v, dC, v) - m.omega2[:, None] * jnp.einsum("im,ijp,jm->mp", v, dM, v)
    return p0[None, :] * dw2 / (2.0 * m.omega2[:, None])


def sensitivity_autodiff(model, names: list[str] | None = None) -> Float[Array, "m P"]:
    """Normalised sensitivities ∂ln f_i/∂ln p_j by forward-mode autodiff through the eigen-solution."""
    names = param_names(model, ("inertia", "stiffness")) if names is None else names
    p0 = jnp.stack([get_param(model, n) for n in names])
    _warn_if_degenerate(p0, lambda: frequencies_hz(model), "the autodiff of eigh is wrong for them")

    def logf(logp):
        mdl = set_params(model, {n: jnp.exp(x) for n, x in zip(names, logp)})
        return jnp.log(frequencies_hz(mdl))

    return jax.jacfwd(logf)(jnp.log(p0))


def _warn_if_degenerate(probe, freqs, why: str) -> None:
    """Warn about near-degenerate modes when called with concrete values (silent under jit/vmap tracing)."""
    if isinstance(probe, jax.core.Tracer):
        return
    deg = degenerate_pairs(freqs())
    if deg:
        warnings.warn(f"near-degenerate modes {deg}: {why}; track them by MAC.", stacklevel=3)


def degenerate_pairs(freq_hz, rel_tol: float = 1e-6) -> list[tuple[int, int]]:
    """Pairs of neighbouring modes closer than `rel_tol` (relative): their eigenvector derivatives are ill-defined."""
    f = np.asarray(freq_hz)
    out = []
    for i in range(len(f) - 1):
        if abs(f[i + 1] - f[i]) <= rel_tol * max(abs(f[i + 1]), 1e-300):
            out.append((i, i + 1))
    return out


def damped_modes(model, load_damping: float = 0.0):
    """Damped modes from the state-space eigenvalues λ = −ζω ± iω√(1−ζ²), matched to the undamped modes.

    **Arguments:**
    - `load_damping`: bench load coefficient b [N m s/rad] on the sprocket (8-DOF models only).

    **Returns:** `(frequency_hz, damping_ratio)` as NumPy arrays of shape (m,): the natural frequency of each damped
    mode, ω = |λ| [Hz after /2π] (the damped oscillation frequency is ω√(1−ζ²) = Im λ), and ζ = −Re λ / |λ|.
    Overdamped modes (no complex pair) get ω from the undamped mode and ζ from the modal estimate vᵀDv / 2ω.
    """
    M, C, D = (np.asarray(x) for x in _matrices(model))
    D = D.copy()
    D[-1, -1] += load_damping if D.shape[0] == 8 else 0.0
    n = M.shape[0]
    Minv = np.linalg.inv(M)
    S = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ C, -Minv @ D]])
    lam = np.linalg.eigvals(S)
    und = modes(model)
    w = np.sqrt(np.maximum(np.asarray(und.omega2), 0.0))
    v = np.asarray(und.shapes)
    zeta_modal = np.einsum("im,ij,jm->m", v, D, v) / (2.0 * w)
    cand = lam[lam.imag > 1e-9 * np.abs(lam)]
    cand = cand[np.abs(cand) > 1e-6 * w.max()]
    freq = np.empty_like(w)
    zeta = np.empty_like(w)
    used = np.zeros(len(cand), bool)
    for i in np.argsort(w):
        if len(cand):
            d = np.abs(np.abs(cand) - w[i]) / w[i] + used * 1e9
            j = int(np.argmin(d))
            if d[j] < 0.5:
                used[j] = True
                freq[i] = np.abs(cand[j]) / TWO_PI
                zeta[i] = -cand[j].real / np.abs(cand[j])
                continue
        freq[i] = w[i] / TWO_PI
        zeta[i] = zeta_modal[i]
    return freq, zeta


def modal_summary(model, load_damping: float = 0.0) -> dict:
    """Everything `torsion-jax modes` reports, as plain Python data (the `modes` object of docs/formats.md, less schema)."""
    m = modes(model)
    names = param_names(model, ("inertia", "stiffness"))
    sens = np.asarray(sensitivity_of_modes(model, tuple(names), m))
    frac = np.asarray(energy_fractions(model, m))
    fn, zeta = damped_modes(model, load_damping)
    fd = fn * np.sqrt(np.clip(1.0 - zeta**2, 0.0, None))  # damped oscillation frequency Im λ / 2π
    elems = element_names(model)
    freq = np.asarray(m.frequency_hz)
    deg = degenerate_pairs(freq)
    if deg:
        warnings.warn(
            f"near-degenerate modes {deg}: their eigenvector sensitivities are ill-defined; track them by MAC.",
            stacklevel=2,
        )
    out = []
    for i in range(len(freq)):
        j = int(np.argmax(frac[:, i]))
        out.append(
            dict(
                frequency_hz=float(freq[i]),
                damped_frequency_hz=float(fd[i]),
                damping_ratio=float(zeta[i]),
                dominant_element=elems[j],
                energy_fraction={e: float(frac[k, i]) for k, e in enumerate(elems)},
                sensitivity={n: float(sens[i, k]) for k, n in enumerate(names)},
            )
        )
    return dict(
        design=model.name,
        rigid_body_modes=int(n_rigid_modes(model)),
        modes=out,
        degenerate_pairs=[list(p) for p in deg],
    )
