"""Batched modes and eigenfrequency sensitivities of many 8-DOF chains at once (design sweeps, tolerance studies).

The free torsional chain has one rigid-body mode. It is removed exactly, before any eigen-solution, by the
*element-space* form of the eigenproblem: with G the (7, 8) coupling matrix (δ = G φ), K = diag(k) and M = diag(J),

    C v = ω² M v,  C = Gᵀ K G    ⇔    B w = ω² w,  B = K^½ G M⁻¹ Gᵀ K^½  (7×7, symmetric positive definite),

with v = M⁻¹ Gᵀ K^½ w / ω (mass-normalised when ‖w‖ = 1). B is tridiagonal because each element couples only its two
neighbouring DOFs, and it has no zero eigenvalue, so ω = √λ needs no guard. The element-space eigenvector is the
strain-energy distribution itself: k_e (g_eᵀ v)² = ω² w_e², so

    ∂ln f/∂ln k_e = w_e² / 2,        ∂ln f/∂ln J_j = −J_j v_j² / 2          (PHYSICS.md §1, Eq. 9 corrected),

and the energy share of element e in the mode is w_e².
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

TWO_PI = 2.0 * math.pi
N_DOF = 8
N_EL = 7


def _element_matrix(inertia, radius, stiffness):
    """Diagonal α (B,7) and off-diagonal β (B,6) of B = K^½ G M⁻¹ Gᵀ K^½, plus the coupling entries.

    Row e of G has g_a at its driving DOF a = e and −g_b at its driven DOF b = e + 1 (the radius for a line-of-action
    element, 1 for a shaft), so B_ee = k_e (g_a²/J_e + g_b²/J_{e+1}) and B_e,e+1 = −√(k_e k_{e+1}) g_b,e g_a,e+1 / J_{e+1}.
    """
    one = jnp.ones_like(radius[:, 0])
    r = radius
    # coupling coefficient at the driving (ga) and driven (gb) DOF of each element, element order
    ga = jnp.stack([one, r[:, 0], one, r[:, 2], one, one, r[:, 4]], axis=-1)
    gb = jnp.stack([one, r[:, 1], one, r[:, 3], one, one, r[:, 5]], axis=-1)
    Ja = inertia[:, :-1]
    Jb = inertia[:, 1:]
    alpha = stiffness * (ga**2 / Ja + gb**2 / Jb)
    sk = jnp.sqrt(stiffness)
    beta = -sk[:, :-1] * sk[:, 1:] * gb[:, :-1] * ga[:, 1:] / inertia[:, 1:-1]
    return alpha, beta, ga, gb


def _shapes_from_w(inertia, stiffness, ga, gb, w, omega):
    """Mass-normalised DOF mode shapes v = M⁻¹ Gᵀ K^½ w / ω, shape (B, 8, 7), from element vectors w (B, 7, 7)."""
    s = jnp.sqrt(stiffness)[:, :, None] * w  # (B, e, m)
    top = jnp.concatenate([ga[:, :, None] * s, jnp.zeros_like(s[:, :1])], axis=1)
    bot = jnp.concatenate([jnp.zeros_like(s[:, :1]), -gb[:, :, None] * s], axis=1)
    return (top + bot) / inertia[:, :, None] / omega[:, None, :]


@jax.jit
def batched_modes_eigh(
    inertia: Float[Array, "B 8"], radius: Float[Array, "B 6"], stiffness: Float[Array, "B 7"]
) -> tuple[Float[Array, "B 7"], Float[Array, "B 7 15"], Float[Array, "B 8 7"]]:
    """Reference implementation of `batched_modes` with a dense batched `jnp.linalg.eigh` of the 7×7 form."""
    alpha, beta, ga, gb = _element_matrix(inertia, radius, stiffness)
    Bm = jax.vmap(jnp.diag)(alpha) + jax.vmap(lambda b: jnp.diag(b, 1) + jnp.diag(b, -1))(beta)
    lam, w = jnp.linalg.eigh(Bm)
    omega = jnp.sqrt(lam)
    v = _shapes_from_w(inertia, stiffness, ga, gb, w, omega)
    sens = _sensitivities(inertia, w, v)
    return omega / TWO_PI, sens, v


def _sensitivities(inertia, w, v):
    s_inertia = -0.5 * inertia[:, :, None] * v**2  # (B, 8, m)
    s_stiff = 0.5 * w**2  # (B, 7, m)
    return jnp.swapaxes(jnp.concatenate([s_inertia, s_stiff], axis=1), 1, 2)


def batched_modes(
    inertia: Float[Array, "B 8"], radius: Float[Array, "B 6"], stiffness: Float[Array, "B 7"]
) -> tuple[Float[Array, "B 7"], Float[Array, "B 7 15"]]:
    """Elastic eigenfrequencies and normalised sensitivities of a batch of 8-DOF chains.

    **Arguments:**
    - `inertia`: J of the 8 DOFs in DOF order [kg m²], shape (B, 8).
    - `radius`: radii `pinion1, wheel1, pinion2, wheel2, chainring, sprocket` [m], shape (B, 6).
    - `stiffness`: element stiffnesses in element order [N m/rad; N/m for mesh1, mesh2, chain], shape (B, 7).

    **Returns:** `(freq_hz, sens)`: the 7 elastic eigenfrequencies [Hz] ascending, shape (B, 7), and
    sens[b, i, p] = ∂ln f_i/∂ln p over the 8 inertias then the 7 stiffnesses (the order of
    `param_names(model, ("inertia", "stiffness"))`), shape (B, 7, 15).
    """
    f, s, _ = batched_modes_eigh(*_as_batch(inertia, radius, stiffness))
    return f, s


def _as_batch(inertia, radius, stiffness):
    inertia = jnp.asarray(inertia, dtype=jnp.float64)
    radius = jnp.asarray(radius, dtype=jnp.float64)
    stiffness = jnp.asarray(stiffness, dtype=jnp.float64)
    if inertia.ndim != 2 or inertia.shape[1] != N_DOF:
        raise ValueError(f"inertia must have shape (B, 8), got {inertia.shape}")
    if radius.ndim != 2 or radius.shape[1] != 6:
        raise ValueError(f"radius must have shape (B, 6), got {radius.shape}")
    if stiffness.ndim != 2 or stiffness.shape[1] != N_EL:
        raise ValueError(f"stiffness must have shape (B, 7), got {stiffness.shape}")
    if not (inertia.shape[0] == radius.shape[0] == stiffness.shape[0]):
        raise ValueError("inertia, radius and stiffness must have the same batch size")
    return inertia, radius, stiffness


def model_arrays(model) -> tuple[Float[Array, " 8"], Float[Array, " 6"], Float[Array, " 7"]]:
    """(inertia (8,), radius (6,), stiffness (7,)) of a `DriveUnit`, in the orders `batched_modes` expects."""
    from .model.drive_unit import RADII, inertia_vector, stiffness_vector

    return inertia_vector(model), jnp.stack([getattr(model.radius, k) for k in RADII]), stiffness_vector(model)
