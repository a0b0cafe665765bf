"""The compiled design evaluator: design values (B, P) → what a sweep reports of each design.

Per design (all float64):
- `f1_hz … fm_hz`: the elastic eigenfrequencies, ascending [Hz];
- `dlnf{i}/dln[{p}]`: the normalised sensitivities ∂ln f_i/∂ln p over the inertias and stiffnesses (Eq. 9);
- the resonance margins against the excitation orders over a rotor-speed range (`margins.py`);
- optionally `mode{j}_hz`, `mode{j}_mac`: the modes tracked by MAC against the nominal design's modes;
- optionally the RMS speed response at chosen operating points (frequency domain).

One program evaluates a batch: `jax.vmap` over the designs (or the batched 8-DOF kernels), jit-compiled. The nominal
model, its reference mode shapes and the order lines are *arguments* of that program, not constants baked into it:
they are split once into their arrays (traced) and the rest (static: the pytree structure with the model's name and
topology), so one compilation serves every design of the same structure and every `SweepConfig` with the same
outputs and parameter names, whatever the values and the speed range. The split is done once per evaluator, not on
every call as `eqx.filter_jit` does: hashing and comparing the model's static part per call would cost a few percent
of a chunk's evaluation, the flat form's static part costs one tree-structure hash.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..model.drive_unit import DOFS, ELEMENTS, RADII, model_matrices, param_names, set_params
from ..model.orders import Order, excitation_orders
from .margins import margins_soa, order_lines_hz

TWO_PI = 2.0 * math.pi
SENS_PARAMS_8DOF: tuple[str, ...] = tuple(f"inertia.{d}" for d in DOFS) + tuple(f"stiffness.{e}" for e in ELEMENTS)
# `SweepConfig.path`: how the modes of the designs are computed
#   "auto"      "8dof" for a model whose matrices are the 8-DOF chain's (`model.is_8dof_chain()`), else "generic";
#   "8dof"      the 8-DOF chain's batched kernels (`batched.batched_modes_soa_fs`, or `batched.batched_modes_eigh`
#               when MAC tracking needs the mode shapes);
#   "8dof-eigh" the 8-DOF chain by a dense batched `jnp.linalg.eigh` (`modes_8dof`, the reference formulation);
#   "generic"   `jax.vmap` of `modal.modes` + `modal.sensitivity_of_modes` over models built with `set_params`.
PATHS = ("auto", "8dof", "8dof-eigh", "generic")
RESPONSE_DOFS = ("rotor", "driveshaft")
# the response levels' uniform frequency grid: RESPONSE_DF_HZ … RESPONSE_FMAX_HZ in steps of RESPONSE_DF_HZ [Hz]
RESPONSE_DF_HZ = 2.0
RESPONSE_FMAX_HZ = 5000.0


# --- modes of many 8-DOF designs -------------------------------------------------------------------------------------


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

    This is the reference formulation (the one `modal.modes` uses, batched; `SweepConfig(path="8dof-eigh")`);
    `batched.batched_modes` is the fast one.

    **Arguments:** `inertia` (B, 8) [kg m²], `radius` (B, 6) [m], `stiffness` (B, 7) [N m/rad, N/m].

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


# --- response levels at operating points ------------------------------------------------------------------------------


def response_grid_hz() -> np.ndarray:
    """The uniform frequency grid [Hz] of the response levels: 2 Hz … 5 kHz in 2 Hz steps."""
    return np.arange(RESPONSE_DF_HZ, RESPONSE_FMAX_HZ + 0.5 * RESPONSE_DF_HZ, RESPONSE_DF_HZ)


def _response_levels(model, names, values, operating_points):
    """RMS speed fluctuation [dB re 1 rad/s] of rotor and driveshaft at each operating point, shape (B, n_op, 2).

    The one-sided response PSD of `freqresp.response_psd` (linearised model; broadband motor noise plus the tonal
    order lines, each tone as power/Δf in its bin) summed over the uniform grid `response_grid_hz()`:
    mean square = Σ S(f_k) Δf, level = 10 log10(mean square / (1 rad/s)²).
    """
    from .. import freqresp

    f = response_grid_hz()

    def one(row):
        mdl = set_params(model, dict(zip(names, row, strict=True)))
        lv = []
        for tq, rpm in operating_points:
            S = freqresp.response_psd(mdl, tq, rpm, f, dofs=RESPONSE_DOFS)
            lv.append(10.0 * jnp.log10(jnp.sum(S, axis=0) * RESPONSE_DF_HZ))
        return jnp.stack(lv)

    return jax.vmap(one)(values)


# --- the configuration and the compiled program ----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """What each design of a sweep computes.

    **Fields:**
    - `names`: swept parameter names, in column order of the design values.
    - `rpm`: rotor speed range (lo, hi) [rpm] of the margins.
    - `sensitivities`: emit the normalised sensitivity columns.
    - `track`: emit MAC-tracked mode columns (`mode{j}_hz`, `mode{j}_mac`).
    - `operating_points`: `((motor_torque_Nm, rotor_speed_rpm), …)` for response levels.
    - `path`: how the modes are computed, one of `PATHS`: `"auto"` (default: `"8dof"` for the 8-DOF chain, else
      `"generic"`), `"8dof"` (the batched kernels of `batched.py`), `"8dof-eigh"` (the dense `jnp.linalg.eigh`
      reference, `modes_8dof`), `"generic"` (vmap of `modal.modes` over models built with `set_params`).
    - `fast`: deprecated, `None` unless given: `fast=False` selected the `"8dof-eigh"` formulation where `path`
      resolves to `"8dof"`, `fast=True` the default; use `path` instead (a `DeprecationWarning`).
    """

    names: tuple[str, ...]
    rpm: tuple[float, float]
    sensitivities: bool = True
    track: bool = True
    operating_points: tuple[tuple[float, float], ...] = ()
    fast: bool | None = None
    path: str = "auto"

    def __post_init__(self):
        if self.path not in PATHS:
            raise ValueError(f"SweepConfig.path is {self.path!r}; expected one of {', '.join(PATHS)}")
        if self.fast is not None:
            warnings.warn("SweepConfig(fast=...) is deprecated: use path='8dof-eigh' for fast=False (the dense eigh "
                          "reference) and the default path for fast=True", DeprecationWarning, stacklevel=3)

    def formulation(self, model) -> str:
        """The formulation of the modes for `model`: `"8dof"`, `"8dof-eigh"` or `"generic"` (`path` resolved; a
        `ValueError` for an 8-DOF formulation on a model that is not the 8-DOF chain)."""
        chain = model.is_8dof_chain()
        path = self.path if self.path != "auto" else ("8dof" if chain else "generic")
        if path in ("8dof", "8dof-eigh") and not chain:
            raise ValueError(f"the {path!r} sweep path needs a model whose matrices are the 8-DOF chain's "
                             "(model.is_8dof_chain()); use path='generic' or 'auto'")
        if path == "8dof" and self.fast is False:
            path = "8dof-eigh"
        return path


@dataclasses.dataclass(frozen=True)
class _Plan:
    """The static part of the program: what it computes, not with which numbers (a static argument of the jit)."""

    names: tuple[str, ...]
    formulation: str
    sens_names: tuple[str, ...]
    sensitivities: bool
    track: bool
    operating_points: tuple[tuple[float, float], ...]


class EvaluatorInputs(eqx.Module):
    """The numbers the compiled program reads besides the design values (all traced).

    **Fields:** `model` the nominal design (unswept parameters keep its values); `y_ref` (N, m) its mass-weighted
    unit mode shapes (the MAC reference); `line_lo_hz`, `line_hi_hz` (K,) the order lines over the speed range
    (`margins.order_lines_hz`).
    """

    model: Any
    y_ref: Any
    line_lo_hz: Any
    line_hi_hz: Any


def _mass(model):
    return model_matrices(model)[0]


def _modes_8dof_chain(plan: _Plan, model, values_t):
    """8-DOF formulations on (P, B) values → freq (m, B), sens (S, m, B), y (N, m, B) or None (design axis last)."""
    from .. import batched

    keys = [f"inertia.{d}" for d in DOFS] + [f"radius.{k}" for k in RADII] + [f"stiffness.{e}" for e in ELEMENTS]
    nominal = ([getattr(model.inertia, d) for d in DOFS] + [getattr(model.radius, k) for k in RADII]
               + [getattr(model.stiffness, e) for e in ELEMENTS])
    B = values_t.shape[1]
    # rows of the (21, B) parameter block: a swept row from `values_t`, else the nominal value (static gather)
    rows = [values_t[plan.names.index(k)] if k in plan.names else jnp.full((B,), v)
            for k, v in zip(keys, nominal, strict=True)]
    full = jnp.stack(rows)
    inertia, radius, stiff = full[:8], full[8:14], full[14:]
    if plan.formulation == "8dof" and not plan.track:
        freq, sens = batched.batched_modes_soa_fs(inertia, radius, stiff)[:2]  # (m, B), (S, m, B)
        return freq, sens, None
    if plan.formulation == "8dof":
        freq, sens, v = batched.batched_modes_eigh(inertia.T, radius.T, stiff.T)
        y = jnp.sqrt(inertia.T)[:, :, None] * v
    elif plan.track:
        freq, sens, y = modes_8dof(inertia.T, radius.T, stiff.T, shapes=True)
    else:
        freq, sens = modes_8dof(inertia.T, radius.T, stiff.T)
        y = None
    return freq.T, jnp.transpose(sens, (2, 1, 0)), (None if y is None else jnp.transpose(y, (1, 2, 0)))


def _modes_generic(plan: _Plan, model, values_t):
    """vmap of `modal.modes` on (P, B) values → freq (m, B), sens (S, m, B), y (N, m, B)."""
    from ..modal import modes, sensitivity_of_modes

    def one(row):
        mdl = set_params(model, dict(zip(plan.names, row, strict=True)))
        m = modes(mdl)
        s = sensitivity_of_modes(mdl, plan.sens_names, m)
        M = _mass(mdl)
        y = jnp.sqrt(jnp.diag(M))[:, None] * m.shapes
        return m.frequency_hz, s, y

    f, s, y = jax.vmap(one)(values_t.T)
    return f.T, jnp.transpose(s, (2, 1, 0)), jnp.transpose(y, (1, 2, 0))


class _ArrayLeaf:
    """The marker of an array leaf's place among the static leaves (one instance, equal only to itself)."""

    def __repr__(self):
        return "<array>"


_ARRAY = _ArrayLeaf()


def _split_inputs(inputs: EvaluatorInputs) -> tuple[tuple, tuple]:
    """`(structure, arrays)`: the static part of `inputs` as (tree structure, its leaves with each array replaced by
    a marker) and the array leaves, in order (as `eqx.partition(inputs, eqx.is_array)`, flattened)."""
    leaves, treedef = jax.tree_util.tree_flatten(inputs)
    arrays = tuple(x for x in leaves if eqx.is_array(x))
    return (treedef, tuple(_ARRAY if eqx.is_array(x) else x for x in leaves)), arrays


def _join_inputs(structure: tuple, arrays: tuple) -> EvaluatorInputs:
    treedef, leaves = structure
    it = iter(arrays)
    return jax.tree_util.tree_unflatten(treedef, [next(it) if x is _ARRAY else x for x in leaves])


def _evaluate(plan: _Plan, structure: tuple, arrays: tuple, values):
    """values (B, P) → dict of arrays with the design axis last (`DesignEvaluator.raw`); `structure`, `arrays` the
    two parts of the `EvaluatorInputs` (`_split_inputs`)."""
    inputs = _join_inputs(structure, arrays)
    values_t = values.T
    if plan.formulation == "generic":
        freq, sens, y = _modes_generic(plan, inputs.model, values_t)
    else:
        freq, sens, y = _modes_8dof_chain(plan, inputs.model, values_t)
    mode_margin, nearest, min_margin, n_cross, critical = margins_soa(freq, inputs.line_lo_hz, inputs.line_hi_hz)
    out = {"freq": freq, "mode_margin": mode_margin, "nearest": nearest, "min_margin": min_margin,
           "n_cross": n_cross, "critical_mode": critical}
    if plan.sensitivities:
        out["sens"] = sens
    if plan.track:
        perm, mac = mac_tracking(inputs.y_ref, jnp.transpose(y, (2, 0, 1)))
        out["tracked_hz"] = jnp.take_along_axis(freq.T, perm, axis=1).T
        out["tracked_mac"] = mac.T
    if plan.operating_points:
        out["response_db"] = jnp.transpose(
            _response_levels(inputs.model, plan.names, values, plan.operating_points), (1, 2, 0))
    return out


_compiled = jax.jit(_evaluate, static_argnums=(0, 1))  # one executable per (plan, structure, shapes, placement)


class DesignEvaluator:
    """A design evaluator: `values (B, P) → dict of (B, …) arrays`, one compiled program per model structure.

    **Arguments:** `model` the nominal design (any `AbstractDriveModel`), `config` a `SweepConfig`.

    **Attributes:** `orders` (the excitation orders), `order_values` (K,), `formulation` (`SweepConfig.formulation`),
    `sens_names`, `n_modes`, `nominal_hz` (the nominal design's eigenfrequencies [Hz]), `inputs` (the program's
    `EvaluatorInputs`).
    """

    def __init__(self, model, config: SweepConfig):
        from ..modal import modes

        self.model = model
        self.config = config
        self.orders: list[Order] = excitation_orders(model)
        self.order_values = np.array([o.order for o in self.orders])
        self.formulation = config.formulation(model)
        chain = self.formulation != "generic"
        self.sens_names = SENS_PARAMS_8DOF if chain else tuple(param_names(model, ("inertia", "stiffness")))
        m0 = modes(model)
        self.n_modes = int(m0.frequency_hz.shape[0])
        M0 = np.asarray(_mass(model))
        y_ref = jnp.asarray(np.sqrt(np.diag(M0))[:, None] * np.asarray(m0.shapes))
        self.nominal_hz = np.asarray(m0.frequency_hz)
        lo, hi = order_lines_hz(self.order_values, config.rpm[0] / 60.0, config.rpm[1] / 60.0)
        # numpy leaves become device arrays once here, not in every call
        inputs = EvaluatorInputs(model, y_ref, jnp.asarray(lo), jnp.asarray(hi))
        self.inputs = jax.tree_util.tree_map(lambda x: jnp.asarray(x) if isinstance(x, np.ndarray) else x, inputs)
        self._structure, self._arrays = _split_inputs(self.inputs)
        self._plan = _Plan(tuple(config.names), self.formulation, self.sens_names, config.sensitivities,
                           config.track, tuple(config.operating_points))

    @property
    def y_ref(self):
        """The nominal design's mass-weighted unit mode shapes (N, m), the MAC reference."""
        return self.inputs.y_ref

    def columns(self) -> list[str]:
        """The column names, in output order."""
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
            cols += [f"op{k + 1}_{ch}_rms_db" for ch in RESPONSE_DOFS]
        return cols

    def raw(self, values, inputs: EvaluatorInputs | None = None) -> dict[str, Any]:
        """Run the compiled program on a (B, P) array (any placement/sharding); returns device arrays with the
        design axis last: `freq` (m, B), `sens` (S, m, B) (∂ln f_i/∂ln p_k at [k, i]), `mode_margin`,
        `nearest` (m, B), `min_margin`, `n_cross`, `critical_mode` (B,), `tracked_hz`, `tracked_mac` (m, B),
        `response_db` (n_op, 2, B). `inputs`: `self.inputs` placed elsewhere (replicated on a multi-host mesh by
        `evaluate_sharded`), default `self.inputs`."""
        arrays = self._arrays if inputs is None else _split_inputs(inputs)[1]
        return _compiled(self._plan, self._structure, arrays, values)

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
                for c, ch in enumerate(RESPONSE_DOFS):
                    cols[f"op{k + 1}_{ch}_rms_db"] = r[k, c]
        return cols

    def __call__(self, values) -> dict[str, np.ndarray]:
        """Evaluate designs `values` (B, P) on the default device; returns the column dict."""
        values = np.asarray(values, dtype=np.float64)
        return self.table(values, jax.device_get(self.raw(jnp.asarray(values))))


def get_evaluator(model, config: SweepConfig) -> DesignEvaluator:
    """A `DesignEvaluator` of `model` and `config`. The compiled program is shared by every model of the same
    structure (the jit's own cache), so a new evaluator costs the nominal modes only, not a compilation."""
    return DesignEvaluator(model, config)
