"""Transient simulation of the drive unit with diffrax: vector field, equilibrium start, steady runs and ramp-ups.

State: `y = concatenate([q, qd])`, shape (2N,): angles φ [rad] (and, for an extended model, lateral displacements [m])
and their rates. The equations of motion are

    M q̈ = internal_forces(model, t, q, q̇, ctx) + T_m(t, φ_rotor) e_rotor + T_load(t, φ8, ω8) e_sprocket

with the element chain of docs/physics.md §1 (shafts, meshes with transmission error, freewheel, chain with polygon
effect; nonlinear laws of `model.elements` where their design sections are present), the motor torque
`excitation.motor_torque` and the bench load:

- steady run: the viscous load T_load = −b ω8, b = `drive_unit.load_damping(T_in, ω1)` (docs/formats.md);
- ramp-up: the load machine is speed controlled. It follows the reference ω8,ref(t) = ω1,ref(t)/G, rising linearly
  from the start to the end speed over the record, with T_load = −b(t) ω8 + J_eq α_ref − k_d (ω8 − ω8,ref) −
  k_p (φ8 − φ8,ref): a viscous part b(t) = T_in G/ω8,ref(t) that absorbs the mean motor torque, the acceleration
  feed-forward of the rigid drive train (J_eq its inertia reflected to the sprocket) and a PD position/speed loop of
  bandwidth `RAMP_CONTROLLER_HZ` (critically damped). The rigid motion then follows the ramp exactly at constant T_in.

Start: the static equilibrium under the mean motor torque (`static_equilibrium`, nonlinear laws included) and rigid
rotation at the start speed. What is left to settle is the response to the excitations switched on at t = 0; it decays
with the slowest damped mode, so `settle_s="auto"` simulates 3 time constants 1/(ζω) of the slowest mode (the rigid
mode under the load included) before the record starts, and discards them.

Integration: diffrax, one jitted entry point `solve` (compiled once per model structure, parameter values are traced);
explicit adaptive Dopri8 (`FusedDopri8`: diffrax's Dopri8 tableau with the stages unrolled) with a PID controller by
default, Tsit5/Dopri5/Dopri8 selectable, implicit Kvaerno5 for stiff cases; output at the
sample rate through `SaveAt(ts=…, fn=…)` so only the requested channels are stored. Failures come back as a result code
with advice (`TransientSolution.ok`, `.message`), and `simulate` raises `SimulationError` rather than return NaNs.

Reference: the paper's §3.1 and §4.2 (dynamic-transient simulation); diffrax (Kidger, 2021).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError
from .model import elements, excitation
from .model.drive_unit import load_damping, model_matrices

RPM = 2.0 * math.pi / 60.0
RAMP_CONTROLLER_HZ = 2.0
DEFAULT_CHANNELS: tuple[tuple[str, str], ...] = (("rotor_speed", "rotor"), ("driveshaft_speed", "driveshaft"))
SOLVERS = ("auto", "dopri8", "tsit5", "dopri5", "kvaerno5")


class SimulationError(RuntimeError):
    """The solver did not finish (too many steps, step size collapse, non-finite state); the message gives advice."""


# --- context -------------------------------------------------------------------------------------------------------


class TransientContext(eqx.Module):
    """Everything the vector field needs besides the model (built by `make_context`).

    Public fields (an extended model's `internal_forces` may read them): `motor_torque` T_in [N m], `load_damping`
    b [N m s/rad], `rotor_speed0`, `rotor_speed1` [rad/s] (equal for a steady run), `duration` [s] of the record,
    static `motor_dof`, `load_dof`, and `inv_mass` ((N,) diagonal or (N, N)). The others are internal.
    """

    motor_torque: jax.Array
    load_damping: jax.Array
    rotor_speed0: jax.Array
    rotor_speed1: jax.Array
    duration: jax.Array
    t_start: jax.Array  # the record (and a ramp) starts after the settling time [s]
    inv_mass: jax.Array
    noise: jax.Array | None
    noise_dt: float = eqx.field(static=True)
    ratio: jax.Array = 1.0  # G, rotor over sprocket speed
    load_inertia: jax.Array = 0.0  # J_eq reflected to the sprocket [kg m²]
    load_angle0: jax.Array = 0.0  # φ8 at t = 0 [rad]
    ctrl_kp: jax.Array = 0.0  # [N m/rad]
    ctrl_kd: jax.Array = 0.0  # [N m s/rad]
    motor_dof: int = eqx.field(static=True, default=0)
    load_dof: int = eqx.field(static=True, default=7)
    ramp: bool = eqx.field(static=True, default=False)
    fw_slopes: jax.Array | None = None  # PCHIP knot slopes of a freewheel table, computed once per solve
    mv_means: dict | None = None  # means of the mesh-variation pulses, computed once per solve


def output_dof_index(model, name: str) -> int:
    """Index in q of the DOF `name` (static int)."""
    return int(model.output_dof_index(name))


def rigid_mode(model):
    """Speed of each DOF per unit rotor speed, shape (N,)."""
    return jnp.asarray(model.rigid_mode())


def _inv_mass(model):
    M = model_matrices(model)[0]
    if model.mass_is_diagonal():
        return 1.0 / jnp.diagonal(M)
    return jnp.linalg.inv(M)


def _reflected_inertia(model):
    """Inertia of the rigid drive train reflected to the sprocket: Σ J_i u_i² / u_8² [kg m²]."""
    M = model_matrices(model)[0]
    u = rigid_mode(model)
    i8 = output_dof_index(model, "sprocket")
    return (u @ M @ u) / u[i8] ** 2


STEPS_PER_SECOND = 400_000  # the default step budget per simulated second (settling included)
SPAN_BUCKET_BASE_S, SPAN_BUCKET_RATIO = 0.025, 4


def simulated_span_bucket(simulated_s: float) -> float:
    """The simulated time span (settling included) rounded up to the next 0.025·4^k s: 0.025, 0.1, 0.4, 1.6, 6.4,
    25.6 s, …. Two static sizes of a transient follow the span, the default step budget (`default_max_steps`) and
    the length of the noise grid (`make_context`); the automatic settling time differs with the operating point
    (0.12–2 s on RDU-1), so sizes taken from the span itself compiled one program per operating point. From the
    bucket, the records of one length share one: a 2 s record with 0.02–2 s of settling is in the 6.4 s bucket."""
    x = max(SPAN_BUCKET_BASE_S, float(simulated_s))
    k = max(0, math.ceil(math.log(x / SPAN_BUCKET_BASE_S, SPAN_BUCKET_RATIO) - 1e-12))
    return SPAN_BUCKET_BASE_S * SPAN_BUCKET_RATIO**k


def default_max_steps(simulated_s: float) -> int:
    """The default step budget of a transient of `simulated_s` seconds (settling included): `STEPS_PER_SECOND` per
    second of its `simulated_span_bucket` (10,000·4^k steps; `max_steps` is static in diffrax). The budget only
    caps a failing run: a run within it takes the same steps whatever the cap."""
    return int(round(STEPS_PER_SECOND * simulated_span_bucket(simulated_s)))


def make_context(
    model,
    motor_torque_Nm,
    rotor_speed_rpm,
    duration_s: float,
    *,
    settle_s: float = 0.0,
    seed: int | jax.Array = 0,
    noise: bool = True,
) -> TransientContext:
    """Build the `TransientContext` of a run.

    **Arguments:**
    - `motor_torque_Nm`: mean motor torque T_in [N m]; `rotor_speed_rpm`: steady speed, or `(start, end)` of a ramp.
    - `duration_s`: record length [s] (static: with `settle_s` it sets the length of the noise grid, rounded up to
      `simulated_span_bucket`); `settle_s`: settling time before the record [s]; `seed`: seed (or a `jax.random` key)
      of the motor torque noise; `noise`: include it.
    """
    ramp = isinstance(rotor_speed_rpm, (tuple, list))
    if ramp:
        w0, w1 = (jnp.asarray(v, dtype=jnp.float64) * RPM for v in rotor_speed_rpm)
    else:
        w0 = w1 = jnp.asarray(rotor_speed_rpm, dtype=jnp.float64) * RPM
    tin = jnp.asarray(motor_torque_Nm, dtype=jnp.float64)
    b = load_damping(model, tin, w0)
    dt = excitation.noise_grid_step(model)
    coeffs = None
    if noise:
        key = jax.random.PRNGKey(seed) if isinstance(seed, (int, np.integer)) else seed
        coeffs = excitation.noise_coefficients(
            model.excitation.motor_torque_noise_Nm,
            model.excitation.noise_bandwidth_hz,
            float(settle_s) + float(duration_s) + 4 * dt,
            dt,
            key,
        )
        # zeros past the span (never read) up to the span's bucket: the grid's length is static, and runs of one
        # record length whose settling times differ then share one compiled program (`simulated_span_bucket`)
        n_grid = int(math.ceil(simulated_span_bucket(float(settle_s) + float(duration_s)) / dt)) + 8
        coeffs = jnp.pad(coeffs, (0, max(0, n_grid - coeffs.shape[0])))
    i8 = output_dof_index(model, "sprocket")
    jeq = _reflected_inertia(model)
    wc = 2.0 * math.pi * RAMP_CONTROLLER_HZ
    return TransientContext(
        motor_torque=tin,
        load_damping=b,
        rotor_speed0=w0,
        rotor_speed1=w1,
        duration=jnp.asarray(duration_s, dtype=jnp.float64),
        t_start=jnp.asarray(settle_s, dtype=jnp.float64),
        inv_mass=_inv_mass(model),
        noise=coeffs,
        noise_dt=dt,
        ratio=model.gear_ratio(),
        load_inertia=jeq,
        # the ramp's position loop starts from the sprocket angle of the static equilibrium (the start state)
        load_angle0=static_equilibrium(model, tin)[i8] if ramp else jnp.zeros(()),
        ctrl_kp=jeq * wc**2,
        ctrl_kd=2.0 * jeq * wc,
        motor_dof=output_dof_index(model, "rotor"),
        load_dof=i8,
        ramp=ramp,
    )


# --- forces --------------------------------------------------------------------------------------------------------


def internal_forces(model, t, q, qd, ctx):
    """Generalised forces of all elements [N m or N], shape (N,): `M q̈ = internal_forces + external`
    (`model.internal_forces`; the 8-DOF chain is model/chain.py)."""
    return model.internal_forces(t, q, qd, ctx)


def reference_speed(t, ctx):
    """Rotor speed reference ω1,ref(t) [rad/s] and its rate [rad/s²]: constant, or the linear ramp of the record."""
    if not ctx.ramp:
        return ctx.rotor_speed0, jnp.zeros(())
    s = (t - ctx.t_start) / ctx.duration
    inside = (s > 0) & (s < 1)
    w = ctx.rotor_speed0 + (ctx.rotor_speed1 - ctx.rotor_speed0) * jnp.clip(s, 0.0, 1.0)
    a = jnp.where(inside, (ctx.rotor_speed1 - ctx.rotor_speed0) / ctx.duration, 0.0)
    return w, a


def reference_load_angle(t, ctx):
    """φ8,ref(t) = φ8(0) + ∫ ω1,ref/G dt [rad]."""
    w0, w1 = ctx.rotor_speed0, ctx.rotor_speed1
    tr = jnp.clip(t - ctx.t_start, 0.0, ctx.duration)
    before = jnp.minimum(t, ctx.t_start)
    after = jnp.maximum(t - ctx.t_start - ctx.duration, 0.0)
    integral = w0 * before + w0 * tr + 0.5 * (w1 - w0) * tr**2 / ctx.duration + w1 * after
    return ctx.load_angle0 + integral / ctx.ratio


def load_torque(t, angle, speed, ctx):
    """Bench load torque on the sprocket [N m]: −b ω8 (steady) or the speed-controlled ramp (module docstring)."""
    if not ctx.ramp:
        return -ctx.load_damping * speed
    w1ref, a1ref = reference_speed(t, ctx)
    w8ref = w1ref / ctx.ratio
    b = ctx.motor_torque * ctx.ratio / w8ref
    return (
        -b * speed
        + ctx.load_inertia * a1ref / ctx.ratio
        - ctx.ctrl_kd * (speed - w8ref)
        - ctx.ctrl_kp * (angle - reference_load_angle(t, ctx))
    )


def vector_field(t, y, args):
    """dy/dt of y = (q, q̇) for `diffrax.ODETerm`; `args = (model, ctx)`."""
    model, ctx = args
    n = y.shape[0] // 2
    q, qd = y[:n], y[n:]
    f = internal_forces(model, t, q, qd, ctx)
    im, il = ctx.motor_dof, ctx.load_dof
    f = f.at[im].add(excitation.motor_torque(model, t, q[im], ctx))
    f = f.at[il].add(load_torque(t, q[il], qd[il], ctx))
    qdd = ctx.inv_mass * f if ctx.inv_mass.ndim == 1 else ctx.inv_mass @ f
    return jnp.concatenate([qd, qdd])


# --- starting state ------------------------------------------------------------------------------------------------


def static_equilibrium(model, motor_torque_Nm):
    """Static equilibrium q0 under the mean motor torque T_in, nonlinear elements included, q0[rotor] = 0 [rad, m].

    `model.static_equilibrium`: for a `DriveUnit` each element's law is inverted on its own along the chain, from the
    torque balance (model/chain.py); the angles include the transmission error at the starting position.
    """
    return model.static_equilibrium(jnp.asarray(motor_torque_Nm, dtype=jnp.float64))


def initial_state(model, motor_torque_Nm, rotor_speed_rpm):
    """y0 = (static equilibrium, the start velocities at the (start) speed: `model.start_velocity`).

    For a `DriveUnit` the rotation is kinematically consistent with the transmission error at the start position
    (every element rate δ̇ = 0), so no element starts with a spurious damping force; the eMBD model: ω1 · rigid_mode.
    """
    w0 = rotor_speed_rpm[0] if isinstance(rotor_speed_rpm, (tuple, list)) else rotor_speed_rpm
    q0 = static_equilibrium(model, motor_torque_Nm)
    w1 = jnp.asarray(w0, dtype=jnp.float64) * RPM
    return jnp.concatenate([q0, model.start_velocity(q0, w1)])


# --- solve ---------------------------------------------------------------------------------------------------------


class TransientSolution(eqx.Module):
    """Output of `solve`: `ts` (n,) [s], `ys` (n, k) the saved state components, `result` (diffrax RESULTS),
    `num_steps`, `num_rejected`."""

    ts: jax.Array
    ys: jax.Array
    result: Any
    num_steps: jax.Array
    num_rejected: jax.Array

    @property
    def ok(self) -> bool:
        return bool(self.result == diffrax.RESULTS.successful) and bool(jnp.all(jnp.isfinite(self.ys)))

    @property
    def message(self) -> str:
        if self.ok:
            return "successful"
        if self.result == diffrax.RESULTS.max_steps_reached:
            return (
                f"the solver reached max_steps after {int(self.num_steps)} steps; increase max_steps, loosen rtol, "
                "or use the implicit solver (solver='kvaerno5') if the model is stiff"
            )
        if self.result != diffrax.RESULTS.successful:
            return (
                f"the solver failed ({diffrax.RESULTS[self.result]}); use the implicit solver (solver='kvaerno5'), "
                "a larger regularisation width of the nonlinear elements, or increase max_steps"
            )
        return (
            "the state became non-finite; check the design values, use the implicit solver (solver='kvaerno5') "
            "or tighten rtol"
        )


class FusedDopri8(diffrax.AbstractAdaptiveSolver):
    """Dormand–Prince 8(7) with its 14 stages unrolled (diffrax's tableau and 8th-order dense output).

    Mathematically diffrax's `Dopri8` (same coefficients, same FSAL stage, same error estimate and interpolation),
    but the stages are written out in Python instead of a stage loop, and zero tableau entries are skipped, so XLA
    fuses the stage combinations into the vector field's kernels. On CPU, for a small state, the stage loop's own
    overhead is comparable with the vector field; unrolled, a step costs about a third less. Used by `solver="auto"`.

    Built from `diffrax.Dopri8`'s public class attributes: its `tableau` (a `diffrax.ButcherTableau`, the
    coefficients of Prince and Dormand, 1981) and its `interpolation_cls` (the dense output of Bogacki and Shampine,
    1990, built by diffrax from the `dense_info` that `step` returns: `y0`, `y1` and the 14 stage increments `k`, as
    diffrax's Runge–Kutta solvers return it).
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.Dopri8.interpolation_cls

    def order(self, terms):
        return 8

    def init(self, terms, t0, t1, y0, args):
        return terms.vf(t0, y0, args)

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        tab = diffrax.Dopri8.tableau
        h = t1 - t0
        f0 = jax.lax.cond(made_jump, lambda: terms.vf(t0, y0, args), lambda: solver_state)
        fs = [f0]
        for i, a in enumerate(tab.a_lower):
            inc = None
            for j, aj in enumerate(a):
                if aj != 0.0:
                    term = float(aj) * fs[j]
                    inc = term if inc is None else inc + term
            fs.append(terms.vf(t0 + float(tab.c[i]) * h, y0 + h * inc, args))
        # FSAL: the last stage is f(t1, y1), with weights b_sol
        y1 = y0 + h * sum(float(b) * f for b, f in zip(tab.b_sol, fs, strict=True) if b != 0.0)
        y_error = h * sum(float(b) * f for b, f in zip(tab.b_error, fs, strict=True) if b != 0.0)
        k = h * jnp.stack(fs)
        dense_info = dict(y0=y0, y1=y1, k=k)
        return y1, y_error, dense_info, fs[-1], diffrax.RESULTS.successful


def _make_solver(name: str):
    return {
        "auto": FusedDopri8,
        "dopri8": diffrax.Dopri8,
        "tsit5": diffrax.Tsit5,
        "dopri5": diffrax.Dopri5,
        "kvaerno5": diffrax.Kvaerno5,
    }[name]()


def prepare_context(model, ctx):
    """Hoist what depends on parameters only (not on t, y) out of the right-hand side: once per solve."""
    law = model.freewheel_law
    if law is not None and law.kind == "table":
        ctx = eqx.tree_at(
            lambda c: c.fw_slopes, ctx, elements.pchip_slopes(law.twist_rad, law.torque_Nm), is_leaf=lambda x: x is None
        )
    means = model.mesh_variation_means()
    if means:
        ctx = eqx.tree_at(lambda c: c.mv_means, ctx, means, is_leaf=lambda x: x is None)
    return ctx


def _solve_impl(
    model, ctx, y0, ts, save_index, *, solver: str = "auto", rtol=1e-7, atol=1e-9, max_steps: int = 1_000_000,
    ts_checked: bool = False,
):
    """Integrate from t = 0 to ts[-1] and return the state components `save_index` at the times `ts`.

    The one solve entry point: compiled once per model structure, solver, `max_steps` and array shapes; parameter
    values, operating point, seed and tolerances are traced (no retrace).

    **Arguments:**
    - `model`: an `AbstractDriveModel` (`DriveUnit`, `ExtendedDriveUnit`); `ctx`: from `make_context`.
    - `y0`: (2N,) initial state; `ts`: (n,) output times [s], increasing, ts[0] ≥ 0.
    - `save_index`: (k,) integer indices into y to store (lean output).
    - `solver`: "auto" (= "dopri8"), "tsit5", "dopri5" or "kvaerno5" (implicit); `rtol`, `atol`: PID tolerances;
      `max_steps`: step budget; `ts_checked` (static): `ts` was checked on the host (`check_output_times`).

    **Returns:** `TransientSolution`.
    """
    ctx = prepare_context(model, ctx)
    sol = _diffeqsolve(vector_field, y0, (model, ctx), ts, save_index, solver=solver, rtol=rtol, atol=atol,
                       max_steps=max_steps, ts_checked=ts_checked)
    return TransientSolution(
        ts=sol.ts,
        ys=sol.ys,
        result=sol.result,
        num_steps=sol.stats["num_steps"],
        num_rejected=sol.stats["num_rejected_steps"],
    )


def check_output_times(ts) -> bool:
    """Check the output times of `solve` / `solve_batch` on the host: one-dimensional, not empty, finite, ts[0] ≥ 0
    and non-decreasing (the run starts at t = 0 and ends at ts[-1]); raises `ValueError` naming what is wrong.
    **Returns:** True, or False where `ts` is traced (a caller's own `jit`), whose check then stays in the program."""
    if isinstance(ts, jax.core.Tracer):
        return False
    a = np.asarray(ts)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"output times ts of shape {a.shape}; expected a non-empty one-dimensional array [s]")
    if not np.all(np.isfinite(a)):
        raise ValueError("output times ts hold a non-finite value; expected finite times [s]")
    if a[0] < 0:
        raise ValueError(f"output times ts start at {a[0]:g} s; expected ts[0] ≥ 0 (the run starts at t = 0)")
    down = np.flatnonzero(np.diff(a) < 0)
    if down.size:
        i = int(down[0])
        raise ValueError(f"output times ts decrease at index {i + 1} ({a[i]:g} s → {a[i + 1]:g} s); expected "
                         "non-decreasing times")
    return True


class ForwardModeAtCheckedTimes(diffrax.AbstractAdjoint):
    """diffrax's `ForwardMode` (a plain while loop, no checkpointing), saving at output times checked on the host.

    `diffrax.diffeqsolve` passes the times of `SaveAt(ts=...)` through two runtime checks (increasing, within
    [t0, t1]), `equinox.error_if`s: host callbacks in the program, and JAX does not write a program that holds host
    callbacks to its persistent compilation cache, so every new process compiled the transient solve anew (3–6 s
    each on RDU-1). Those checks cannot be resolved at trace time: `diffeqsolve` is jitted, so its `ts` are traced.
    This adjoint's `loop` (`diffrax.AbstractAdjoint`'s extension point) hands `ForwardMode.loop` the same `SaveAt`
    with its own copy of the times, `ts`, in place of the checked copy; that copy is then unused, and JAX removes
    it, checks included, as dead code before it lowers the program. Everything else is `ForwardMode`'s: the steps,
    the saved values and the result are bitwise those of `adjoint=diffrax.ForwardMode()`.

    **Arguments:**
    - `ts`: the output times as diffrax's loop sees them, t·d with d = 1 where t0 < t1 and −1 otherwise (as
      `diffeqsolve` scales them) [s]; already checked (`check_output_times`).
    """

    ts: jax.Array

    def loop(self, *, saveat, **kwargs):
        saveat = eqx.tree_at(lambda s: s.subs.ts, saveat, self.ts)
        return diffrax.ForwardMode().loop(saveat=saveat, **kwargs)


def _diffeqsolve(field, y0, args, ts, save_index, *, solver, rtol, atol, max_steps, norm=None, ts_checked=False):
    """The one diffrax call of `solve` and `solve_batch`: from t = 0 to ts[-1], the entries `save_index` of the state
    saved at `ts`, a PID step controller (error norm `norm`, diffrax's RMS norm by default), `ForwardMode` adjoint.
    Where `ts` was checked on the host (`ts_checked`), the loop saves at times that skip diffrax's own checks of them
    (`ForwardModeAtCheckedTimes`), so that the program has no host callback and JAX's persistent cache keeps it."""
    idx = jnp.asarray(save_index)
    saveat = diffrax.SaveAt(ts=ts, fn=lambda t, y, args: y[idx])
    # PI(D) coefficients as recommended for high-order explicit RK in diffrax's docs: fewer rejected steps than I-only
    kw = {} if norm is None else {"norm": norm}
    controller = diffrax.PIDController(rtol=rtol, atol=atol, pcoeff=0.3, icoeff=0.4, **kw)
    t0, t1 = 0.0, ts[-1]
    # a forward simulation: a plain while loop (no checkpointing for reverse mode); jvp/jacfwd still work
    if ts_checked:
        adjoint = ForwardModeAtCheckedTimes(ts=ts * jnp.where(t0 < t1, 1, -1))
    else:
        adjoint = diffrax.ForwardMode()
    return diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        _make_solver(solver),
        t0=t0,
        t1=t1,
        dt0=None,
        y0=y0,
        args=args,
        saveat=saveat,
        stepsize_controller=controller,
        max_steps=max_steps,
        throw=False,
        adjoint=adjoint,
    )


# counts its traces (`eqx.debug.get_num_traces(_solve_traced)`), so tests can assert "compiled once"
_solve_traced = eqx.debug.assert_max_traces(_solve_impl, max_traces=None)
_solve_jit = eqx.filter_jit(_solve_traced)


def solve(model, ctx, y0, ts, save_index, **kwargs):
    """The jitted transient solve (`_solve_impl`: arguments and result), `ts` checked on the host first
    (`check_output_times`); the compiled program has no host callback and is kept by JAX's persistent cache."""
    return _solve_jit(model, ctx, y0, ts, save_index, ts_checked=check_output_times(ts), **kwargs)


def _max_member_rms_norm(x):
    """Error norm of a batch (2N, B): the worst member's RMS norm, so every member is controlled as in its own solve."""
    return jnp.max(jnp.sqrt(jnp.mean(x**2, axis=0)))


def _batched_vector_field(t, Y, args):
    model, bctx = args
    return jax.vmap(lambda y, c: vector_field(t, y, (model, c)), in_axes=(1, 0), out_axes=1)(Y, bctx)


def _solve_batch_impl(model, bctx, Y0, ts, save_index, *, solver="auto", rtol=1e-7, atol=1e-9, max_steps=1_000_000,
                      ts_checked: bool = False):
    """Integrate B runs of one model at once (operating points, seeds; `bctx`, `Y0` stacked along axis 0).

    The vector field is `vmap`ped over the batch and the B states form one system with a shared adaptive step; the error
    norm is the worst member's RMS norm, so each member is integrated at least as accurately as in its own `solve`. One
    while loop drives all members, which is much cheaper on CPU than a `vmap` of B adaptive solves (each of which would
    run its own control flow in lock-step). Same arguments as `solve`; `ys` of the result has shape (B, n, k).

    Inside, the state is laid out (2N, B), members on the fast axis: every scalar of the vector field (an angle, a
    mesh force) is then one contiguous (B,) vector, which XLA vectorises; with (B, 2N) each is a strided column
    (measured: a step of 16 members costs about a third less).
    """
    bctx = jax.vmap(lambda c: prepare_context(model, c))(bctx)
    sol = _diffeqsolve(_batched_vector_field, Y0.T, (model, bctx), ts, save_index, solver=solver, rtol=rtol,
                       atol=atol, max_steps=max_steps, norm=_max_member_rms_norm, ts_checked=ts_checked)
    return TransientSolution(
        ts=sol.ts,
        ys=jnp.transpose(sol.ys, (2, 0, 1)),  # (n, k, B) -> (B, n, k)
        result=sol.result,
        num_steps=sol.stats["num_steps"],
        num_rejected=sol.stats["num_rejected_steps"],
    )


_solve_batch_jit = eqx.filter_jit(_solve_batch_impl)


def solve_batch(model, bctx, Y0, ts, save_index, **kwargs):
    """The jitted batched solve (`_solve_batch_impl`: arguments and result), `ts` checked on the host first
    (`check_output_times`), as `solve`."""
    return _solve_batch_jit(model, bctx, Y0, ts, save_index, ts_checked=check_output_times(ts), **kwargs)


def stack_contexts(contexts):
    """Stack `TransientContext`s of one model structure (same record length) along a new batch axis."""
    return jax.tree.map(lambda *x: jnp.stack(x), *contexts)


# --- the user-facing runs --------------------------------------------------------------------------------------------


def auto_settle_time(model, motor_torque_Nm, rotor_speed_rpm) -> float:
    """3 time constants 1/(ζω) of the slowest-decaying mode under the bench load (rigid mode J_eq/b included) [s]."""
    from .modal import damped_modes

    w0 = rotor_speed_rpm[0] if isinstance(rotor_speed_rpm, (tuple, list)) else rotor_speed_rpm
    b = float(load_damping(model, float(motor_torque_Nm), float(w0) * RPM))
    taus = [float(_reflected_inertia(model)) / b] if b > 0 else [0.0]
    try:
        f, z = damped_modes(model, b)
        for fi, zi in zip(np.asarray(f), np.asarray(z), strict=True):
            if zi > 0 and fi > 0:
                taus.append(1.0 / (zi * 2 * math.pi * fi))
    except Exception:  # pragma: no cover - modal analysis of an exotic model
        pass
    return float(min(max(3.0 * max(taus), 0.02), 2.0))


def _check_op(motor_torque_Nm, rotor_speed_rpm, duration_s, sample_rate_hz):
    if not (isinstance(motor_torque_Nm, (int, float)) and math.isfinite(motor_torque_Nm) and motor_torque_Nm > 0):
        raise InputError(
            f"motor torque {motor_torque_Nm!r} N m; expected a positive finite torque "
            "(the bench load holds the operating point)."
        )
    speeds = rotor_speed_rpm if isinstance(rotor_speed_rpm, (tuple, list)) else (rotor_speed_rpm,)
    for s in speeds:
        if not (isinstance(s, (int, float)) and math.isfinite(s) and s > 0):
            raise InputError(f"rotor speed {rotor_speed_rpm!r} rpm; expected positive finite speed(s).")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"duration {duration_s!r} s; expected a positive finite record length.")
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise InputError(f"sample rate {sample_rate_hz!r} Hz; expected a positive finite rate.")
    if duration_s * sample_rate_hz < 16:
        raise InputError(
            f"duration {duration_s!r} s at {sample_rate_hz!r} Hz gives {int(duration_s * sample_rate_hz)} samples; "
            "expected at least 16."
        )


def _parse_channels(model, channels):
    out = []
    for ch in channels:
        name, dof = ch[0], ch[1]
        quantity = ch[2] if len(ch) > 2 else "angular_velocity"
        if quantity not in ("angular_velocity", "angle"):
            raise ValueError(f"channel {name!r}: quantity {quantity!r}; expected 'angular_velocity' or 'angle'")
        out.append((name, dof, quantity, output_dof_index(model, dof)))
    return out


def simulate(
    model,
    motor_torque_Nm: float,
    rotor_speed_rpm: float | tuple[float, float],
    duration_s: float,
    *,
    sample_rate_hz: float = 20480.0,
    seed: int = 0,
    channels: Sequence[tuple] = DEFAULT_CHANNELS,
    solver: str = "auto",
    rtol: float = 1e-7,
    atol: float | None = None,
    max_steps: int | None = None,
    settle_s: float | str = "auto",
    noise: bool = True,
    name: str = "simulated",
    unit_under_test: str | None = None,
):
    """Transient run at an operating point, returned as a `measurement.Measurement`.

    **Arguments:**
    - `model`: the design model; `motor_torque_Nm`: mean motor torque [N m] (> 0);
    - `rotor_speed_rpm`: steady rotor speed [rpm], or `(start, end)` of a linear ramp-up over the record;
    - `duration_s`: record length [s]; `sample_rate_hz`: output rate [Hz]; `seed`: motor-noise seed;
    - `channels`: `(name, dof)` or `(name, dof, quantity)` with quantity `angular_velocity` (default) or `angle`;
    - `solver`, `rtol`, `atol` (default rtol·1e-2 rad/s-scaled), `max_steps` (default `default_max_steps`: 400 per ms
      of simulated time, rounded up to 10,000·4^k);
    - `settle_s`: settling time simulated before the record and discarded [s], `"auto"` (`auto_settle_time`) or 0;
    - `noise`: include the broadband motor torque noise.

    **Returns:** a `Measurement` with `data` (n, channels) [rad/s or rad], `provenance` holding seed, solver, steps.

    **Raises:** `InputError` for a bad operating point; `SimulationError` (with advice) if the solver fails.

    Long by nature: sixteen options, then check → context → solve → package as a `Measurement`, in that order.
    """
    from .measurement import Channel, Measurement

    ramp = isinstance(rotor_speed_rpm, (tuple, list))
    if ramp:
        rotor_speed_rpm = (float(rotor_speed_rpm[0]), float(rotor_speed_rpm[1]))
    _check_op(motor_torque_Nm, rotor_speed_rpm, float(duration_s), float(sample_rate_hz))
    if solver not in SOLVERS:
        raise InputError(f"solver {solver!r}; expected one of {', '.join(SOLVERS)}.")
    chans = _parse_channels(model, channels)
    settle = auto_settle_time(model, motor_torque_Nm, rotor_speed_rpm) if settle_s == "auto" else float(settle_s)
    fs = float(sample_rate_hz)
    n = int(round(float(duration_s) * fs))
    n_dof = len(rigid_mode(model))
    ts = settle + jnp.arange(n, dtype=jnp.float64) / fs
    ctx = make_context(model, motor_torque_Nm, rotor_speed_rpm, n / fs, settle_s=settle, seed=seed, noise=noise)
    y0 = initial_state(model, motor_torque_Nm, rotor_speed_rpm)
    save = tuple(i + (n_dof if qty == "angular_velocity" else 0) for _, _, qty, i in chans)
    if atol is None:
        atol = rtol * 1e-2
    if max_steps is None:
        max_steps = default_max_steps(settle + n / fs)
    sol = solve(
        model,
        ctx,
        y0,
        ts,
        save,
        solver=solver,
        rtol=jnp.asarray(rtol, dtype=jnp.float64),
        atol=jnp.asarray(atol, dtype=jnp.float64),
        max_steps=max_steps,
    )
    if not sol.ok:
        raise SimulationError(f"transient at {motor_torque_Nm} N m, {rotor_speed_rpm} rpm: {sol.message}.")
    data = np.asarray(sol.ys, dtype=np.float64)
    unit = {"angular_velocity": "rad/s", "angle": "rad"}
    out_channels = tuple(
        Channel(name=nm, dof=dof, quantity=qty, unit=unit[qty], sensor=f"simulated ({qty} of {dof})")
        for nm, dof, qty, _ in chans
    )
    return Measurement(
        name=name,
        unit_under_test=unit_under_test or f"{model.name} (simulated)",
        arrangement="test_bench",
        run="ramp" if ramp else "steady",
        motor_torque_Nm=float(motor_torque_Nm),
        rotor_speed_rpm=rotor_speed_rpm if ramp else float(rotor_speed_rpm),
        sample_rate_hz=fs,
        channels=out_channels,
        data=data,
        notes=f"torsion-jax transient simulation, seed {seed}, settling {settle:.3f} s discarded",
        provenance=dict(
            simulator="torsion-jax",
            seed=int(seed),
            solver=solver,
            rtol=float(rtol),
            atol=float(atol),
            settle_s=settle,
            num_steps=int(sol.num_steps),
            num_rejected=int(sol.num_rejected),
        ),
    )


def simulate_like(model, meas, *, seed: int = 0, duration_s: float | None = None, **kwargs):
    """A simulated run at the operating point, channels and sample rate of the measurement `meas`."""
    rpm = tuple(meas.rotor_speed_rpm) if meas.run == "ramp" else float(meas.rotor_speed_rpm)
    chans = tuple((c.name, c.dof, c.quantity) for c in meas.channels)
    return simulate(
        model,
        float(meas.motor_torque_Nm),
        rpm,
        float(meas.duration_s if duration_s is None else duration_s),
        sample_rate_hz=float(meas.sample_rate_hz),
        seed=seed,
        channels=chans,
        name=f"{meas.name}_simulated",
        **kwargs,
    )


