"""Labelled results: frequency response functions, mode shapes and sensitivities with their DOF and parameter names.

The array functions of `modal` and `freqresp` return bare arrays in a documented order (DOFs, elastic modes,
parameters); these wrap them so that each number carries its label.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from .errors import InputError

QUANTITIES = ("angular_velocity", "angle")


@dataclass(frozen=True)
class FRF:
    """A frequency response function of the linear(ised) model.

    **Fields:**
    - `frequency_hz`: the frequencies [Hz], shape (n,).
    - `outputs`: the output DOF names, in column order.
    - `input`: the DOF the torque acts on.
    - `quantity`: `angular_velocity` (H in rad/s per N m) or `angle` (rad per N m).
    - `H`: complex response, shape (n, len(outputs)).
    """

    frequency_hz: np.ndarray
    outputs: tuple[str, ...]
    input: str
    quantity: str
    H: np.ndarray

    def __getitem__(self, dof: str) -> np.ndarray:
        """The response at output `dof`, shape (n,)."""
        if dof not in self.outputs:
            raise KeyError(f"FRF has no output {dof!r}; expected one of: {', '.join(self.outputs)}")
        return self.H[:, self.outputs.index(dof)]

    def magnitude_db(self) -> np.ndarray:
        """20 log10 |H| [dB re 1 (rad/s)/(N m) or rad/(N m)], shape (n, len(outputs))."""
        return 20.0 * np.log10(np.maximum(np.abs(self.H), 1e-300))


def frf(
    model,
    frequency_hz: Sequence[float] | np.ndarray,
    *,
    input: str = "rotor",
    outputs: Sequence[str] | None = None,
    quantity: str = "angular_velocity",
    motor_torque_Nm: float = 0.0,
    rotor_speed_rpm: float | None = None,
) -> FRF:
    """The FRF H(ω) = s (C − ω² M + iω D)⁻¹ e_input of `model` from a torque at `input` to `outputs`.

    **Arguments:**
    - `model`: a `DriveUnit` (or an extended model).
    - `frequency_hz`: frequencies [Hz], shape (n,); 0 is allowed only when the model has no rigid-body mode.
    - `input`: the DOF the torque acts on (default the rotor: the motor torque).
    - `outputs`: output DOF names (default all of the model's DOFs).
    - `quantity`: `angular_velocity` (s = iω) or `angle` (s = 1).
    - `motor_torque_Nm`, `rotor_speed_rpm`: the operating point; nonlinear sections are linearised at the static
      load of the torque, and with a speed the bench load damping b of that point acts on the sprocket
      (`freqresp.linearized`). Without a speed the drive is free (a rigid-body mode: |H| grows as ω → 0).

    **Returns:** an `FRF` with labelled outputs.
    """
    from .freqresp import linearized
    from .model.drive_unit import dof_names

    dofs = tuple(dof_names(model))
    if input not in dofs:
        raise InputError(f"frf: input {input!r}; expected one of the model's DOFs: {', '.join(dofs)}.")
    outs = dofs if outputs is None else tuple(outputs)
    for o in outs:
        if o not in dofs:
            raise InputError(f"frf: output {o!r}; expected one of the model's DOFs: {', '.join(dofs)}.")
    if quantity not in QUANTITIES:
        raise InputError(f"frf: quantity {quantity!r}; expected one of: {', '.join(QUANTITIES)}.")
    f = np.atleast_1d(np.asarray(frequency_hz, dtype=np.float64))
    if f.ndim != 1 or not np.all(np.isfinite(f)) or np.any(f < 0):
        raise InputError("frf: frequency_hz must be a 1-D array of finite, non-negative frequencies [Hz].")
    M, C, D = linearized(model, motor_torque_Nm, rotor_speed_rpm)
    w = jnp.asarray(2.0 * np.pi * f)
    A = (C[None] - (w**2)[:, None, None] * M[None]).astype(jnp.complex128) + 1j * w[:, None, None] * D[None]
    rhs = jnp.zeros((f.size, len(dofs)), dtype=jnp.complex128).at[:, dofs.index(input)].set(1.0)
    X = np.asarray(jnp.linalg.solve(A, rhs[..., None])[..., 0])
    if quantity == "angular_velocity":
        X = X * (1j * np.asarray(w))[:, None]
    cols = [dofs.index(o) for o in outs]
    return FRF(frequency_hz=f, outputs=outs, input=input, quantity=quantity, H=X[:, cols])


def mode_shapes(model, *, normalise: str = "max") -> list[dict[str, float]]:
    """The elastic mode shapes of `model`, ascending, each as `{dof: amplitude}`.

    **Arguments:**
    - `normalise`: `"max"` (largest |amplitude| 1, positive: dimensionless) or `"mass"` (vᵀ M v = 1
      [1/√(kg m²)] for torsional DOFs).
    """
    from .modal import modes
    from .model.drive_unit import dof_names

    if normalise not in ("max", "mass"):
        raise InputError(f"mode_shapes: normalise {normalise!r}; expected 'max' or 'mass'.")
    V = np.asarray(modes(model).shapes)
    if normalise == "max":
        idx = np.argmax(np.abs(V), axis=0)
        V = V / V[idx, np.arange(V.shape[1])][None, :]
    dofs = dof_names(model)
    return [{d: float(V[k, i]) for k, d in enumerate(dofs)} for i in range(V.shape[1])]


def sensitivities(model, names: Sequence[str] | None = None, *, method: str = "closed_form") -> dict[str, np.ndarray]:
    """Normalised eigenfrequency sensitivities ∂ln f_i / ∂ln p, labelled: `{parameter name: array over modes}`.

    **Arguments:**
    - `names`: parameter names `section.key` (default every inertia and stiffness).
    - `method`: `"closed_form"` (Eq. 9, `modal.sensitivity_closed_form`) or `"autodiff"` (`sensitivity_autodiff`).

    **Returns:** a dict in the order of `names`; each value has one entry per elastic mode, ascending.
    """
    from .modal import sensitivity_autodiff, sensitivity_closed_form
    from .model.drive_unit import param_names

    names = list(param_names(model, ("inertia", "stiffness")) if names is None else names)
    from .model.drive_unit import get_param

    for n in names:
        try:
            get_param(model, n)
        except ValueError:
            from .model.drive_unit import unknown_param

            raise unknown_param(model, n) from None
    if method == "closed_form":
        S = sensitivity_closed_form(model, names)
    elif method == "autodiff":
        S = sensitivity_autodiff(model, names)
    else:
        raise InputError(f"sensitivities: method {method!r}; expected 'closed_form' or 'autodiff'.")
    S = np.asarray(S)
    return {n: S[:, k] for k, n in enumerate(names)}
