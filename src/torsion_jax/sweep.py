"""Batched design sweeps: eigenfrequencies, sensitivities and resonance margins of many designs at once.

A sweep varies named parameters (`section.key`, docs/formats.md) over ranges, samples designs (grid, random or
Latin hypercube), and evaluates every design with one jit-compiled, vmapped function, chunk by chunk so memory stays
bounded for any sweep size. Chunks are written as they finish and a rerun with the same arguments resumes.

Per design (all float64):
- `f1_hz … fm_hz`: the elastic eigenfrequencies, ascending [Hz];
- `dlnf{i}/dln[{p}]`: the normalised sensitivities ∂ln f_i/∂ln p over the inertias and stiffnesses (Eq. 9);
- the resonance margins against the excitation orders over a rotor-speed range (below);
- optionally `mode{j}_hz`, `mode{j}_mac`: the modes tracked by MAC against the nominal design's modes;
- optionally the RMS speed response at chosen operating points (frequency domain).

**Resonance margin.** An order k (relative to the rotor speed, `model/orders.py`) sweeps the frequency interval
[k n_lo, k n_hi] as the rotor speed n [rev/s] runs over [n_lo, n_hi]. Mode i at f_i *crosses* the order when f_i lies
inside that interval (f_i/k is a rotor speed of the range: a Campbell crossing). Otherwise its margin to the order is
the distance to the interval in % of the mode's frequency:

    margin_ik = 100 · max(k n_lo − f_i, f_i − k n_hi, 0) / f_i        [%]

`margin{i}_pct = min_k margin_ik`, `min_margin_pct = min_i margin{i}_pct` (0 when any mode crosses any order).

**Sampling.** Designs are a pure function of (method, seed, design index): a chunk's designs do not depend on the
chunk size, so a chunked sweep equals an unchunked one exactly. `random` draws uniforms from
`jax.random.fold_in(key, index)`; `lhs` is a Latin hypercube whose per-dimension stratum permutation is a keyed
Feistel bijection of [0, N) evaluated per index (cycle walking), so no N-sized array is ever held; `grid` is the
full tensor grid with k points per axis (N = k^P), end points included. A range `NAME=LO:HI:log` is sampled
uniformly in ln p.

**Sharding.** Each chunk is placed on a 1-D device mesh (axis `design`, `NamedSharding`) and the jitted function
runs data-parallel over all devices; the chunk is padded to a multiple of the device count. With the environment of
`jax.distributed` (see `maybe_initialize_distributed`) the mesh spans all hosts.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError
from .model.drive_unit import (
    DOFS,
    ELEMENTS,
    RADII,
    DriveUnit,
    get_param,
    param_names,
    set_params,
)
from .model.orders import Order, excitation_orders, shaft_speed_ratios

SCHEMA = "torsion-jax/sweep/1"
TWO_PI = 2.0 * math.pi
# Default speed range when no --rpm is given: a crank cadence of 30–120 rpm at the driveshaft (the pedal shaft of a
# mid-mounted drive unit, docs/physics.md §1), converted to rotor speed through the tooth numbers. A generic e-bike
# range, not a property of any one unit; pass --rpm for the unit's real operating range.
DEFAULT_CADENCE_RPM = (30.0, 120.0)
SENS_PARAMS_8DOF: tuple[str, ...] = tuple(f"inertia.{d}" for d in DOFS) + tuple(f"stiffness.{e}" for e in ELEMENTS)
_POSITIVE_SECTIONS = ("inertia", "radius", "stiffness")


# --- parameters and ranges -------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ParamRange:
    """A swept parameter: `name` (`section.key`), bounds `lo`, `hi` [SI], sampled linearly or in ln p (`log`)."""

    name: str
    lo: float
    hi: float
    log: bool = False

    def scale(self, u):
        """Map unit samples u ∈ [0, 1] onto the range."""
        if self.log:
            return np.exp(np.log(self.lo) + u * (np.log(self.hi) - np.log(self.lo)))
        return self.lo + u * (self.hi - self.lo)

    def to_dict(self) -> dict:
        return {"name": self.name, "lo": self.lo, "hi": self.hi, "scale": "log" if self.log else "linear"}


def sweepable_names(model) -> list[str]:
    """Every scalar parameter of `model` a sweep may vary: inertia, radius, stiffness, damping, extension sections."""
    secs = ["inertia", "radius", "stiffness", "damping"]
    for f in dataclasses.fields(model):
        v = getattr(model, f.name, None)
        if f.name not in secs and f.name not in ("teeth", "motor", "test_bench", "excitation"):
            if v is not None and dataclasses.is_dataclass(v):
                secs.append(f.name)
    return param_names(model, tuple(secs))


def _float(text: str, spec: str, source: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"{source}: '{spec}' has {what} {text!r}; expected a number.") from None
    if not math.isfinite(v):
        raise InputError(f"{source}: '{spec}' has {what} {text!r}; expected a finite number.")
    return v


def parse_param_range(spec: str, model, source: str = "--param") -> ParamRange:
    """Parse `NAME=LO:HI` or `NAME=LO:HI:log` and validate it against `model` (raises `InputError`)."""
    if "=" not in spec:
        raise InputError(f"{source}: '{spec}' is not of the form NAME=LO:HI; expected e.g. stiffness.mesh1=6e6:1e7.")
    name, rng = spec.split("=", 1)
    name = name.strip()
    allowed = sweepable_names(model)
    if name not in allowed:
        raise InputError(
            f"{source}: parameter '{name}' in '{spec}' is not a parameter of the design; expected one of: "
            f"{', '.join(allowed)}."
        )
    parts = rng.split(":")
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2].strip() not in ("log", "lin", "linear")):
        raise InputError(f"{source}: range '{rng}' of '{name}' is not LO:HI or LO:HI:log; expected e.g. 6e6:1e7.")
    lo = _float(parts[0], spec, source, "lower bound")
    hi = _float(parts[1], spec, source, "upper bound")
    log = len(parts) == 3 and parts[2].strip() == "log"
    if not lo < hi:
        raise InputError(f"{source}: range of '{name}' is {lo:g}:{hi:g}; expected LO < HI.")
    sec = name.split(".")[0]
    if (sec in _POSITIVE_SECTIONS or log) and lo <= 0:
        raise InputError(f"{source}: lower bound of '{name}' is {lo:g}; expected a positive value.")
    if lo < 0:
        raise InputError(f"{source}: lower bound of '{name}' is {lo:g}; expected a non-negative value.")
    return ParamRange(name, lo, hi, log)


_RADIUS_PAIRS = (("pinion1", "wheel1"), ("pinion2", "wheel2"), ("chainring", "sprocket"))


def parse_param_ranges(specs: Sequence[str], model, source: str = "--param") -> list[ParamRange]:
    """Parse and validate all ranges: names unique; swept radii keep the teeth ratio within 2 % (docs/formats.md)."""
    if not specs:
        raise InputError(f"{source}: no parameter given; expected at least one NAME=LO:HI.")
    ranges = [parse_param_range(s, model, source) for s in specs]
    names = [r.name for r in ranges]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"{source}: parameter '{dup[0]}' is given more than once; expected each name once.")
    by = {r.name: r for r in ranges}
    for a, b in _RADIUS_PAIRS:
        ra, rb = by.get(f"radius.{a}"), by.get(f"radius.{b}")
        if ra is None and rb is None:
            continue
        a_lo, a_hi = (ra.lo, ra.hi) if ra else (float(get_param(model, f"radius.{a}")),) * 2
        b_lo, b_hi = (rb.lo, rb.hi) if rb else (float(get_param(model, f"radius.{b}")),) * 2
        tr = getattr(model.teeth, b) / getattr(model.teeth, a)
        for ratio in (b_lo / a_hi, b_hi / a_lo):
            if abs(ratio / tr - 1.0) > 0.02:
                raise InputError(
                    f"{source}: the swept radii give radius.{b}/radius.{a} = {ratio:.4g}, which disagrees with the "
                    f"teeth ratio {tr:.4g} by {100 * abs(ratio / tr - 1):.1f} %; expected within 2 % (the orders "
                    "follow the static tooth numbers)."
                )
    return ranges


def parse_rpm(spec: str | None, model, source: str = "--rpm") -> tuple[float, float]:
    """Rotor speed range [rpm] from `LO:HI` (or one value); `None` → the default cadence range (module docstring)."""
    if spec is None:
        s = shaft_speed_ratios(model)["driveshaft"]
        return DEFAULT_CADENCE_RPM[0] / s, DEFAULT_CADENCE_RPM[1] / s
    parts = str(spec).split(":")
    if len(parts) not in (1, 2):
        raise InputError(f"{source}: '{spec}' is not RPM_LO:RPM_HI; expected e.g. 1000:3000.")
    vals = [_float(p, spec, source, "speed") for p in parts]
    lo, hi = vals[0], vals[-1]
    if lo <= 0 or hi < lo:
        raise InputError(f"{source}: speed range '{spec}' [rpm]; expected 0 < RPM_LO <= RPM_HI.")
    return lo, hi


# --- sampling --------------------------------------------------------------------------------------------------------

_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser (uint64 → uint64, wrapping arithmetic): the Feistel round function."""
    with np.errstate(over="ignore"):
        x = x ^ (x >> np.uint64(30))
        x = x * np.uint64(0xBF58476D1CE4E5B9)
        x = x ^ (x >> np.uint64(27))
        x = x * np.uint64(0x94D049BB133111EB)
        x = x ^ (x >> np.uint64(31))
    return x


def feistel_permutation(idx: np.ndarray, n: int, key: int, rounds: int = 6) -> np.ndarray:
    """π(idx) for a keyed pseudo-random bijection π of [0, n): a balanced Feistel network on 2^(2h) ≥ n values with
    cycle walking. Memory O(len(idx)), independent of n."""
    idx = np.asarray(idx, dtype=np.uint64)
    if n <= 1:
        return np.zeros_like(idx)
    h = max(1, math.ceil(math.log2(n) / 2))
    mask = np.uint64((1 << h) - 1)
    with np.errstate(over="ignore"):
        golden = np.uint64(0x9E3779B97F4A7C15)
        keys = _mix64(np.arange(1, rounds + 1, dtype=np.uint64) + np.uint64(key % 2**64) * golden)

    def enc(x):
        left, right = x >> np.uint64(h), x & mask
        for k in keys:
            left, right = right, left ^ (_mix64(right ^ k) & mask)
        return (left << np.uint64(h)) | right

    out = enc(idx)
    bad = out >= np.uint64(n)
    while bad.any():
        out[bad] = enc(out[bad])
        bad = out >= np.uint64(n)
    return out


def _uniforms(seed: int, idx: np.ndarray, n_params: int, stream: int) -> np.ndarray:
    """Counter-based uniforms in [0, 1): row i depends only on (seed, stream, idx[i])."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), stream)
    idx = np.asarray(idx, dtype=np.int64)
    hi, lo = (idx >> 32).astype(np.uint32), (idx & 0xFFFFFFFF).astype(np.uint32)  # fold_in takes 32-bit data
    keys = jax.vmap(lambda h, i: jax.random.fold_in(jax.random.fold_in(key, h), i))(jnp.asarray(hi), jnp.asarray(lo))
    u = jax.vmap(lambda k: jax.random.uniform(k, (n_params,), dtype=jnp.float64))(keys)
    return np.asarray(u)


def grid_points_per_axis(n: int, n_params: int, source: str = "--samples") -> int:
    """k with k^P = n for a full grid (raises `InputError` when n is not a P-th power)."""
    k = round(n ** (1.0 / n_params))
    for kk in (k - 1, k, k + 1):
        if kk >= 2 and kk**n_params == n:
            return kk
    lo = max(2, math.floor(n ** (1.0 / n_params)))
    raise InputError(
        f"{source}: {n} designs is not a full grid over {n_params} parameter(s); expected k^{n_params} designs, "
        f"e.g. {lo**n_params} or {(lo + 1) ** n_params}."
    )


def sample_unit(method: str, n: int, n_params: int, seed: int, start: int, stop: int) -> np.ndarray:
    """Unit-cube samples of designs `start … stop-1` of an `n`-design sweep, shape (stop − start, P)."""
    idx = np.arange(start, stop, dtype=np.int64)
    if method == "grid":
        k = grid_points_per_axis(n, n_params)
        sub = np.stack(np.unravel_index(idx, (k,) * n_params), axis=1)
        return sub / (k - 1.0)
    if method == "random":
        return _uniforms(seed, idx, n_params, 0)
    if method == "lhs":
        jitter = _uniforms(seed, idx, n_params, 1)
        strata = np.stack(
            [feistel_permutation(idx, n, seed * 1_000_003 + d + 1).astype(np.float64) for d in range(n_params)], axis=1
        )
        return (strata + jitter) / n
    raise InputError(f"--method: '{method}'; expected one of lhs, random, grid.")


def sample_designs(ranges: Sequence[ParamRange], n: int, method: str = "lhs", seed: int = 0, start: int = 0,
                   stop: int | None = None) -> np.ndarray:
    """Parameter values of designs `start … stop-1` [SI], shape (·, P), column order of `ranges`."""
    stop = n if stop is None else stop
    u = sample_unit(method, n, len(ranges), seed, start, stop)
    return np.stack([r.scale(u[:, j]) for j, r in enumerate(ranges)], axis=1)


# --- resonance margins -----------------------------------------------------------------------------------------------


def resonance_margins(freq_hz, orders, rotor_hz_lo, rotor_hz_hi):
    """Margins of modes to order lines over a rotor-speed range (module docstring).

    **Arguments:**
    - `freq_hz`: eigenfrequencies [Hz], shape (..., m).
    - `orders`: excitation orders relative to the rotor speed [-], shape (K,).
    - `rotor_hz_lo`, `rotor_hz_hi`: rotor speed range [rev/s].

    **Returns:** `(margin_pct (..., m, K), mode_margin_pct (..., m), nearest (..., m) int, min_margin_pct (...),
    n_crossings (...))`.
    """
    orders = jnp.asarray(orders, dtype=jnp.float64)
    f = freq_hz[..., :, None]
    shape = (1,) * (f.ndim - 1) + (orders.shape[0],)
    lo = jnp.reshape(orders * rotor_hz_lo, shape)
    hi = jnp.reshape(orders * rotor_hz_hi, shape)
    dist = jnp.maximum(jnp.maximum(lo - f, f - hi), 0.0)
    pct = 100.0 * dist / f
    mode_margin = jnp.min(pct, axis=-1)
    nearest = jnp.argmin(pct, axis=-1)
    n_cross = jnp.sum(dist == 0.0, axis=(-1, -2))
    return pct, mode_margin, nearest, jnp.min(mode_margin, axis=-1), n_cross


def crossing_speeds_rpm(freq_hz: float, order: float, rpm_lo: float, rpm_hi: float) -> float | None:
    """Rotor speed [rpm] at which mode `freq_hz` crosses `order`, or None outside [rpm_lo, rpm_hi]."""
    # the same comparison as `resonance_margins` (k n_lo <= f <= k n_hi with n = rpm/60), so both always agree
    inside = order * (rpm_lo / 60.0) <= freq_hz <= order * (rpm_hi / 60.0)
    return 60.0 * freq_hz / order if inside else None


# --- modes of many designs -------------------------------------------------------------------------------------------


def _coupling_from_radius(radius):
    """G (B, 7, 8) from radius (B, 6) in RADII order (same rows as `drive_unit.coupling_matrix`)."""
    B = radius.shape[0]
    one = jnp.ones((B,))
    r = {k: radius[:, i] for i, k in enumerate(RADII)}
    G = jnp.zeros((B, 7, 8))
    pairs = [(one, one), (r["pinion1"], r["wheel1"]), (one, one), (r["pinion2"], r["wheel2"]), (one, one),
             (one, one), (r["chainring"], r["sprocket"])]
    for e, (ca, cb) in enumerate(pairs):
        G = G.at[:, e, e].set(ca).at[:, e, e + 1].set(-cb)
    return G


def modes_8dof(inertia, radius, stiffness, shapes: bool = False):
    """Eigenfrequencies and closed-form sensitivities of a batch of 8-DOF designs (vectorised `jnp.linalg.eigh`).

    This is the reference formulation (the one `modal.modes` uses, batched); `batched.batched_modes` is the fast
    one. **Arguments:** `inertia` (B, 8) [kg m²], `radius` (B, 6) [m], `stiffness` (B, 7) [N m/rad, N/m].
    **Returns:** `freq_hz` (B, 7), `sens` (B, 7, 15) = ∂ln f/∂ln p over the 8 inertias then the 7 stiffnesses, and
    with `shapes=True` also the mass-weighted unit shapes y = √J ⊙ v, (B, 8, 7).
    """
    G = _coupling_from_radius(radius)
    s = 1.0 / jnp.sqrt(inertia)
    Gs = G * s[:, None, :]  # G M^{-1/2}
    A = jnp.einsum("bei,be,bej->bij", Gs, stiffness, Gs)
    A = 0.5 * (A + jnp.swapaxes(A, 1, 2))
    lam, Y = jnp.linalg.eigh(A)
    lam, Y = lam[:, 1:], Y[:, :, 1:]
    v = Y * s[:, :, None]
    gv = jnp.einsum("bei,bim->bem", G, v)
    s_k = stiffness[:, None, :] * jnp.swapaxes(gv, 1, 2) ** 2 / (2.0 * lam[:, :, None])
    s_j = -0.5 * inertia[:, None, :] * jnp.swapaxes(v, 1, 2) ** 2
    freq = jnp.sqrt(jnp.maximum(lam, 0.0)) / TWO_PI
    sens = jnp.concatenate([s_j, s_k], axis=-1)
    if shapes:
        return freq, sens, Y
    return freq, sens


def _fast_batched_modes(shapes: bool = False) -> Callable:
    """`batched.batched_modes` (or, with `shapes`, `batched_modes_eigh`, which also returns the mass-normalised
    shapes v)."""
    from . import batched

    return batched.batched_modes_eigh if shapes else batched.batched_modes


def _fast_batched_soa() -> Callable:
    """`batched.batched_modes_soa_fs` (design axis last: (8, B), (6, B), (7, B) → (7, B), (15, 7, B); no
    eigenvectors formed)."""
    from . import batched

    return lambda *a: batched.batched_modes_soa_fs(*a)[:2]


def _margins_soa(freq, orders: np.ndarray, n_lo: float, n_hi: float):
    """`resonance_margins` on freq (m, B), design axis last, without the (m, K) array: a running minimum over the
    K orders (unrolled; every operation is elementwise over the designs, so it vectorises).

    **Returns:** `mode_margin` (m, B) [%], `nearest` (m, B) int32, `min_margin` (B,), `n_cross` (B,),
    `critical` (B,) int32 (the mode of `min_margin`).
    """
    best = None
    nearest = None
    n_cross = None
    for k, o in enumerate(np.asarray(orders, dtype=np.float64)):
        d = jnp.maximum(jnp.maximum(o * n_lo - freq, freq - o * n_hi), 0.0)
        c = (d == 0.0).astype(jnp.int32)
        if best is None:
            best, nearest, n_cross = d, jnp.zeros(freq.shape, jnp.int32), c
        else:
            better = d < best
            best = jnp.where(better, d, best)
            nearest = jnp.where(better, jnp.int32(k), nearest)
            n_cross = n_cross + c
    mode_margin = 100.0 * best / freq
    critical = jnp.argmin(mode_margin, axis=0).astype(jnp.int32)
    return mode_margin, nearest, jnp.min(mode_margin, axis=0), jnp.sum(n_cross, axis=0), critical


def _is_plain_drive_unit(model) -> bool:
    return type(model) is DriveUnit


def mac_tracking(y_ref, y):
    """Assign the modes of each design to the reference modes by MAC, greedy on the largest MAC first.

    **Arguments:** `y_ref` (N, m) and `y` (B, N, m): unit mode shapes in mass-weighted coordinates (y = √M v), so
    MAC_jk = (y_ref,jᵀ y_k)² ∈ [0, 1] (each row and column of the MAC matrix sums to at most 1).
    **Returns:** `perm` (B, m) int: design mode index matched to reference mode j, and `mac` (B, m) its MAC.
    """
    mac = jnp.einsum("nj,bnk->bjk", y_ref, y) ** 2
    B, m, _ = mac.shape
    perm = jnp.zeros((B, m), dtype=jnp.int32)
    best = jnp.zeros((B, m))
    work = mac
    for _ in range(m):
        flat = jnp.argmax(work.reshape(B, -1), axis=1)
        j, k = flat // m, flat % m
        val = jnp.take_along_axis(work.reshape(B, -1), flat[:, None], axis=1)[:, 0]
        perm = perm.at[jnp.arange(B), j].set(k.astype(jnp.int32))
        best = best.at[jnp.arange(B), j].set(val)
        work = work.at[jnp.arange(B), j, :].set(-1.0)
        work = jnp.where((jnp.arange(m)[None, None, :] == k[:, None, None]), -1.0, work)
    return perm, best


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """What each design of a sweep computes (static; one compiled function per config).

    **Fields:**
    - `names`: swept parameter names, in column order of the design values.
    - `rpm`: rotor speed range (lo, hi) [rpm] of the margins.
    - `sensitivities`: emit the normalised sensitivity columns.
    - `track`: emit MAC-tracked mode columns (`mode{j}_hz`, `mode{j}_mac`).
    - `operating_points`: `((motor_torque_Nm, rotor_speed_rpm), …)` for response levels.
    - `fast`: use `batched.batched_modes` for the 8-DOF model when it exists.
    - `path`: `"auto"` (the batched 8-DOF formulation for a plain `DriveUnit`, else the generic one), `"8dof"` or
      `"generic"` (vmap of `modal.modes` + `modal.sensitivity_closed_form` over models built with `set_params`).
    """

    names: tuple[str, ...]
    rpm: tuple[float, float]
    sensitivities: bool = True
    track: bool = True
    operating_points: tuple[tuple[float, float], ...] = ()
    fast: bool = True
    path: str = "auto"


class DesignEvaluator:
    """A compiled design evaluator: `values (B, P) → dict of (B, …) arrays`, pure and jit-compiled once.

    **Arguments:** `model` the nominal design (DriveUnit or an extended model), `config` a `SweepConfig`.
    """

    def __init__(self, model, config: SweepConfig):
        self.model = model
        self.config = config
        self.orders: list[Order] = excitation_orders(model)
        self.order_values = np.array([o.order for o in self.orders])
        self.plain = _is_plain_drive_unit(model) if config.path == "auto" else config.path == "8dof"
        if self.plain and not _is_plain_drive_unit(model):
            raise ValueError("the 8-DOF sweep path needs a plain DriveUnit model")
        self.sens_names = SENS_PARAMS_8DOF if self.plain else tuple(param_names(model, ("inertia", "stiffness")))
        from .modal import modes as _modes

        m0 = _modes(model)
        self.n_modes = int(m0.frequency_hz.shape[0])
        M0 = np.asarray(_mass(model))
        self.y_ref = jnp.asarray(np.sqrt(np.diag(M0))[:, None] * np.asarray(m0.shapes))
        self.nominal_hz = np.asarray(m0.frequency_hz)
        self._fn = jax.jit(self._evaluate)

    # column names in output order
    def columns(self) -> list[str]:
        cols = list(self.config.names)
        m = self.n_modes
        cols += [f"f{i + 1}_hz" for i in range(m)]
        cols += ["min_margin_pct", "critical_mode", "critical_order", "n_crossings"]
        cols += [f"margin{i + 1}_pct" for i in range(m)] + [f"order{i + 1}" for i in range(m)]
        if self.config.track:
            cols += [f"mode{j + 1}_hz" for j in range(m)] + [f"mode{j + 1}_mac" for j in range(m)]
        if self.config.sensitivities:
            cols += [f"dlnf{i + 1}/dln[{p}]" for i in range(m) for p in self.sens_names]
        for k in range(len(self.config.operating_points)):
            cols += [f"op{k + 1}_{ch}_rms_db" for ch in _RESPONSE_DOFS]
        return cols

    def _modes_plain(self, values_t):
        """8-DOF path on (P, B) values → freq (m, B), sens (S, m, B), y (N, m, B) or None (design axis last)."""
        model, names = self.model, self.config.names
        base = np.concatenate([
            [float(getattr(model.inertia, d)) for d in DOFS],
            [float(getattr(model.radius, k)) for k in RADII],
            [float(getattr(model.stiffness, e)) for e in ELEMENTS],
        ])
        keys = [f"inertia.{d}" for d in DOFS] + [f"radius.{k}" for k in RADII] + [f"stiffness.{e}" for e in ELEMENTS]
        B = values_t.shape[1]
        # rows of the (21, B) parameter block: a swept row from `values_t`, else the nominal value (static gather)
        rows = []
        for k, v in zip(keys, base, strict=True):
            rows.append(values_t[names.index(k)] if k in names else jnp.full((B,), v))
        full = jnp.stack(rows)
        inertia, radius, stiff = full[:8], full[8:14], full[14:]
        track = self.config.track
        fast = _fast_batched_modes(track) if self.config.fast else None
        soa = _fast_batched_soa() if (self.config.fast and not track) else None
        if soa is not None:
            freq, sens = soa(inertia, radius, stiff)  # (m, B), (S, m, B)
            return freq, sens, None
        if fast is not None and track:
            freq, sens, v = fast(inertia.T, radius.T, stiff.T)
            y = jnp.sqrt(inertia.T)[:, :, None] * v
        elif fast is not None:
            freq, sens = fast(inertia.T, radius.T, stiff.T)
            y = None
        elif track:
            freq, sens, y = modes_8dof(inertia.T, radius.T, stiff.T, shapes=True)
        else:
            freq, sens = modes_8dof(inertia.T, radius.T, stiff.T)
            y = None
        return freq.T, jnp.transpose(sens, (2, 1, 0)), (None if y is None else jnp.transpose(y, (1, 2, 0)))

    def _modes_general(self, values_t):
        from .modal import modes, sensitivity_of_modes

        model, names, sens_names = self.model, self.config.names, self.sens_names

        def one(row):
            mdl = set_params(model, dict(zip(names, row, strict=True)))
            m = modes(mdl)
            s = sensitivity_of_modes(mdl, sens_names, m)
            M = _mass(mdl)
            y = jnp.sqrt(jnp.diag(M))[:, None] * m.shapes
            return m.frequency_hz, s, y

        f, s, y = jax.vmap(one)(values_t.T)
        return f.T, jnp.transpose(s, (2, 1, 0)), jnp.transpose(y, (1, 2, 0))

    def _evaluate(self, values):
        """values (B, P) → dict of arrays with the design axis last."""
        cfg = self.config
        values_t = values.T
        if self.plain:
            freq, sens, y = self._modes_plain(values_t)
        else:
            freq, sens, y = self._modes_general(values_t)
        n_lo, n_hi = cfg.rpm[0] / 60.0, cfg.rpm[1] / 60.0
        mode_margin, nearest, min_margin, n_cross, critical = _margins_soa(freq, self.order_values, n_lo, n_hi)
        out = {"freq": freq, "mode_margin": mode_margin, "nearest": nearest, "min_margin": min_margin,
               "n_cross": n_cross, "critical_mode": critical}
        if cfg.sensitivities:
            out["sens"] = sens
        if cfg.track:
            perm, mac = mac_tracking(self.y_ref, jnp.transpose(y, (2, 0, 1)))
            out["tracked_hz"] = jnp.take_along_axis(freq.T, perm, axis=1).T
            out["tracked_mac"] = mac.T
        if cfg.operating_points:
            out["response_db"] = jnp.transpose(
                _response_levels(self.model, cfg.names, values, cfg.operating_points), (1, 2, 0))
        return out

    def raw(self, values) -> dict[str, Any]:
        """Run the compiled function on a (B, P) array (any placement/sharding); returns device arrays with the
        design axis last: `freq` (m, B), `sens` (S, m, B) (∂ln f_i/∂ln p_k at [k, i]), `mode_margin`,
        `nearest` (m, B), `min_margin`, `n_cross`, `critical_mode` (B,), `tracked_hz`, `tracked_mac` (m, B),
        `response_db` (n_op, 2, B)."""
        return self._fn(values)

    def table(self, values: np.ndarray, raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Column dict (numpy) of a chunk: design values `values` (B, P) and the evaluated `raw` arrays."""
        cfg, m = self.config, self.n_modes
        cols: dict[str, np.ndarray] = {}
        for j, n in enumerate(cfg.names):
            cols[n] = np.asarray(values[:, j], dtype=np.float64)
        freq = np.asarray(raw["freq"])
        for i in range(m):
            cols[f"f{i + 1}_hz"] = freq[i]
        cols["min_margin_pct"] = np.asarray(raw["min_margin"])
        crit = np.asarray(raw["critical_mode"])
        nearest = np.asarray(raw["nearest"])
        names = np.array([o.name for o in self.orders], dtype=object)
        cols["critical_mode"] = crit.astype(np.int64) + 1
        cols["critical_order"] = names[nearest[crit, np.arange(len(crit))]]
        cols["n_crossings"] = np.asarray(raw["n_cross"]).astype(np.int64)
        mm = np.asarray(raw["mode_margin"])
        for i in range(m):
            cols[f"margin{i + 1}_pct"] = mm[i]
        for i in range(m):
            cols[f"order{i + 1}"] = names[nearest[i]]
        if cfg.track:
            th, tm = np.asarray(raw["tracked_hz"]), np.asarray(raw["tracked_mac"])
            for j in range(m):
                cols[f"mode{j + 1}_hz"] = th[j]
            for j in range(m):
                cols[f"mode{j + 1}_mac"] = tm[j]
        if cfg.sensitivities:
            sa = np.asarray(raw["sens"])
            for i in range(m):
                for k, p in enumerate(self.sens_names):
                    cols[f"dlnf{i + 1}/dln[{p}]"] = sa[k, i]
        if cfg.operating_points:
            r = np.asarray(raw["response_db"])
            for k in range(len(cfg.operating_points)):
                for c, ch in enumerate(_RESPONSE_DOFS):
                    cols[f"op{k + 1}_{ch}_rms_db"] = r[k, c]
        return cols

    def __call__(self, values) -> dict[str, np.ndarray]:
        """Evaluate designs `values` (B, P) on the default device; returns the column dict."""
        values = np.asarray(values, dtype=np.float64)
        return self.table(values, jax.device_get(self.raw(jnp.asarray(values))))


_EVALUATORS: dict = {}


def get_evaluator(model, config: SweepConfig) -> DesignEvaluator:
    """A `DesignEvaluator` for (model values, config), cached in-process so repeated sweeps of the same design and
    configuration compile once (the model's values are constants of the compiled function, hence the fingerprint)."""
    key = (_design_fingerprint(model), config)
    ev = _EVALUATORS.get(key)
    if ev is None:
        if len(_EVALUATORS) >= 16:
            _EVALUATORS.pop(next(iter(_EVALUATORS)))
        ev = _EVALUATORS[key] = DesignEvaluator(model, config)
    return ev


def _mass(model):
    from .model.drive_unit import model_matrices

    return model_matrices(model)[0]


# --- response levels at operating points ------------------------------------------------------------------------------

_RESPONSE_DOFS = ("rotor", "driveshaft")
_RESPONSE_DF_HZ = 2.0
_RESPONSE_FMAX_HZ = 5000.0


def response_grid_hz() -> np.ndarray:
    """The uniform frequency grid [Hz] of the response levels: 2 Hz … 5 kHz in 2 Hz steps."""
    return np.arange(_RESPONSE_DF_HZ, _RESPONSE_FMAX_HZ + 0.5 * _RESPONSE_DF_HZ, _RESPONSE_DF_HZ)


def _response_levels(model, names, values, operating_points):
    """RMS speed fluctuation [dB re 1 rad/s] of rotor and driveshaft at each operating point, shape (B, n_op, 2).

    The one-sided response PSD of `freqresp.response_psd` (linearised model; broadband motor noise plus the tonal
    order lines, each tone as power/Δf in its bin) summed over the uniform grid `response_grid_hz()`:
    mean square = Σ S(f_k) Δf, level = 10 log10(mean square / (1 rad/s)²).
    """
    from . import freqresp

    f = response_grid_hz()

    def one(row):
        mdl = set_params(model, dict(zip(names, row, strict=True)))
        lv = []
        for tq, rpm in operating_points:
            S = freqresp.response_psd(mdl, tq, rpm, f, dofs=_RESPONSE_DOFS)
            lv.append(10.0 * jnp.log10(jnp.sum(S, axis=0) * _RESPONSE_DF_HZ))
        return jnp.stack(lv)

    return jax.vmap(one)(values)


def parse_operating_points(specs: Sequence[str] | None, source: str = "--op") -> tuple[tuple[float, float], ...]:
    """`TORQUE_NM@RPM` strings → ((T, rpm), …)."""
    out = []
    for s in specs or ():
        if "@" not in s:
            raise InputError(f"{source}: '{s}' is not TORQUE_NM@RPM; expected e.g. 4.0@1680.")
        t, r = s.split("@", 1)
        tq = _float(t, s, source, "torque")
        rpm = _float(r, s, source, "speed")
        if rpm <= 0:
            raise InputError(f"{source}: speed in '{s}' is {rpm:g} rpm; expected a positive speed.")
        out.append((tq, rpm))
    return tuple(out)


# --- devices, sharding, multi-host ------------------------------------------------------------------------------------

_DIST_ENV = ("TORSION_JAX_COORDINATOR", "TORSION_JAX_NUM_PROCESSES", "TORSION_JAX_PROCESS_ID")
_dist_done = False


def maybe_initialize_distributed() -> bool:
    """Call `jax.distributed.initialize()` when a multi-host run is configured; returns whether it did.

    Configured means either `TORSION_JAX_COORDINATOR=host:port`, `TORSION_JAX_NUM_PROCESSES`,
    `TORSION_JAX_PROCESS_ID` (explicit), or `TORSION_JAX_DISTRIBUTED=1` (let JAX detect the cluster: SLURM, Open MPI,
    Kubernetes, TPU pods). Must run before any computation; calling it twice is harmless.
    """
    global _dist_done
    if _dist_done:
        return True
    env = os.environ
    if all(k in env for k in _DIST_ENV):
        try:
            n, pid = int(env["TORSION_JAX_NUM_PROCESSES"]), int(env["TORSION_JAX_PROCESS_ID"])
        except ValueError:
            raise InputError(
                "environment: TORSION_JAX_NUM_PROCESSES and TORSION_JAX_PROCESS_ID must be integers; found "
                f"{env['TORSION_JAX_NUM_PROCESSES']!r}, {env['TORSION_JAX_PROCESS_ID']!r}."
            ) from None
        jax.distributed.initialize(coordinator_address=env["TORSION_JAX_COORDINATOR"], num_processes=n,
                                   process_id=pid)
        _dist_done = True
    elif env.get("TORSION_JAX_DISTRIBUTED", "") == "1":
        jax.distributed.initialize()
        _dist_done = True
    return _dist_done


def design_mesh(devices=None):
    """1-D `jax.sharding.Mesh` over `devices` (default: all devices of all processes), axis name `design`."""
    devs = np.array(jax.devices() if devices is None else list(devices))
    return jax.sharding.Mesh(devs, ("design",))


def _place(values: np.ndarray, mesh):
    """Put a (B, P) chunk on the mesh, sharded over the design axis (B a multiple of the device count).

    Multi-host: every process holds the whole chunk (it is a pure function of the arguments) and contributes its
    addressable shards.
    """
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("design"))
    if jax.process_count() == 1:
        return jax.device_put(values, sharding)
    return jax.make_array_from_callback(values.shape, sharding, lambda idx: values[idx])


def _gather(tree):
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def evaluate_sharded(evaluator: DesignEvaluator, values: np.ndarray, mesh=None, pad_to: int | None = None):
    """Evaluate designs `values` (B, P) data-parallel over the mesh; the batch is padded (by repeating the last design)
    to `pad_to` or to a multiple of the device count, and the padding dropped again. Returns the column dict."""
    mesh = design_mesh() if mesh is None else mesh
    nd = mesh.devices.size
    B = values.shape[0]
    target = max(B, pad_to or 0)
    target = -(-target // nd) * nd
    padded = values if target == B else np.concatenate([values, np.repeat(values[-1:], target - B, axis=0)])
    raw = _gather(evaluator.raw(_place(np.ascontiguousarray(padded), mesh)))
    raw = {k: np.asarray(v)[..., :B] for k, v in raw.items()}
    return evaluator.table(values, raw)


# --- table I/O --------------------------------------------------------------------------------------------------------


def _have_pyarrow() -> bool:
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return os.environ.get("TORSION_JAX_NO_PYARROW", "") != "1"


def _write_chunk(cols: dict[str, np.ndarray], path: Path, fmt: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        arrays = {}
        for k, v in cols.items():
            if v.dtype == object:
                arrays[k] = pa.array(list(v), type=pa.string()).dictionary_encode()
            else:
                arrays[k] = pa.array(v)
        pq.write_table(pa.table(arrays), tmp)
    else:
        import csv

        keys = list(cols)
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(keys)
            rows = zip(*[cols[k].tolist() for k in keys], strict=True)
            for r in rows:
                w.writerow([repr(x) if isinstance(x, float) else x for x in r])
    os.replace(tmp, path)


def _concat_chunks(paths: list[Path], out: Path, fmt: str) -> None:
    """Stream the chunk files into one table file (bounded memory), atomically."""
    tmp = out.with_name(f".{out.name}.tmp")
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        writer = None
        try:
            for p in paths:
                t = pq.read_table(p)
                # unify dictionary columns to plain strings so all chunks share one schema
                t = pa.table({n: (c.cast(pa.string()) if pa.types.is_dictionary(c.type) else c)
                              for n, c in zip(t.column_names, t.columns, strict=True)})
                if writer is None:
                    writer = pq.ParquetWriter(tmp, t.schema)
                writer.write_table(t)
        finally:
            if writer is not None:
                writer.close()
    else:
        with open(tmp, "w") as fo:
            for i, p in enumerate(paths):
                with open(p) as fi:
                    header = fi.readline()
                    if i == 0:
                        fo.write(header)
                    for line in fi:
                        fo.write(line)
    os.replace(tmp, out)


def read_table(path: str | Path):
    """Read a sweep table (`sweep.parquet` or `sweep.csv`, or the folder holding it) into a pandas DataFrame
    (`tables.read_sweep`)."""
    from .tables import read_sweep

    return read_sweep(path)


# --- the chunked, resumable sweep -------------------------------------------------------------------------------------


def _design_fingerprint(model) -> str:
    leaves = jax.tree_util.tree_leaves(model)
    h = hashlib.sha256(repr(jax.tree_util.tree_structure(model)).encode())
    for x in leaves:
        h.update(np.ascontiguousarray(np.asarray(x, dtype=np.float64)).tobytes())
    return h.hexdigest()


def sweep(model, ranges: Sequence[ParamRange], samples: int, *, method: str = "lhs", seed: int = 0,
          rpm: tuple[float, float] | None = None, chunk: int = 8192, out: str | Path | None = None,
          sensitivities: bool = True, track: bool = True, operating_points: Sequence[tuple[float, float]] = (),
          progress: bool = False, devices=None, fast: bool = True, path: str = "auto",
          design_label: str | None = None):
    """Run a design sweep. With `out`, chunks are written to `out` as they finish and the sweep resumes.

    **Arguments:**
    - `model`: the nominal design (`DriveUnit` or an extended model); unswept parameters keep its values.
    - `ranges`: `ParamRange`s (see `parse_param_ranges`).
    - `samples`: number of designs N (a P-th power for `grid`).
    - `method`: `"lhs"`, `"random"` or `"grid"`; `seed`: sampling seed.
    - `rpm`: rotor speed range [rpm] of the margins (default: `parse_rpm(None, model)`).
    - `chunk`: designs per compiled batch (memory is O(chunk), not O(N)).
    - `out`: output folder (`sweep.parquet` or `sweep.csv`, `summary.json`, `manifest.json`); `None` → in memory.
    - `sensitivities`, `track`, `operating_points`: optional outputs (`SweepConfig`).
    - `progress`: show progress on stderr (`progress.Progress`); `devices`: devices of the mesh (default all).
    - `fast`, `path`: formulation of the modes (`SweepConfig`).

    **Returns:** `(table, summary)` — `table` a dict of numpy columns (in memory, `out=None`) or the path of the
    table file; `summary` the `torsion-jax/sweep/1` object.
    """
    if samples < 1:
        raise InputError(f"--samples: {samples}; expected a positive number of designs.")
    if chunk < 1:
        raise InputError(f"--chunk: {chunk}; expected a positive number of designs per batch.")
    if method not in ("lhs", "random", "grid"):
        raise InputError(f"--method: '{method}'; expected one of lhs, random, grid.")
    if method == "grid":
        grid_points_per_axis(samples, len(ranges))
    rpm = parse_rpm(None, model) if rpm is None else (float(rpm[0]), float(rpm[1]))
    cfg = SweepConfig(names=tuple(r.name for r in ranges), rpm=rpm, sensitivities=sensitivities, track=track,
                      operating_points=tuple(operating_points), fast=fast, path=path)
    mesh = design_mesh(devices)
    nd = mesh.devices.size
    chunk_eff = -(-min(chunk, samples) // nd) * nd
    n_chunks = -(-samples // chunk_eff)
    evaluator = get_evaluator(model, cfg)
    columns = evaluator.columns()
    fmt = "parquet" if _have_pyarrow() else "csv"
    args = {
        "schema": SCHEMA, "design": _design_fingerprint(model), "parameters": [r.to_dict() for r in ranges],
        "samples": samples, "method": method, "seed": seed, "rpm": list(rpm), "chunk": chunk_eff,
        "sensitivities": sensitivities, "track": track, "operating_points": [list(o) for o in operating_points],
        "columns": columns, "format": fmt,
    }
    args_hash = hashlib.sha256(json.dumps(args, sort_keys=True).encode()).hexdigest()
    t0 = time.perf_counter()

    def chunk_values(c):
        start, stop = c * chunk_eff, min(samples, (c + 1) * chunk_eff)
        return sample_designs(ranges, samples, method, seed, start, stop)

    bar = None
    if progress:
        from .progress import Progress  # a bar on a terminal, periodic lines elsewhere, nothing under --quiet

        bar = Progress("sweep", total=samples, unit="design")
    stats = _Stats(columns)
    run = _SweepRun(evaluator=evaluator, ranges=ranges, samples=samples, method=method, seed=seed, rpm=rpm,
                    columns=columns, stats=stats, args=args, args_hash=args_hash, n_chunks=n_chunks,
                    chunk_values=chunk_values, mesh=mesh, chunk_eff=chunk_eff, nd=nd, fmt=fmt, bar=bar, t0=t0,
                    label=design_label or model.name)
    try:
        if out is None:
            parts = []
            for c in range(n_chunks):
                vals = chunk_values(c)
                cols = evaluate_sharded(evaluator, vals, mesh, pad_to=chunk_eff)
                stats.update(cols)
                parts.append(cols)
                if bar is not None:
                    bar.update(len(vals))
            table = {k: np.concatenate([p[k] for p in parts]) for k in columns}
            elapsed = time.perf_counter() - t0
            return table, _summary(run, elapsed, None)
        return _sweep_to_dir(Path(out), run)
    finally:
        if bar is not None:
            bar.close()


@dataclasses.dataclass
class _SweepRun:
    """One sweep's settings and running state, shared by the in-memory and the folder paths of `sweep`."""

    evaluator: Any
    ranges: Any
    samples: int
    method: str
    seed: int
    rpm: tuple[float, float]
    columns: list[str]
    stats: Any
    args: dict
    args_hash: str
    n_chunks: int
    chunk_values: Callable
    mesh: Any
    chunk_eff: int
    nd: int
    fmt: str
    bar: Any
    t0: float
    label: str


def _sweep_to_dir(out: Path, run: _SweepRun):
    """The sweep into the folder `out`: chunk files, resumable from its manifest, then the table and summary."""
    from .outputs import to_json, write_text_atomic

    stats, args, args_hash, n_chunks, fmt, bar = run.stats, run.args, run.args_hash, run.n_chunks, run.fmt, run.bar
    samples, chunk_eff = run.samples, run.chunk_eff

    if out.exists() and not out.is_dir():
        raise InputError(f"--out: '{out}' exists and is not a folder; expected an output folder.")
    table_path = out / f"sweep.{fmt}"
    manifest_path = out / "manifest.json"
    chunk_dir = out / ".sweep-chunks"
    if manifest_path.exists():
        try:
            old = json.loads(manifest_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise InputError(f"{manifest_path}: not a sweep manifest; expected a folder of torsion-jax sweep "
                             "outputs or a new folder.") from None
        if old.get("args_hash") != args_hash:
            raise InputError(
                f"{manifest_path}: holds a sweep with other arguments (hash {str(old.get('args_hash'))[:12]}, this "
                f"run {args_hash[:12]}); expected the same arguments to resume, or a new --out folder."
            )
        if old.get("complete") and table_path.exists() and (out / "summary.json").exists():
            summary = json.loads((out / "summary.json").read_text())
            return table_path, summary
    lead = jax.process_index() == 0
    if lead:
        out.mkdir(parents=True, exist_ok=True)
        chunk_dir.mkdir(exist_ok=True)
        write_text_atomic(manifest_path, to_json({"args_hash": args_hash, "args": args, "n_chunks": n_chunks,
                                                  "complete": False}))
    paths = [chunk_dir / f"chunk_{c:06d}.{fmt}" for c in range(n_chunks)]
    # Decide once which chunks are done, before any is written: with several processes every one must run the same
    # chunks (each chunk is a collective computation), so the listing is taken before a barrier.
    done = [p.exists() for p in paths]
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"torsion-jax sweep {args_hash[:16]} start")
    resumed = 0
    for c in range(n_chunks):
        if done[c]:
            stats.update_from_file(paths[c], fmt)
            resumed += 1
            if bar is not None:
                bar.update(min(samples, (c + 1) * chunk_eff) - c * chunk_eff)
            continue
        vals = run.chunk_values(c)
        cols = evaluate_sharded(run.evaluator, vals, run.mesh, pad_to=chunk_eff)
        stats.update(cols)
        if lead:
            _write_chunk(cols, paths[c], fmt)
        if bar is not None:
            bar.update(len(vals))
    elapsed = time.perf_counter() - run.t0
    summary = _summary(run, elapsed, table_path.name)
    summary["resumed_chunks"] = resumed
    if lead:
        _concat_chunks(paths, table_path, fmt)
        write_text_atomic(out / "summary.json", to_json(summary))
        write_text_atomic(manifest_path, to_json({"args_hash": args_hash, "args": args, "n_chunks": n_chunks,
                                                  "complete": True}))
        for p in paths:
            p.unlink(missing_ok=True)
        try:
            chunk_dir.rmdir()
        except OSError:
            pass
    return table_path, summary


class _Stats:
    """Running min / max / mean of the numeric columns and the best design (largest `min_margin_pct`)."""

    def __init__(self, columns):
        self.columns = columns
        self.n = 0
        self.sum: dict[str, float] = {}
        self.min: dict[str, float] = {}
        self.max: dict[str, float] = {}
        self.best: dict | None = None
        self.crossing = 0

    def update(self, cols):
        n = len(cols["min_margin_pct"])
        for k, v in cols.items():
            if v.dtype == object:
                continue
            v = np.asarray(v, dtype=np.float64)
            self.sum[k] = self.sum.get(k, 0.0) + float(v.sum())
            self.min[k] = min(self.min.get(k, np.inf), float(v.min()))
            self.max[k] = max(self.max.get(k, -np.inf), float(v.max()))
        mm = cols["min_margin_pct"]
        i = int(np.argmax(mm))
        if self.best is None or mm[i] > self.best["min_margin_pct"]:
            self.best = {k: (v[i].item() if hasattr(v[i], "item") else v[i]) for k, v in cols.items()
                         if not k.startswith("dlnf")}
        self.crossing += int((cols["n_crossings"] > 0).sum())
        self.n += n

    def update_from_file(self, path, fmt):
        if fmt == "parquet":
            import pyarrow.parquet as pq

            t = pq.read_table(path)
            import pyarrow as pa

            cols = {}
            for n, c in zip(t.column_names, t.columns, strict=True):
                text = pa.types.is_dictionary(c.type) or pa.types.is_string(c.type)
                cols[n] = np.asarray(c.to_pylist(), dtype=object) if text else c.to_numpy()
        else:
            import csv

            with open(path, newline="") as fh:
                rows = list(csv.reader(fh))
            header, body = rows[0], rows[1:]
            cols = {}
            for j, k in enumerate(header):
                raw = [r[j] for r in body]
                try:
                    cols[k] = np.array([float(x) for x in raw])
                except ValueError:  # order names
                    cols[k] = np.array(raw, dtype=object)
        self.update(cols)

    def as_dict(self):
        return {k: {"min": self.min[k], "max": self.max[k], "mean": self.sum[k] / max(self.n, 1)}
                for k in self.columns if k in self.sum and not k.startswith("dlnf")}


def _summary(run: _SweepRun, elapsed: float, table_name: str | None) -> dict:
    """summary.json of a finished sweep (docs/sweeps.md)."""
    ev, stats, rpm = run.evaluator, run.stats, run.rpm
    return {
        "schema": SCHEMA,
        "design": run.label,
        "designs": int(run.samples),
        "columns": run.columns,
        "table": table_name,
        "parameters": [r.to_dict() for r in run.ranges],
        "method": run.method,
        "seed": run.seed,
        "rpm_range": list(rpm),
        "orders": [{"name": o.name, "order": o.order, "family": o.family} for o in ev.orders],
        "nominal_frequencies_hz": ev.nominal_hz.tolist(),
        "sensitivity_parameters": list(ev.sens_names),
        "margin_definition": "100*max(k*n_lo - f, f - k*n_hi, 0)/f, minimised over modes and orders [%]",
        "fraction_with_crossings": stats.crossing / max(stats.n, 1),
        "best_design": stats.best,
        "statistics": stats.as_dict(),
        "devices": int(run.nd),
        "processes": int(jax.process_count()),
        "elapsed_s": elapsed,
        "args_hash": run.args_hash,
    }


# --- design changes that buy margin -----------------------------------------------------------------------------------

MARGIN_CAP_PCT = 10.0


def margin_score(mode_margin_pct, cap_pct: float = MARGIN_CAP_PCT):
    """J = Σ_i min(margin_i, cap) [%]: the margin summed over the modes, each capped at `cap_pct` (a mode that far
    from every order line is taken as safe, so J rewards margin only where it is lacking)."""
    return jnp.sum(jnp.minimum(mode_margin_pct, cap_pct), axis=-1)


def margin_improvements(model, rpm: tuple[float, float] | None = None, *, names: Sequence[str] | None = None,
                        factors: Sequence[float] = (0.8, 0.9, 1.1, 1.25), cap_pct: float = MARGIN_CAP_PCT,
                        top: int = 5) -> tuple[dict, list[dict]]:
    """The single-parameter design changes that buy the most resonance margin.

    Method: every parameter p of `names` (default the inertias and stiffnesses) is scaled by every factor a of
    `factors`. The first-order prediction uses the normalised sensitivities, f_i' = f_i a^(∂ln f_i/∂ln p) (exact
    for a power law), the exact value re-solves the modes of the changed design (batched). Each change is scored by
    the capped margin sum J (`margin_score`; ties broken by the margin summed with twice the cap), and the best
    factor of each parameter is kept; the `top` parameters
    with the largest exact gain ΔJ are returned, together with their effect on `min_margin_pct` and the number
    of crossings.

    **Returns:** `(baseline, changes)`: baseline `{"score_pct", "min_margin_pct", "n_crossings", "mode_margin_pct"}`
    and a list of dicts `{"parameter", "factor", "change", "score_pct", "gain_pct", "predicted_gain_pct",
    "min_margin_pct", "predicted_min_margin_pct", "n_crossings", "mode_margin_pct"}`, best first.
    """
    from .modal import modes, sensitivity_closed_form

    rpm = parse_rpm(None, model) if rpm is None else rpm
    names = list(param_names(model, ("inertia", "stiffness")) if names is None else names)
    m0 = modes(model)
    f0 = np.asarray(m0.frequency_hz)
    S = np.asarray(sensitivity_closed_form(model, names, m0))
    orders = np.array([o.order for o in excitation_orders(model)])
    lo, hi = rpm[0] / 60.0, rpm[1] / 60.0
    _, mm0, _, min0, nc0 = (np.asarray(x) for x in resonance_margins(f0[None], orders, lo, hi))
    J0 = float(margin_score(mm0)[0]) if cap_pct == MARGIN_CAP_PCT else float(np.minimum(mm0, cap_pct).sum())
    base = {"score_pct": J0, "min_margin_pct": float(min0[0]), "n_crossings": int(nc0[0]),
            "mode_margin_pct": mm0[0].tolist()}
    p0 = np.array([float(get_param(model, n)) for n in names])
    rows, meta = [], []
    for j, n in enumerate(names):
        for a in factors:
            v = p0.copy()
            v[j] *= a
            rows.append(v)
            meta.append((j, n, a))
    ev = get_evaluator(model, SweepConfig(tuple(names), (float(rpm[0]), float(rpm[1])), sensitivities=False,
                                          track=False))
    cols = ev(np.array(rows))
    m = ev.n_modes
    mm = np.stack([cols[f"margin{i + 1}_pct"] for i in range(m)], axis=1)
    J = np.minimum(mm, cap_pct).sum(axis=1)
    fpred = np.stack([f0 * a ** S[:, j] for j, _, a in meta])
    _, mmp, _, minp, _ = (np.asarray(x) for x in resonance_margins(fpred, orders, lo, hi))
    Jp = np.minimum(mmp, cap_pct).sum(axis=1)
    tie = np.minimum(mm, 2 * cap_pct).sum(axis=1)  # tie-break: margin beyond the cap, up to twice the cap
    best: dict[str, int] = {}
    for k, (_, n, _) in enumerate(meta):
        if n not in best or (J[k], tie[k]) > (J[best[n]], tie[best[n]]):
            best[n] = k
    ranked = sorted(best.values(), key=lambda k: (-J[k], -tie[k]))[:top]
    out = []
    for k in ranked:
        j, n, a = meta[k]
        out.append({
            "parameter": n, "factor": a, "change": f"{n} x{a:g} ({100 * (a - 1):+.0f} %)",
            "score_pct": float(J[k]), "gain_pct": float(J[k] - J0), "predicted_gain_pct": float(Jp[k] - J0),
            "min_margin_pct": float(cols["min_margin_pct"][k]), "predicted_min_margin_pct": float(minp[k]),
            "n_crossings": int(cols["n_crossings"][k]), "mode_margin_pct": mm[k].tolist(),
        })
    return base, out
