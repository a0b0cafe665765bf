"""The known order lines of a run as one tone table (force phasors in the A + iωB form), from the model's
`Linearisation`: rotor order 1, the transmission errors and the chain polygon (or, with nonlinear sections, the
harmonics of the mesh force over a cycle), the design's torque ripple, and an `Extension`'s lines."""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import linalg as _la
from .operator import MESHES, Extension, RunOperator, msv_harmonics

TWO_PI = 2.0 * math.pi
# the line-of-action elements whose tooth orders are lines, in tone-table order
LINE_ELEMENTS = ("mesh1", "mesh2", "chain")


def te_line_coefficients(c, d, amps, g):
    """The lines of a linear mesh's static transmission error e = Σ_h a_h sin(h z φ_p), in the A + iωB form of the
    project's tone tables (used by this module and by the diagnosis's extended model).

    The restoring force −g(c δ + d δ̇) with δ = gᵀq − e forces the DOFs with g (c + iωd) E_h, E_h = −i a_h the TE
    phasor (sin convention, x(t) = Re(X e^{iωt})): A_h = c E_h g, B_h = d E_h g.

    **Arguments:** `c` [N/m], `d` [N s/m]: mesh stiffness and damping; `amps` (H,): a_h [m]; `g` (N,): the mesh's
    coupling vector. **Returns:** `(A (H, N), B (H, N), E (H,))` complex.
    """
    E = -1j * jnp.asarray(amps, dtype=jnp.float64)
    g = jnp.asarray(g).astype(jnp.complex128)
    return (c * E)[:, None] * g[None, :], (d * E)[:, None] * g[None, :], E


def order1_forcing(motor_torque_Nm, order1_rel):
    """Phasor of the first rotor order's torque T_in · rel · sin(φ₁) on the rotor [N m] (sin convention: −i T rel)."""
    return -1j * motor_torque_Nm * order1_rel


def known_tone_table(*, g, c, d, te_amps, n_harm, chain_polygon, order1_rel, motor_torque, e_rotor):
    """The design's known order excitations as one tone table in the A + iωB form: the force phasor of line k at its
    angular frequency ω_k is F_k = A_k + iω_k B_k on the DOFs: the linear model's part of `tone_table` (which adds
    an `Extension`'s lines, the diagnosis's candidates).

    Lines, in order: rotor order 1 (`order1_forcing`), the static transmission error of mesh1 and of mesh2 at
    harmonics h = 1 … n_harm[mesh] of its tooth order (`te_line_coefficients`; amplitudes beyond the design's list
    are 0), the chain polygon at the chainring tooth order.

    **Arguments** (keyword-only): `g`, `c`, `d`: dicts over `"mesh1"`, `"mesh2"`, `"chain"` of the coupling vector
    (N,), the stiffness [N/m] and the damping [N s/m]; `te_amps`: dict over the two meshes of the design's TE
    amplitudes (H_design,) [m]; `n_harm`: dict over the two meshes of the harmonics modelled; `chain_polygon` [m];
    `order1_rel` [-]; `motor_torque` T_in [N m]; `e_rotor` (N,): the rotor's unit vector.

    **Returns:** `(keys, A (n_k, N), B (n_k, N), te (n_k, 2))`: `keys` static, `1.0` for rotor order 1 and
    `(mesh, h)` for the mesh and chain lines; `te` the TE phasors on (mesh1, mesh2) [m] (zero for other lines).
    """
    e_rotor = jnp.asarray(e_rotor).astype(jnp.complex128)
    N = e_rotor.shape[0]
    keys = [1.0]
    A = [(order1_forcing(motor_torque, order1_rel) * e_rotor)[None]]
    B = [jnp.zeros((1, N), dtype=jnp.complex128)]
    te = [jnp.zeros((1, 2), dtype=jnp.complex128)]
    for s_, mesh in enumerate(("mesh1", "mesh2")):
        H = int(n_harm[mesh])
        amps = jnp.atleast_1d(jnp.asarray(te_amps[mesh], dtype=jnp.float64))
        a = jnp.zeros(H).at[: min(H, amps.shape[0])].set(amps[:H])
        A_m, B_m, E_m = te_line_coefficients(c[mesh], d[mesh], a, g[mesh])
        keys += [(mesh, h) for h in range(1, H + 1)]
        A.append(A_m)
        B.append(B_m)
        te.append(jnp.zeros((H, 2), dtype=jnp.complex128).at[:, s_].set(E_m))
    A_c, B_c, _ = te_line_coefficients(c["chain"], d["chain"], jnp.atleast_1d(chain_polygon), g["chain"])
    keys.append(("chain", 1))
    A.append(A_c)
    B.append(B_c)
    te.append(jnp.zeros((1, 2), dtype=jnp.complex128))
    return keys, jnp.concatenate(A), jnp.concatenate(B), jnp.concatenate(te)


def mesh_force_harmonics(lin, mesh: str, n_harm: int):
    """Phasors F_h (h = 1..n_harm) of the line-of-action force of `mesh` over a mesh cycle under rigid rotation at
    the static deflection (`Linearisation.mesh_force_over_cycle`): F_h = (2/K) Σ_k F(θ_k) e^{−ihθ_k} over the K
    samples of the cycle. Phasor convention x(t) = Re(X e^{iωt})."""
    theta, F = lin.mesh_force_over_cycle(mesh)
    h = jnp.arange(1, n_harm + 1, dtype=jnp.float64)
    basis = jnp.exp(-1j * jnp.multiply.outer(h, theta))  # (H, K)
    return 2.0 * (basis @ F.astype(jnp.complex128)) / theta.shape[0]


class ToneTable(eqx.Module):
    """The order lines of a run as arrays: line k has the angular frequency ω_k = `orders[k]` · ω₁ (ω₁ the rotor
    speed) and the force phasor F_k = A_k + iω_k B_k on the DOFs [N m]; `te` (n_k, 2) is its transmission-error
    phasor on (mesh1, mesh2) [m] (the mesh deflection is δ = gᵀq − e). `keys` (static) name the lines:
    `("order", 1)`, `(mesh, h)` for mesh1, mesh2 and the chain, `("ripple", k)` for the design's `[torque_ripple]`,
    `("emag", o)` for an extension's ripple line."""

    A: Any
    B: Any
    te: Any
    keys: tuple = eqx.field(static=True)
    orders: tuple[float, ...] = eqx.field(static=True)

    def rows(self, kind: str) -> np.ndarray:
        """Indices of the lines whose key starts with `kind`."""
        return np.asarray([k for k, key in enumerate(self.keys) if key[0] == kind], dtype=int)


def _line_order(lin, key) -> float:
    kind, n = key
    if kind in LINE_ELEMENTS:
        return lin.line_order(kind, n)
    if kind == "order":
        return float(n)
    raise ValueError(key)


def linearisation_tone_table(lin, extension: Extension | None = None, *,
                             n_mesh_harmonics: int | None = None) -> ToneTable:
    """`tone_table` of a model's `Linearisation` `lin` (its motor torque, rotor speed, coupling vectors, element
    values, static loads and mesh force over a cycle).

    Long by nature: one block per source of lines (see `tone_table`), in that order, each appending to the same
    table.
    """
    T = lin.motor_torque
    N = lin.n_dof
    e_rot = lin.unit_vector("rotor")
    ex = lin.excitation
    g = {m: lin.coupling_vector(m) for m in LINE_ELEMENTS}
    n_te = {m: int(jnp.atleast_1d(getattr(ex, f"transmission_error_{m}_m")).shape[0]) for m in MESHES}
    if not lin.mesh_force_lines:
        if n_mesh_harmonics is not None:
            n_harm = {m: int(n_mesh_harmonics) for m in MESHES}
        elif extension is not None:
            n_harm = {m: int(extension.n_mesh_harmonics[s]) for s, m in enumerate(MESHES)}
        else:
            n_harm = n_te
        cd = {m: lin.element_values(m) for m in LINE_ELEMENTS}
        keys, A0, B0, te0 = known_tone_table(
            g=g, c={m: v[0] for m, v in cd.items()}, d={m: v[1] for m, v in cd.items()},
            te_amps={m: getattr(ex, f"transmission_error_{m}_m") for m in MESHES}, n_harm=n_harm,
            chain_polygon=ex.chain_polygon_m, order1_rel=ex.rotor_order1_torque_rel, motor_torque=T, e_rotor=e_rot,
        )
        keys = [("order", 1) if k == 1.0 else k for k in keys]
        A, B, te = [A0], [B0], [te0]
    else:
        keys = [("order", 1)]
        A = [(e_rot * order1_forcing(T, ex.rotor_order1_torque_rel))[None]]
        for mesh in LINE_ELEMENTS:
            if mesh == "chain":
                n_h = 1
            else:
                n_h = n_te[mesh]
                if lin.mesh_varies:
                    n_h = max(n_h, 2)
                if n_mesh_harmonics is not None:
                    n_h = int(n_mesh_harmonics)
                elif extension is not None:
                    n_h = max(n_h, int(extension.n_mesh_harmonics[MESHES.index(mesh)]))
            Fh = -mesh_force_harmonics(lin, mesh, n_h)  # force −g F
            A.append(g[mesh].astype(jnp.complex128)[None, :] * Fh[:, None])
            keys += [(mesh, h) for h in range(1, n_h + 1)]
        B = [jnp.zeros((len(keys), N), dtype=jnp.complex128)]
        te = [jnp.zeros((len(keys), 2), dtype=jnp.complex128)]
        A = [jnp.concatenate(A)]
    orders = [_line_order(lin, k) for k in keys]
    tr = lin.torque_ripple
    if tr is not None:
        n_r = int(tr.orders.shape[0])
        amp = tr.amplitude_Nm * jnp.exp(1j * tr.phase_rad) * -1j  # A sin(nφ + ψ)
        A.append(amp[:, None] * e_rot[None, :])
        B.append(jnp.zeros((n_r, N), dtype=jnp.complex128))
        te.append(jnp.zeros((n_r, 2), dtype=jnp.complex128))
        keys += [("ripple", k) for k in range(n_r)]
        orders += [float(o) for o in np.asarray(tr.orders)]
    A, B, te = jnp.concatenate(A), jnp.concatenate(B), jnp.concatenate(te)
    if extension is not None:
        for s, mesh in enumerate(MESHES):
            rows = np.asarray([k for k, key in enumerate(keys) if key[0] == mesh], dtype=int)
            alphas = msv_harmonics(extension.msv[s], rows.size)
            F0 = lin.static_load(mesh)
            A = A.at[rows].add(-(g[mesh] + 0j)[None, :] * (alphas * F0)[:, None])
        n_e = len(extension.ripple_orders)
        if n_e:
            A = jnp.concatenate([A, extension.ripple[:, None] * e_rot[None, :]])
            B = jnp.concatenate([B, jnp.zeros((n_e, N), dtype=jnp.complex128)])
            te = jnp.concatenate([te, jnp.zeros((n_e, 2), dtype=jnp.complex128)])
            keys += [("emag", o) for o in extension.ripple_orders]
            orders += list(extension.ripple_orders)
    return ToneTable(A=A, B=B, te=te, keys=tuple(keys), orders=tuple(orders))


def tone_table(model, motor_torque_Nm, rotor_speed_rad_s, extension: Extension | None = None, *,
               n_mesh_harmonics: int | None = None) -> ToneTable:
    """The known order excitations of a run, with the `extension`'s lines, as one `ToneTable`.

    - rotor order 1: torque T_in · `rotor_order1_torque_rel` on the rotor (`order1_forcing`);
    - per mesh (mesh1, mesh2) and harmonic h of its tooth order, and the chain polygon at the chainring tooth order:
      for a linear model the static transmission error (`known_tone_table`); where the model's `Linearisation` says
      so (`mesh_force_lines`: `[backlash]`, `[mesh_variation]` or `[freewheel_law]` on the torsional chain) the
      periodic part of the line-of-action force under rigid rotation at the static deflection
      (`mesh_force_harmonics`: TE, stiffness variation and contact law act coherently);
    - `[torque_ripple]`: each ripple order on the rotor;
    - the extension: its mesh-stiffness variation −α_h F₀ g at each harmonic of its mesh (coherent with the TE line)
      and its ripple lines.

    `n_mesh_harmonics`: harmonics per mesh (default: the extension's, else as many as the design lists TE amplitudes,
    at least 2 with `[mesh_variation]`). Pure JAX in the arrays; the line set is static.
    """
    lin = model.linearisation(jnp.asarray(motor_torque_Nm, dtype=jnp.float64),
                              jnp.asarray(rotor_speed_rad_s, dtype=jnp.float64))
    return linearisation_tone_table(lin, extension, n_mesh_harmonics=n_mesh_harmonics)


def line_name(key) -> str:
    """The name of a tone-table line (`ToneTable.keys`): "rotor order 1", "mesh1 x2", "ripple order 0", …"""
    kind, n = key
    if kind == "order":
        return "rotor order 1"
    if kind == "ripple":
        return f"ripple order {n}"
    if kind == "emag":
        return f"EMAG order {n:g}"
    return f"{kind} x{n}"


def tonal_forcing(model, motor_torque_Nm, rotor_speed_rad_s, *, n_mesh_harmonics: int | None = None,
                  extension: Extension | None = None):
    """The lines of `tone_table` as a list of `(name, frequency_hz, F (N,) complex)` (convention
    f(t) = Re(F e^{i2πft})); its length is static (jit-safe)."""
    w1 = jnp.asarray(rotor_speed_rad_s, dtype=jnp.float64)
    tab = tone_table(model, motor_torque_Nm, w1, extension, n_mesh_harmonics=n_mesh_harmonics)
    out = []
    for k, key in enumerate(tab.keys):
        w = tab.orders[k] * w1
        out.append((line_name(key), w / TWO_PI, tab.A[k] + 1j * w * tab.B[k]))
    return out


def tone_frequencies_hz(model, rotor_speed_rpm) -> np.ndarray:
    """Frequencies of the known order lines at a rotor speed [Hz] (concrete), in `tonal_forcing` order."""
    lines = tonal_forcing(model, 0.0, float(rotor_speed_rpm) * TWO_PI / 60.0)
    return np.asarray([float(fl) for _, fl, _ in lines])


def msv_coupled_forces(ext: Extension, tab: ToneTable, op: RunOperator, w1):
    """The mesh-harmonic line forces A with the coupling through the extension's varying mesh stiffness (Hill's
    harmonic balance of the linear periodic system, truncated to the modelled harmonics).

    With v(θ) = Σ_n α̂_n e^{inθ} (α̂_n = α_n/2, α̂_₋n = ᾱ_n/2) and the mesh deflection δ = δ₀ + Re Σ_h D_h e^{ihΩt},
    the force −g c̄ v δ has at harmonic h the phasor −g c̄ P_h, P_h = α_h δ₀ + Σ_{m≠h} (α̂_{h−m} D_m + α̂_{h+m} D̄_m):
    the first term is in `tone_table`'s forces A; the rest couples the lines. With the receptance H_h at hΩ,
    r_h = gᵀH_h g and the uncoupled deflections d_h = gᵀH_h F_h − e_h (e the transmission error), the deflections
    solve D_h + c̄ r_h Σ_{m≠h} (α̂_{h−m} D_m + α̂_{h+m} D̄_m) = d_h — real-linear in D (the conjugates), solved as a
    2H × 2H real system per mesh; the forces become F_h − g c̄ P'_h. Exact at depth 0 (no coupling)."""
    A = tab.A
    wk = jnp.asarray(tab.orders) * w1
    for s, mesh in enumerate(MESHES):
        idx = tab.rows(mesh)
        H = int(idx.size)
        if H < 2:
            continue
        g = op.g[s + 1]
        cbar = op.c[s + 1]
        ix = jnp.asarray(idx)
        alpha = msv_harmonics(ext.msv[s], 2 * H)  # α_1 … α_2H
        ahat = jnp.concatenate([jnp.conj(alpha[::-1]), jnp.zeros(1, dtype=alpha.dtype), alpha]) / 2.0  # n = −2H … 2H

        def solves(w, Fk, Bk, g=g):
            X = op.solve(w, jnp.stack([Fk + 1j * w * Bk, g], axis=-1))
            return g @ X[:, 0], g @ X[:, 1]

        gHF, r = jax.vmap(solves)(wk[ix], A[ix], tab.B[ix])
        d_h = gHF - tab.te[ix, s]
        hh = jnp.arange(1, H + 1)
        diff = hh[:, None] - hh[None, :]  # h − m
        summ = hh[:, None] + hh[None, :]
        Am = jnp.where(diff == 0, 0.0, ahat[diff + 2 * H]) * (cbar * r)[:, None]
        Bm = ahat[summ + 2 * H] * (cbar * r)[:, None]
        I = jnp.eye(H)
        Mh = jnp.block([[I + Am.real + Bm.real, -Am.imag + Bm.imag], [Am.imag + Bm.imag, I + Am.real - Bm.real]])

        def coupled(Mh, d_h, H=H):
            ab = _la.solve(Mh, jnp.concatenate([d_h.real, d_h.imag]))
            return ab[:H] + 1j * ab[H:]

        # at depth 0 the system is the identity (D = d), and the lines couple only through α̂ ∝ depth, so D = d
        # gives the same value and the same derivative in every parameter (dP = dα̂ D + α̂ dD, α̂ = 0): the
        # 2H × 2H elimination (a loop over 2H pivots, most of a run's model PSD) runs only where the mesh varies.
        # The depth is a parameter of the model, not of a run, so under the vmap over runs this stays a branch.
        D = jax.lax.cond(ext.msv[s, 0] == 0.0, lambda Mh, d_h: d_h, coupled, Mh, d_h)
        Pc = jnp.where(diff == 0, 0.0, ahat[diff + 2 * H]) @ D + ahat[summ + 2 * H] @ jnp.conj(D)
        A = A.at[ix].add(-(cbar * Pc)[:, None] * g[None, :])
    return A
