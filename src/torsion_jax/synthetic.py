"""Hidden-effect campaigns: synthetic bench measurements with a known cause, to test a diagnosis on any unit.

`make_campaign` takes a design (yours, or a bundled one), optionally perturbs every parameter by a seeded factor so
that the unit under test is not the one a method was developed on, adds exactly the hidden effects you name with a
size drawn (seeded) from the documented realistic range below, simulates steady runs with the project's own
transient simulator (`simulate.simulate`, diffrax, nonlinear element laws of `model.elements`) and writes

- `design.toml`: the (perturbed) design **without** the hidden effects — what the diagnosis is given;
- one `drive-unit-measurement/1` sidecar + data file per run;
- `truth.txt` (JSON): the hidden effects and their drawn sizes (the diagnosis never reads it; not named `*.json`, so
  that `torsion-jax diagnose FOLDER` does not take it for a sidecar).

Realistic ranges (docs/physics.md §2–3, drawn log-uniformly unless stated):

| cause | location | size |
| --- | --- | --- |
| `parameter_error` | a stiffness `stiffness.<element>` | factor 1.3–1.7, up or down (sign drawn) |
| `motor_torque_ripple` | `motor` | amplitude 0.4–1.2 % of the rated torque at each of the orders 6p and lcm(slots, 2p)·2 |
| `gear_backlash` | `mesh1` / `mesh2` | half clearance 10–40 µm |
| `mesh_stiffness_variation` | `mesh1` / `mesh2` | rectangle depth 0.10–0.30 (uniform), contact ratio 1.4–1.8 (uniform) |
| `freewheel_nonlinear_stiffness` | `freewheel` | exponential law, stiffness at the rated freewheel torque ×1.8–3 |
| `bearing_compliance` | `mesh1` / `mesh2` | lateral bearing stiffness 1e7–1e8 N/m (needs the eMBD extension) |

**Forms that differ from the diagnosis's candidates.** A hidden effect made with the very law of the candidate that
must find it tests consistency, not diagnosis. Two causes can be made in another form (`FORMS`; an effect given as
`(cause, location, form)`):

| cause | form | law in the data | the diagnosis's candidate |
| --- | --- | --- | --- |
| `mesh_stiffness_variation` | `rectangle` (default) | tanh-edged rectangle | the same rectangle, 3 harmonics |
| | `trapezoid` | linear ramps of 5–15 % of a mesh cycle (uniform) on each edge, 12 Fourier harmonics | as above |
| `freewheel_nonlinear_stiffness` | `exponential` (default) | T = T_ref (e^{k₀θ/T_ref} − 1) | tangent law k(T) = k₀ (1 + \|T\|/T_ref) |
| | `cubic` | T = k₀ θ (1 + (θ/θ_ref)²) | as above |
| | `two_stage` | two springs in stages: k₀ up to a knee at `TWO_STAGE_KNEE` × the rated freewheel torque, the stiffer stage above (a torque–twist table, PCHIP between its points) | as above |

The size of either form is drawn from the same range as the default (depth and contact ratio; the tangent stiffness
at the rated freewheel torque).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import equinox as eqx
import numpy as np

from .design import load_design
from .errors import InputError
from .model.drive_unit import DOFS, ELEMENTS, RADII, static_element_loads
from .outputs import to_json, write_text_atomic

TRUTH_FILE = "truth.txt"
RUNS = (("rated", 4.0), ("part_load", 1.0), ("light_load", 0.03))
CAUSES = (
    "parameter_error", "motor_torque_ripple", "gear_backlash", "mesh_stiffness_variation",
    "freewheel_nonlinear_stiffness", "bearing_compliance",
)
RANGES = {
    "parameter_error": (1.3, 1.7),
    "motor_torque_ripple": (0.004, 0.012),
    "gear_backlash": (10e-6, 40e-6),
    "mesh_stiffness_variation": ((0.10, 0.30), (1.4, 1.8)),
    "freewheel_nonlinear_stiffness": (1.8, 3.0),
    "bearing_compliance": (1e7, 1e8),
}


FORMS = {
    "mesh_stiffness_variation": ("rectangle", "trapezoid"),
    "freewheel_nonlinear_stiffness": ("exponential", "cubic", "two_stage"),
}
# the `two_stage` freewheel's knee, as a fraction of the rated run's freewheel torque: the part-load run (1 of 4 N m)
# lies below it, the rated run above (a pawl-spring pack whose second stage engages between them)
TWO_STAGE_KNEE = 0.5
TRAPEZOID_RAMP = (0.05, 0.15)  # ramp length of the trapezoid form [mesh cycles], each edge
TRAPEZOID_HARMONICS = 12


def trapezoid_fourier(depth: float, contact_ratio: float, ramp: float, n_harm: int = TRAPEZOID_HARMONICS):
    """Fourier coefficients (a_h, b_h), h = 1 … n_harm, of v(θ) = depth · (w(θ) − w̄): w = 1 on the double-contact
    fraction ε_α − 1 of the mesh cycle (from θ = 0, its edges centred there as the rectangle's) with linear ramps of
    `ramp` cycles, 0 elsewhere; by an FFT of 4096 samples of one cycle (within 1e-6 of the closed form, tested)."""
    n = 4096
    u = np.arange(n) / n
    duty = contact_ratio - 1.0
    # the phase in cycles, wrapped onto one period centred on the double-contact interval's centre
    uc = np.mod(u - 0.5 * duty + 0.5, 1.0) - 0.5 + 0.5 * duty
    w = np.clip(np.minimum((uc + 0.5 * ramp) / ramp, (duty - uc + 0.5 * ramp) / ramp), 0.0, 1.0)
    c = np.fft.rfft(depth * (w - w.mean())) / n
    h = np.arange(1, n_harm + 1)
    return 2.0 * c[h].real, -2.0 * c[h].imag


def _loguniform(rng, lo, hi):
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def perturbed_design(model, seed: int, spread: float = 0.15):
    """Every inertia, stiffness and damping of `model` scaled by a seeded log-uniform factor in [1/(1+s), 1+s]
    (radii, teeth and excitations kept: the topology and the known excitations of the unit)."""
    from .model.drive_unit import set_params

    rng = np.random.default_rng(seed)
    vals = {}
    for sec, keys in (("inertia", DOFS), ("stiffness", ELEMENTS), ("damping", ELEMENTS)):
        for k in keys:
            v = float(getattr(getattr(model, sec), k))
            vals[f"{sec}.{k}"] = v * _loguniform(rng, 1 / (1 + spread), 1 + spread)
    out = set_params(model, vals)
    return out


def add_effect(model, cause: str, location: str, rng, *, rated_torque: float = 4.0, form: str | None = None):
    """`model` with one hidden effect of the given cause at `location`, its size drawn from `RANGES` with `rng`, in
    the law `form` (`FORMS`; None: the default form).

    **Returns:** `(model, parameters)`: the drawn sizes (and the form where it is not the default).
    """
    if form is not None and form not in FORMS.get(cause, ()):
        allowed = ", ".join(FORMS.get(cause, ())) or "none (this cause has one form)"
        raise InputError(f"hidden effect {cause!r}: form {form!r}; expected one of {allowed}.")
    from .model import elements as el
    from .model.drive_unit import set_params

    none_leaf = lambda x: x is None
    if cause == "parameter_error":
        lo, hi = RANGES[cause]
        f = _loguniform(rng, lo, hi)
        if rng.uniform() < 0.5:
            f = 1.0 / f
        v = float(getattr(getattr(model, location.split(".")[0]), location.split(".")[1]))
        return set_params(model, {location: v * f}), dict(ratio=f)
    if cause == "motor_torque_ripple":

        p, s = model.motor.pole_pairs, model.motor.slots
        orders = [float(6 * p), float(2 * math.lcm(s, 2 * p))]
        if orders[1] == orders[0]:
            orders[1] = float(12 * p)
        lo, hi = RANGES[cause]
        amps = [_loguniform(rng, lo, hi) * rated_torque for _ in orders]
        phases = [float(rng.uniform(0, 2 * math.pi)) for _ in orders]
        tr = el.TorqueRipple(orders=orders, amplitude_Nm=amps, phase_rad=phases)
        return eqx.tree_at(lambda m: m.torque_ripple, model, tr, is_leaf=none_leaf), dict(orders=orders, amplitude_Nm=amps)
    if cause == "gear_backlash":
        b = _loguniform(rng, *RANGES[cause])
        bl = el.Backlash(**{location: b})
        return eqx.tree_at(lambda m: m.backlash, model, bl, is_leaf=none_leaf), dict(half_clearance_m=b)
    if cause == "mesh_stiffness_variation":
        (d0, d1), (e0, e1) = RANGES[cause]
        depth = float(rng.uniform(d0, d1))
        eps = float(rng.uniform(e0, e1))
        if form == "trapezoid":
            ramp = float(rng.uniform(*TRAPEZOID_RAMP))
            a, b = trapezoid_fourier(depth, eps, ramp)
            mv = el.MeshVariation(**{f"{location}_fourier_cos": a, f"{location}_fourier_sin": b})
            return eqx.tree_at(lambda m: m.mesh_variation, model, mv, is_leaf=none_leaf), dict(
                form="trapezoid", depth=depth, contact_ratio=eps, ramp_cycles=ramp)
        mv = el.MeshVariation(**{f"{location}_depth": depth, f"{location}_contact_ratio": eps})
        return eqx.tree_at(lambda m: m.mesh_variation, model, mv, is_leaf=none_leaf), dict(depth=depth, contact_ratio=eps)
    if cause == "freewheel_nonlinear_stiffness":
        factor = _loguniform(rng, *RANGES[cause])
        t_fw = float(static_element_loads(model, rated_torque)[ELEMENTS.index("freewheel")])
        k0 = float(model.stiffness.freewheel)
        if form == "cubic":
            # T = k0 θ (1 + (θ/θ_ref)²): tangent k0 (1 + 3 (θ/θ_ref)²) = factor · k0 at the rated torque's twist
            theta = t_fw / (k0 * (1.0 + (factor - 1.0) / 3.0))
            theta_ref = theta * math.sqrt(3.0 / (factor - 1.0))
            law = el.FreewheelLaw(kind="power", k0=k0, theta_ref_rad=theta_ref, exponent=2.0,
                                  smoothing_rad=0.01 * theta_ref)
            return eqx.tree_at(lambda m: m.freewheel_law, model, law, is_leaf=none_leaf), dict(
                law="cubic", theta_ref_rad=theta_ref, stiffening_at_rated=factor)
        if form == "two_stage":
            # T = k0 θ up to the knee θ_k, then k0 θ_k + factor·k0 (θ − θ_k): the tangent at the rated torque is
            # factor · k0 (the same size as the other forms); a table of the two lines, PCHIP between its points
            theta_k = TWO_STAGE_KNEE * t_fw / k0
            twist = theta_k * np.array([0.0, 0.5, 0.9, 1.1, 1.5, 3.0, 10.0])
            torque = np.where(twist <= theta_k, k0 * twist, k0 * theta_k + factor * k0 * (twist - theta_k))
            law = el.FreewheelLaw(kind="table", twist_rad=twist, torque_Nm=torque, smoothing_rad=0.01 * theta_k)
            return eqx.tree_at(lambda m: m.freewheel_law, model, law, is_leaf=none_leaf), dict(
                law="two_stage", knee_torque_Nm=TWO_STAGE_KNEE * t_fw, stiffening_at_rated=factor)
        t_ref = t_fw / (factor - 1.0)
        law = el.FreewheelLaw(kind="exponential", k0=float(model.stiffness.freewheel), torque_ref_Nm=t_ref,
                              smoothing_rad=0.01 * t_ref / float(model.stiffness.freewheel))
        return eqx.tree_at(lambda m: m.freewheel_law, model, law, is_leaf=none_leaf), dict(
            law="exponential", torque_ref_Nm=t_ref, stiffening_at_rated=factor)
    if cause == "bearing_compliance":
        kb = _loguniform(rng, *RANGES[cause])
        return _with_bearings(model, location, kb), dict(bearing_stiffness_N_per_m=kb)
    raise InputError(f"hidden effect cause {cause!r}; expected one of {', '.join(CAUSES)}.")


def _with_bearings(model, location: str, kb: float):
    """The eMBD extended model with compliant bearings of the stage `location` (all others rigid)."""
    from .model import embd

    return embd.bearing_compliance_model(model, location, kb, directions=1)


def design_toml(model, name: str | None = None) -> str:
    """The docs/formats.md §1 TOML text of a `DriveUnit`'s design data (without extension sections)."""
    def f(x):
        return repr(float(x))

    ex = model.excitation
    lines = ["[meta]", f'name = "{name or model.name}"', f'description = "{"synthetic unit" if name else model.description}"',
             'units = "SI"', "", "[inertia]"]
    lines += [f"{k} = {f(getattr(model.inertia, k))}" for k in DOFS]
    lines += ["", "[radius]"] + [f"{k} = {f(getattr(model.radius, k))}" for k in RADII]
    lines += ["", "[teeth]"] + [f"{k} = {int(getattr(model.teeth, k))}" for k in RADII]
    lines += ["", "[stiffness]"] + [f"{k} = {f(getattr(model.stiffness, k))}" for k in ELEMENTS]
    lines += ["", "[damping]"] + [f"{k} = {f(getattr(model.damping, k))}" for k in ELEMENTS]
    lines += ["", "[motor]", f"pole_pairs = {model.motor.pole_pairs}", f"slots = {model.motor.slots}"]
    lines += ["", "[excitation]", f"motor_torque_noise_Nm = {f(ex.motor_torque_noise_Nm)}",
              f"noise_bandwidth_hz = {f(ex.noise_bandwidth_hz)}", f"rotor_order1_torque_rel = {f(ex.rotor_order1_torque_rel)}",
              "transmission_error_mesh1_m = [" + ", ".join(f(x) for x in np.atleast_1d(ex.transmission_error_mesh1_m)) + "]",
              "transmission_error_mesh2_m = [" + ", ".join(f(x) for x in np.atleast_1d(ex.transmission_error_mesh2_m)) + "]",
              f"chain_polygon_m = {f(ex.chain_polygon_m)}"]
    lines += ["", "[test_bench]", 'load = "viscous"', f"freewheel_locked = {'true' if model.test_bench.freewheel_locked else 'false'}", ""]
    return "\n".join(lines)


@dataclass(frozen=True)
class Bench:
    """A test bench and its measurement chain, as the synthetic campaigns record them.

    **Fields:**
    - `name`; `sample_rate_hz`; `rotor_speed_rpm`; `runs` ((name, motor torque [N m]) pairs); `duration_s`.
    - `sensor`: `vibrometer` (the speed itself, plus a white floor `sensor_floor` [(rad/s)²/Hz]) or `encoder` (the
      angle sampled at f_s with edge-timing jitter `timer_jitter_s` — an angle error ω·δt, δt Gaussian — and
      quantised to `counts_per_rev` counts per revolution, the speed taken as the difference of successive angles
      times f_s; `sensor_floor` then adds white electronic noise to that speed, 0: none).
    - `anti_alias`: the recorder's low-pass (order, corner [Hz]), a causal Butterworth filter on the recorded
      signal (`scipy.signal.sosfilt`), or None.
    - `channels`: the channel names for the rotor and the drive shaft.
    - `declare`: write the sensor and the filter into the sidecars (`sensor_model`, `anti_alias_filter`), else leave
      them for the diagnosis to find.
    """

    name: str = "reference"
    sample_rate_hz: float = 20480.0
    rotor_speed_rpm: float = 1680.0
    runs: tuple = RUNS
    duration_s: float = 2.0
    sensor: str = "vibrometer"
    sensor_floor: float = 3.5e-11
    timer_jitter_s: float = 0.0
    counts_per_rev: float = 0.0
    anti_alias: tuple | None = None
    channels: tuple = ("rotor_speed", "driveshaft_speed")
    declare: bool = False


# The benches of the accuracy benchmark (`studies/bench_diagnose_accuracy.py --benches`): the reference bench
# (vibrometers, 20,480 Hz, 1,680 rpm, 4 / 1 / 0.03 N m, the defaults of `make_campaign`), an encoder bench (speeds
# by edge timing at 25,600 Hz: a floor rising 40 dB per decade, 0.56 ns timer jitter — 1.2e-7 rad on the rotor at
# 2,100 rpm — and 2^26 counts per revolution, three other loads at another speed, other channel names) and a
# vibrometer bench at 10,240 Hz through an 8th-order anti-alias low-pass at 4 kHz, 2.5 / 0.5 / 0.05 N m at 1,400 rpm,
# 3 s records, whose sidecars declare the sensor and the filter (an undeclared low-pass is not in the chain's family:
# `measurement_chain`). The encoder bench declares nothing: its floor's form is for the diagnosis to find. A
# clearance shows only where the teeth lose contact: at the encoder bench's loads (≥ 0.3 N m) and at the low-pass
# bench's first two a hidden backlash changes no spectrum by more than 0.02 dB (measured, seed 1), so the low-pass
# bench has a light-load run (0.05 N m: up to 7–8 dB on the output channel, seeds 1 and 2).
BENCHES = {
    "reference": Bench(),
    "encoder": Bench(name="encoder", sample_rate_hz=25600.0, rotor_speed_rpm=2100.0,
                     runs=(("high_load", 3.0), ("mid_load", 1.5), ("low_load", 0.3)), sensor="encoder",
                     sensor_floor=0.0, timer_jitter_s=5.6e-10, counts_per_rev=2.0**26,
                     channels=("motor_encoder", "output_encoder")),
    "lowpass": Bench(name="lowpass", sample_rate_hz=10240.0, rotor_speed_rpm=1400.0,
                     runs=(("load_a", 2.5), ("load_b", 0.5), ("idle", 0.05)), duration_s=3.0, sensor="vibrometer",
                     sensor_floor=5e-11, anti_alias=(8, 4000.0), channels=("motor_speed", "output_speed"),
                     declare=True),
}


def record_through(bench: Bench, truth_model, torque: float, *, seed: int, name: str, unit_under_test: str,
                   noise_seed: int):
    """One steady run of `truth_model` as `bench` records it (see `Bench`): the transient simulation
    (`simulate.simulate`) at the bench's rate, then its sensors and recorder."""
    import dataclasses

    import scipy.signal

    from .measurement import Channel
    from .model.orders import dof_speed_ratios
    from .simulate import simulate

    fs = float(bench.sample_rate_hz)
    rng = np.random.default_rng(noise_seed)
    dofs = ("rotor", "driveshaft")
    if bench.sensor == "encoder":
        # the angle at n + 1 sample instants, so that the differenced speed has n samples
        chans = tuple((f"{d}_angle", d, "angle") for d in dofs)
        meas = simulate(truth_model, float(torque), float(bench.rotor_speed_rpm), float(bench.duration_s) + 1.0 / fs,
                        sample_rate_hz=fs, seed=seed, name=name, unit_under_test=unit_under_test, channels=chans)
        ratios = dof_speed_ratios(truth_model)
        omega = np.array([float(bench.rotor_speed_rpm) * math.pi / 30.0 * abs(float(ratios[d])) for d in dofs])
        theta = np.asarray(meas.data, float)
        theta = theta + omega[None, :] * bench.timer_jitter_s * rng.standard_normal(theta.shape)
        if bench.counts_per_rev > 0:
            q = 2.0 * math.pi / float(bench.counts_per_rev)
            theta = np.round(theta / q) * q
        data = np.diff(theta, axis=0) * fs
        sensor = f"encoder (edge timing, jitter {bench.timer_jitter_s:.3g} s, {bench.counts_per_rev:.4g} counts/rev)"
    else:
        chans = tuple((f"{d}_speed", d) for d in dofs)
        meas = simulate(truth_model, float(torque), float(bench.rotor_speed_rpm), float(bench.duration_s),
                        sample_rate_hz=fs, seed=seed, name=name, unit_under_test=unit_under_test, channels=chans)
        data = np.asarray(meas.data, float)
        sensor = "laser rotational vibrometer"
    if bench.sensor_floor > 0:
        sigma = math.sqrt(float(bench.sensor_floor) * fs / 2.0)  # white: σ² = N f_s / 2
        data = data + sigma * rng.standard_normal(data.shape)
    if bench.anti_alias is not None:
        order, corner = bench.anti_alias
        sos = scipy.signal.butter(int(order), float(corner), fs=fs, output="sos")
        mean = data.mean(axis=0)
        data = scipy.signal.sosfilt(sos, data - mean, axis=0) + mean
    channels = tuple(
        Channel(name=nm, dof=d, quantity="angular_velocity", unit="rad/s", sensor=sensor,
                sensor_model=({"type": bench.sensor} if bench.declare else None))
        for nm, d in zip(bench.channels, dofs, strict=True)
    )
    extra = {}
    if bench.declare and bench.anti_alias is not None:
        extra["anti_alias_filter"] = {"order": float(bench.anti_alias[0]), "corner_hz": float(bench.anti_alias[1]),
                                      "kind": "digital"}  # `scipy.signal.butter(..., fs=)`: the bilinear Butterworth
    return dataclasses.replace(meas, channels=channels, data=np.ascontiguousarray(data), run="steady", **extra)


def hidden_unit(out: Path, effects, *, seed: int, base, perturb: float):
    """The unit of a synthetic campaign: the design `base` perturbed by `seed` (written as `out/design.toml`, what
    the diagnosis is given) and the truth model with the hidden `effects` added, their sizes drawn with the seed.

    **Returns:** `(name, truth_model, truths)`, the truths as `truth.txt` lists them."""
    design = load_design(base)
    design = perturbed_design(design, seed, perturb) if perturb > 0 else design
    # one name for every synthetic unit: the name is static in the model pytree, so campaigns of the same shape
    # share their compiled programs; the seed is recorded in truth.txt and in the sidecars' unit_under_test
    name = f"{design.name}-synthetic"
    write_text_atomic(out / "design.toml", design_toml(design, name=name))
    rng = np.random.default_rng(10_000 + seed)
    truth_model, truths = design, []
    for effect in effects:
        cause, location = effect[0], effect[1]
        form = effect[2] if len(effect) > 2 else None
        truth_model, params = add_effect(truth_model, cause, location, rng, form=form)
        truths.append(dict(cause=cause, location=location, parameters=params))
    return name, truth_model, truths


def make_bench_campaign(out_dir, bench: Bench | str, effects=(), *, seed: int = 0, base="rdu1", perturb: float = 0.15,
                        data_format: str = "csv", duration_s: float | None = None) -> dict:
    """A synthetic campaign with hidden `effects` recorded on `bench` (a `Bench` or a `BENCHES` name), written as
    `make_campaign` writes one (`design.toml`, sidecars, `truth.txt` with the bench)."""
    if isinstance(bench, str):
        if bench not in BENCHES:
            raise InputError(f"bench {bench!r}; expected one of {', '.join(BENCHES)}.")
        bench = BENCHES[bench]
    if duration_s is not None:
        import dataclasses

        bench = dataclasses.replace(bench, duration_s=float(duration_s))
    from .measurement import write_measurement

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name, truth_model, truths = hidden_unit(out, effects, seed=seed, base=base, perturb=perturb)
    sidecars = []
    for k, (run, torque) in enumerate(bench.runs):
        meas = record_through(bench, truth_model, float(torque), seed=seed * 100 + k, name=run,
                              unit_under_test=f"{name} seed {seed} (synthetic, hidden effects, bench {bench.name})",
                              noise_seed=20_000 + seed * 100 + k)
        meas.design = out / "design.toml"
        meas.notes = f"synthetic steady run at {torque} N m on the {bench.name} bench"
        sidecars.append(str(write_measurement(meas, out / f"{run}.json", data_format=data_format)))
    import dataclasses

    truth = dict(design=str(out / "design.toml"), sidecars=sidecars, effects=truths, seed=seed, perturb=perturb,
                 duration_s=bench.duration_s, sample_rate_hz=bench.sample_rate_hz, bench=dataclasses.asdict(bench))
    write_text_atomic(out / TRUTH_FILE, to_json(truth))
    return truth


def make_campaign(
    out_dir,
    effects=(),
    *,
    seed: int = 0,
    base="rdu1",
    perturb: float = 0.15,
    duration_s: float = 2.0,
    sample_rate_hz: float = 20480.0,
    rotor_speed_rpm: float = 1680.0,
    runs=RUNS,
    data_format: str = "csv",
    sensor_floor: float = 3.5e-11,
) -> dict:
    """Write a synthetic campaign with hidden `effects` (a sequence of `(cause, location)`) to `out_dir`.

    **Arguments:**
    - `effects`: the hidden effects, e.g. `[("gear_backlash", "mesh1")]`, each optionally with its form
      (`[("mesh_stiffness_variation", "mesh2", "trapezoid")]`, `FORMS`); empty for a campaign without effect.
    - `seed`: seeds the perturbation of the design, the effect sizes and the motor noise of each run.
    - `base`: the design to start from (path or bundled name); `perturb`: the spread of the perturbation (0: none).
    - `duration_s`, `sample_rate_hz`, `rotor_speed_rpm`, `runs` ((name, motor torque [N m]) pairs), `data_format`.
    - `sensor_floor`: one-sided PSD of the white sensor noise added to every channel [(rad/s)²/Hz or rad²/Hz]; the
      default is the floor of the reference bench's vibrometers (3.5e-11 (rad/s)²/Hz); 0 records the unit alone
      (no bench does: above the excitation band such a record holds only numerical noise).

    **Returns:** the truth dict (also written to `truth.txt`): design path, sidecars, effects and their sizes.
    """
    from .measurement import write_measurement
    from .simulate import simulate

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name, truth_model, truths = hidden_unit(out, effects, seed=seed, base=base, perturb=perturb)
    sidecars = []
    for k, (run, torque) in enumerate(runs):
        meas = simulate(truth_model, float(torque), float(rotor_speed_rpm), float(duration_s),
                        sample_rate_hz=float(sample_rate_hz), seed=seed * 100 + k, name=run,
                        unit_under_test=f"{name} seed {seed} (synthetic, hidden effects)")
        if sensor_floor > 0:
            noise_rng = np.random.default_rng(20_000 + seed * 100 + k)
            sigma = math.sqrt(float(sensor_floor) * float(sample_rate_hz) / 2.0)  # white: σ² = N f_s / 2
            meas.data = meas.data + sigma * noise_rng.standard_normal(meas.data.shape)
        meas.design = out / "design.toml"
        meas.notes = f"synthetic steady run at {torque} N m" + (
            f", white sensor floor {sensor_floor:.3g} per channel" if sensor_floor > 0 else "")
        p = write_measurement(meas, out / f"{run}.json", data_format=data_format)
        sidecars.append(str(p))
    truth = dict(design=str(out / "design.toml"), sidecars=sidecars, effects=truths, seed=seed, perturb=perturb,
                 duration_s=duration_s, sample_rate_hz=sample_rate_hz)
    write_text_atomic(out / TRUTH_FILE, to_json(truth))
    return truth
