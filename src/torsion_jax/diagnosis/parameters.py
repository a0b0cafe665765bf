"""The diagnosis's parameters and data: `Theta` (every candidate cause, neutral at zero), `RunData` (one steady run as
arrays) and `Context` (what is static of the design), mapped onto the one frequency-domain model of the package.

For every steady run of a campaign the diagnosis needs the *expected Welch estimate* of each measured channel under a
model: the design model, or the design model extended by candidate causes. It is the frequency-domain model of
`torsion_jax.freqresp` (`freqresp.welch_psd_model`, the fit's model too), linearised at each run's static load
(docs/physics.md §5):

    S_y(f) = |q(ω) H_j1(ω)|² S_T(f)  +  Σ_k (wandering Welch line of the order line k)  +  P_floor

with the model's base parameters scaled by `Theta`'s log factors, the motor-noise shape of the measurement chain,
and the candidate causes as a `freqresp.Extension`:

| cause | enters as |
| --- | --- |
| `parameter_error` | log factors on the inertias, stiffnesses, dampings |
| `motor_torque_ripple` | complex torque amplitude on the rotor at each EMAG order (`Extension.ripple`) [N m] |
| `mesh_stiffness_variation` | a smoothed rectangle c̄(1 + v(θ)) per mesh (`Extension.msv`, `freqresp.msv_harmonics`), coupled through the varying stiffness |
| `gear_backlash` | not here: contact loss and impacts are strongly nonlinear, so this candidate runs the transient simulator with the clearance (`diagnosis.simulated`) and enters as the power it adds per bin, `RunData.excess` |
| `freewheel_nonlinear_stiffness` | tangent stiffness k(T) = k0 (1 + |T|/T_s) at the run's freewheel torque |
| `bearing_compliance` | lateral bearing stiffness k_b per gear of the stage, condensed exactly into the mesh |

All candidate causes are parameters of one fixed structure, neutral when switched off, so that one compiled
likelihood serves every candidate and every test case of the same shape. The white sensor floor of each run and
channel (`Theta.log_floor`) and the motor-noise shape are the measurement chain: nuisances, never causes.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import jax.tree_util as jtu
from jax.flatten_util import ravel_pytree
import numpy as np

from .. import freqresp as fr
from .. import measurement_chain as _mc
from ..model.drive_unit import DOFS, ELEMENTS, damping_vector, inertia_vector, stiffness_vector
from ..model.orders import emag_orders
from ..problem import RunData, expected_psd  # noqa: F401 (RunData: the run's arrays, the problem's; re-exported)

TWO_PI = 2.0 * math.pi
MESHES = fr.MESHES
N_MSV_PARAMS = fr.N_MSV_PARAMS
BEARING_DAMPING_RATIO = fr.BEARING_DAMPING_RATIO
MAX_MESH_HARMONICS = 48  # a bound on the mesh harmonics modelled per mesh (the band decides, see `make_context`)


# --- parameters -----------------------------------------------------------------------------------------------------


class Theta(eqx.Module):
    """All fit parameters of the diagnosis, unconstrained, neutral at zero (the design model).

    **Fields:**
    - `log_inertia` (8,), `log_stiffness` (7,), `log_damping` (7,): log factors on the design values [-].
    - `log_noise`: log factor on the broadband motor-torque noise RMS (a nuisance parameter, always fitted) [-].
    - `ripple` (n_e, 2): real and imaginary torque amplitude at each EMAG order, in the unit that `ripple_law`
      chooses: the design's noise RMS (law 0) or 1 % of the run's mean motor torque (law 1).
    - `ripple_law` (): 0/1 switch (never fitted; the candidate's start grid chooses it): 0 — the same amplitude at
      every load (cogging, at multiples of lcm(slots, 2·pole pairs)); 1 — an amplitude proportional to the mean motor
      torque (current harmonics, at multiples of 6·pole pairs; docs/physics.md §2).
    - `msv` (2, 4): per mesh the rectangle mesh-stiffness variation (`freqresp.msv_harmonics`): depth [-], logit of
      the double-contact fraction [-], log edge width [log mesh cycles], phase [rad]; no effect at depth 0.
    - `log_fw_ts`: log of the freewheel stiffening torque T_s [log N m]; used where `fw_on` is 1.
    - `log_bearing` (2,): log of the lateral bearing stiffness per stage [log N/m]; used where `bearing_on` is 1.
    - `log_bearing_zeta` (2,): log of the bearings' damping ratio per stage (d_b = 2ζ√(k_b m)) [-].
    - `fw_on` (), `bearing_on` (2,): 0/1 switches (never fitted).
    - `log_noise_cut`, `log_noise_order`: the motor-noise edge of the measurement chain, ln(f_c/B) and ln n
      (`measurement_chain.noise_shape`; with `log_noise`, a nuisance always fitted) [-].
    - `log_floor` (n_runs, n_ch): ln of the white sensor floor of each run and channel [ln unit²/Hz] (nuisance,
      always fitted; never a cause).
    """

    log_inertia: Any
    log_stiffness: Any
    log_damping: Any
    log_noise: Any
    ripple: Any
    msv: Any
    log_fw_ts: Any
    log_bearing: Any
    log_bearing_zeta: Any
    fw_on: Any
    bearing_on: Any
    ripple_law: Any
    log_noise_cut: Any
    log_noise_order: Any
    log_floor: Any

    def factors(self) -> dict[str, float]:
        """{`section.key`: factor on the design value} of the unit's scaled parameters (`inertia.<dof>`,
        `stiffness.<element>`, `damping.<element>`, the model's own names): the view a user reads the unit by."""
        out = {}
        for section, names, logs in (("inertia", DOFS, self.log_inertia), ("stiffness", ELEMENTS, self.log_stiffness),
                                     ("damping", ELEMENTS, self.log_damping)):
            for n, v in zip(names, np.asarray(logs, dtype=float), strict=True):
                out[f"{section}.{n}"] = math.exp(float(v))
        return out


def neutral_theta(n_emag: int, log_floor=None, noise=None) -> Theta:
    """The design model (every cause off) with the measurement chain at its start: the floors `log_floor`
    (n_runs, n_ch) (default: none, shape (0, 0)) and the excitation shape `noise` = (ln g, ln(f_c/B), ln n) (default:
    the design's motor-noise level with a 4th-order edge at the noise bandwidth)."""
    z = lambda *s: jnp.zeros(s, dtype=jnp.float64)  # noqa: E731
    nz = _mc.NOISE_START if noise is None else np.asarray(noise, dtype=float)
    return Theta(
        log_inertia=z(8),
        log_stiffness=z(7),
        log_damping=z(7),
        log_noise=jnp.asarray(0.5 * float(nz[0])),  # ln of the RMS factor: half the PSD's ln g
        ripple=z(n_emag, 2),
        ripple_law=z(),
        msv=z(2, N_MSV_PARAMS),
        log_fw_ts=jnp.asarray(math.log(2.0)),
        log_bearing=jnp.full((2,), math.log(5e7)),
        log_bearing_zeta=jnp.full((2,), math.log(BEARING_DAMPING_RATIO)),
        fw_on=z(),
        bearing_on=z(2),
        log_noise_cut=jnp.asarray(float(nz[1])),
        log_noise_order=jnp.asarray(float(nz[2])),
        log_floor=z(0, 0) if log_floor is None else jnp.asarray(log_floor, dtype=jnp.float64),
    )


def noise_params(theta: Theta):
    """The measurement chain's excitation shape (ln g, ln(f_c/B), ln n) of `theta` (g on the PSD: 2·log_noise),
    clipped to the family's range (`measurement_chain.NOISE_LOWER`, `NOISE_UPPER`, the nuisance-only fit's bounds):
    inside it the values pass unchanged, beyond it the shape stays at the bound and its gradient is zero."""
    raw = jnp.stack([2.0 * theta.log_noise, theta.log_noise_cut, theta.log_noise_order])
    return jnp.clip(raw, jnp.asarray(_mc.NOISE_LOWER), jnp.asarray(_mc.NOISE_UPPER))


# --- entries, masks and the raveled vector ----------------------------------------------------------------------------
#
# The search addresses a parameter by its name: an `Entry` is (field of `Theta`, index into that field), e.g.
# ("log_stiffness", (3,)) or ("log_fw_ts", ()). A candidate frees a set of entries; its mask is a `Theta` of 0/1
# leaves. A candidate frees single entries of a field (one stiffness of seven), which a leaf-wise filter
# (`optax.masked`, `eqx.partition`) cannot express, so the optimiser zeroes the gradient where the mask is 0.
# The compiled programs (`likelihood`) take the raveled `Theta` (`ravel`: the leaves in field order, each in C order),
# one vector whose global-norm clip sums in one fixed order.

Entry = tuple  # (field name, index tuple)

NUISANCES = ("log_noise", "log_noise_cut", "log_noise_order", "log_floor")  # the measurement chain (never a cause)


def host(theta: Theta) -> Theta:
    """`theta` with NumPy float64 leaves (the search's host-side form)."""
    return jtu.tree_map(lambda x: np.array(x, dtype=np.float64), theta)


def get(theta: Theta, entry: Entry) -> float:
    name, idx = entry
    return float(np.asarray(getattr(theta, name))[idx])


def field_entries(theta: Theta, name: str) -> list:
    """Every entry of the field `name`, in C order."""
    shape = np.shape(getattr(theta, name))
    return [(name, idx) for idx in np.ndindex(*shape)]


def set_entries(theta: Theta, values: dict) -> Theta:
    """`theta` with the entries of `values` ({entry: value}) replaced (host-side; `theta` is not changed)."""
    fields: dict = {}
    for (name, idx), v in values.items():
        if name not in fields:
            fields[name] = np.array(getattr(theta, name), dtype=np.float64)
        fields[name][idx] = v
    return replace(theta, **fields)


def replace(theta: Theta, **fields) -> Theta:
    """`theta` with whole fields replaced."""
    unknown = set(fields) - {f.name for f in dataclasses.fields(theta)}
    if unknown:
        raise KeyError(f"Theta has no field {sorted(unknown)[0]!r}")
    return Theta(**{f.name: np.asarray(fields[f.name], dtype=np.float64) if f.name in fields else getattr(theta, f.name)
                    for f in dataclasses.fields(theta)})


def mask(like: Theta, entries=(), fields=()) -> Theta:
    """A 0/1 `Theta` shaped as `like`: 1 at `entries` and on every entry of `fields`."""
    out = jtu.tree_map(lambda x: np.zeros(np.shape(x)), host(like))
    vals = {e: 1.0 for e in entries}
    for name in fields:
        vals |= {e: 1.0 for e in field_entries(like, name)}
    return set_entries(out, vals)


def jitter(theta: Theta, where: Theta, scale: float, seed: int = 0) -> Theta:
    """`theta` with `scale` · N(0, 1) added to the entries where the 0/1 `where` is 1 (a reproducibility check's
    perturbed start; host-side)."""
    z = np.asarray(ravel(host(theta)), dtype=np.float64)
    m = np.asarray(ravel(host(where)), dtype=np.float64)
    z = z + scale * m * np.random.default_rng(seed).standard_normal(z.shape)
    return host(unravel(jnp.asarray(z), host(theta)))


def nuisance_mask(like: Theta) -> Theta:
    """The mask of the measurement chain: fitted in every fit, never a cause."""
    return mask(like, fields=NUISANCES)


def union(a: Theta, b: Theta) -> Theta:
    return jtu.tree_map(np.maximum, a, b)


def mean(a: Theta, b: Theta) -> Theta:
    return jtu.tree_map(lambda x, y: 0.5 * (np.asarray(x) + np.asarray(y)), a, b)


def ravel(theta: Theta):
    """The flat vector of `theta`: its leaves in field order, each raveled in C order (`jax.flatten_util.ravel_pytree`)."""
    return ravel_pytree(theta)[0]


def unravel(z, like: Theta) -> Theta:
    """The inverse of `ravel`, shaped as `like`."""
    return ravel_pytree(like)[1](z)


# --- the campaign as arrays -----------------------------------------------------------------------------------------


class Context(eqx.Module):
    """What the likelihood needs of the design besides its parameters: the noise RMS (the unit of `Theta.ripple`), the
    lateral masses of the bearing candidate, the EMAG orders and mesh harmonics modelled, the floors' shape."""

    noise_rms: Any
    lat_mass: Any  # (4,)
    emag: tuple[float, ...] = eqx.field(static=True)
    n_mesh_harmonics: tuple[int, int] = eqx.field(static=True, default=(3, 3))
    floor_shape: tuple[int, int] = eqx.field(static=True, default=(0, 0))  # (runs, channels) of Theta.log_floor


def make_context(model, *, f_max_hz: float | None = None, rotor_speed_min: float | None = None,
                 floor_shape: tuple[int, int] = (0, 0)) -> Context:
    """The static context of `model`. `f_max_hz` (the top of the analysis band) and `rotor_speed_min` (the slowest
    run's rotor speed [rad/s]) set how many harmonics of each mesh frequency are modelled: all that fall in the band
    (at most `MAX_MESH_HARMONICS`); without them 3, or as many as the design lists transmission-error amplitudes."""
    t = model.teeth
    s_inter = t.pinion1 / t.wheel1
    if f_max_hz is not None and rotor_speed_min is not None:
        f_mesh = (int(t.pinion1) * rotor_speed_min / TWO_PI, int(t.pinion2) * float(s_inter) * rotor_speed_min / TWO_PI)
        n_h = tuple(int(min(MAX_MESH_HARMONICS, max(1, math.ceil(f_max_hz / fm)))) for fm in f_mesh)
    else:
        n_h = (3, 3)
    ext = fr.neutral_extension(model, n_mesh_harmonics=n_h)
    return Context(
        noise_rms=model.excitation.motor_torque_noise_Nm,
        lat_mass=ext.lateral_mass,
        emag=tuple(float(o.order) for o in emag_orders(model)),
        n_mesh_harmonics=ext.n_mesh_harmonics,
        floor_shape=tuple(int(v) for v in floor_shape),
    )


# --- onto the frequency-domain model ----------------------------------------------------------------------------------


def scaled_model(model, theta: Theta):
    """`model` with `theta`'s log factors applied to its inertias, stiffnesses and dampings (an eMBD model: to its
    torsional part)."""
    J = inertia_vector(model) * jnp.exp(theta.log_inertia)
    c = stiffness_vector(model) * jnp.exp(theta.log_stiffness)
    d = damping_vector(model) * jnp.exp(theta.log_damping)
    drive = model.drive
    new = (type(drive.inertia)(**{n: J[i] for i, n in enumerate(DOFS)}),
           type(drive.stiffness)(**{n: c[i] for i, n in enumerate(ELEMENTS)}),
           type(drive.damping)(**{n: d[i] for i, n in enumerate(ELEMENTS)}))
    drive = eqx.tree_at(lambda m: (m.inertia, m.stiffness, m.damping), drive, new)
    return model.with_drive(drive)


RIPPLE_REL_UNIT = 0.01  # the unit of `Theta.ripple` under the proportional law: 1 % of the mean motor torque


def ripple_unit_Nm(theta: Theta, ctx: Context, motor_torque):
    """The torque [N m] that one unit of `Theta.ripple` stands for in a run at mean motor torque `motor_torque`."""
    law = theta.ripple_law
    return (1.0 - law) * ctx.noise_rms + law * (RIPPLE_REL_UNIT * motor_torque)


def extension(theta: Theta, ctx: Context, motor_torque) -> fr.Extension:
    """The candidate causes of `theta` as the frequency-domain model's `Extension` in a run at mean motor torque
    `motor_torque` [N m] (the torque ripple's amplitude may depend on it, `ripple_law`)."""
    return fr.Extension(
        ripple=(theta.ripple[:, 0] + 1j * theta.ripple[:, 1]) * ripple_unit_Nm(theta, ctx, motor_torque),
        msv=theta.msv,
        freewheel_ts=jnp.exp(theta.log_fw_ts),
        freewheel_on=theta.fw_on,
        bearing_k=jnp.exp(theta.log_bearing),
        bearing_zeta=jnp.exp(theta.log_bearing_zeta),
        bearing_on=theta.bearing_on,
        lateral_mass=ctx.lat_mass,
        ripple_orders=ctx.emag,
        n_mesh_harmonics=ctx.n_mesh_harmonics,
    )


# a simulated extension may take power away (a clearance softens a resonance and moves it), but the Welch noise of
# the simulated difference must not drive the model towards zero: the model with it stays ≥ 0.1 of the model without
# (−10 dB; first principles)
EXCESS_MIN_FACTOR = 0.1


def sensor_floor(theta: Theta, run: RunData):
    """(1, n_ch) white sensor floors of the run, or (n_f, n_ch) floors of the chain's forms (their level times the
    run's `floor_shape`; the measurement chain, added after the unit's model)."""
    n_ch = len(run.out_dofs)
    if theta.log_floor.size == 0:
        return jnp.zeros((1, n_ch))
    fl = jnp.exp(theta.log_floor[run.index, :n_ch])[None, :]
    return fl if run.floor_shape is None else fl * run.floor_shape


def run_psd(theta: Theta, model, ctx: Context, run: RunData):
    """Expected Welch PSD (n_f, n_ch) of the run's channels under the model `theta` (`problem.expected_psd` of the
    scaled model with the candidates as its extension, on the run's uniform bins: `freqresp.welch_psd_model`),
    plus the power `run.excess` of simulated extensions (zeros unless one is measured or accepted; the sum bounded
    below by `EXCESS_MIN_FACTOR` times the model), plus its floors."""
    S = expected_psd(scaled_model(model, theta), run, extension(theta, ctx, run.motor_torque),
                     noise=noise_params(theta))
    S = jnp.maximum(S + run.excess, EXCESS_MIN_FACTOR * S)
    if run.gain is not None:  # the measurement chain's transfer on the signal (differencing, a declared low-pass)
        S = run.gain * S
    return S + sensor_floor(theta, run)


def mesh_force_statistics(theta: Theta, model, ctx: Context, run: RunData, *, n_grid: int = 400):
    """(2,) static mesh forces and (2,) standard deviations of the dynamic mesh forces of mesh1, mesh2 [N] in this
    run under the linear model `theta` (`freqresp.mesh_force_statistics`)."""
    return fr.mesh_force_statistics(scaled_model(model, theta), run.motor_torque, run.rotor_speed, run.fs,
                                    noise=noise_params(theta), extension=extension(theta, ctx, run.motor_torque),
                                    n_grid=n_grid)
