"""Candidate extensions that the frequency-domain model cannot linearise, measured with the transient simulator.

Gear backlash is one: at light load the dynamic mesh force exceeds the static one, the teeth lose contact and hit
each other again (rattle). A Gaussian (statistical) linearisation of the dead zone does not reproduce that: the teeth
drift across the clearance, far outside the Gaussian deflection of the linear model, and every re-contact is an
impact. So the candidate runs the project's diffrax simulator (`simulate.simulate`) of the current model with and
without the clearance, at each run's operating point, sample rate and channels (a run-up's segments: the whole ramp
once, cut where each segment lies), *with the same motor-noise seed* (common random numbers), and adds
the difference of the two Welch spectra — the power the rattle adds (or, where
a mode softens, moves), smoothed over a few bins — to the frequency-domain model's PSD (`RunData.excess`: added to
the unit's model, before the sensor floors; the sum bounded below by `parameters.EXCESS_MIN_FACTOR` of the model).
Added, not a per-bin factor 1 + ΔP/S at the current model: where the unit's model lies far under the sensor floor
(above the motor-noise edge) that S cancels against the floor and the factor overflowed, and the refitted noise edge
changes S there by orders of magnitude. The difference, not the ratio: where the linear response is weak (above the motor
noise's band edge, in a channel far from the mesh) the simulated reference is small and its ratio meaningless,
while the impacts' power is what the record carries there (measured on the backlash calibration unit: the ratio
form made the held-out likelihood worse at every clearance, Λ −1786; the difference form lowers the negative
log-likelihood from 22,100 to 7,100 at the labelled ~30 µm). Where the teeth cannot lose contact (the linear model's dynamic mesh
force stays far below the static one, `separation_fraction`), the clearance does nothing and the run is not simulated.

The candidate's one parameter, the half clearance b, is chosen on a log grid relative to the stage's module
(`backlash_grid_m`) by the likelihood
of each fold, as the search does for every candidate (fit on one fold of bins, score on the other).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import scipy.stats

from ..model.drive_unit import get_param, set_params
from . import parameters as dp
from . import likelihood as lk
from ..spectra import welch_numpy

# half clearances of the grid, relative to the stage's module m = 2 r / z of its pinion: a clearance is a
# geometric allowance, and the backlash tolerances of spur gears (DIN 3967, ISO 21771, AGMA 2002) are stated per
# module and centre distance — from fine-pitch gears with almost none (0.0025 m) to worn or loose ones (0.25 m). Not
# the static mesh deflection: that scales with the load, the clearance does not. Once the teeth lose contact the
# rattle depends on the clearance only weakly, so a coarse grid suffices. RDU-1 stage 1 (m = 0.8 mm): 2–200 µm.
BACKLASH_GRID_MODULES = np.geomspace(0.0025, 0.25, 5)


def module_m(model, mesh: str) -> float:
    """The module of a gear stage [m]: 2 × the pinion's pitch radius / its tooth count (`mesh1`: pinion1, `mesh2`:
    pinion2)."""
    pinion = {"mesh1": "pinion1", "mesh2": "pinion2"}[mesh]
    return 2.0 * float(getattr(model.radius, pinion)) / float(getattr(model.teeth, pinion))


def backlash_grid_m(model, mesh: str) -> np.ndarray:
    """The half clearances of the backlash candidate of `mesh` [m]: `BACKLASH_GRID_MODULES` × its module, rounded
    to 3 significant digits (the rattle of a clearance is a chaotic transient: a clearance one rounding away, 2r/z
    computed another way, would simulate other impacts)."""
    return np.array([float(f"{b:.3g}") for b in BACKLASH_GRID_MODULES * module_m(model, mesh)])
# a run is simulated where the linear model's Gaussian mesh force would fall below zero at least this fraction of
# the time (1e-4: the teeth lose contact about once a second at a 1 kHz mode); below it backlash cannot act
SEPARATION_MIN = 1e-4
MIN_SIM_SECONDS = 2.0  # simulated record at least this long (the difference's Welch noise), at most the record if longer
MAX_SIM_SECONDS = 8.0
SMOOTH_BINS = 2  # the excess power is averaged over ±SMOOTH_BINS bins
SEED = 0


def separation_fraction(prob: lk.Problem, th: dp.Theta) -> np.ndarray:
    """(n_runs, 2) Φ(−F₀/σ_F) per run and mesh: the fraction of time the linear model's (Gaussian) dynamic mesh force
    exceeds the static one (`freqresp.mesh_force_statistics`)."""
    stats = eqx.filter_jit(dp.mesh_force_statistics)
    out = []
    for r in prob.runs:
        F0, sig = stats(th, prob.model, prob.ctx, r)
        out.append(scipy.stats.norm.cdf(-np.abs(np.asarray(F0)) / np.maximum(np.asarray(sig), 1e-300)))
    return np.asarray(out)


def model_at(model, th: dp.Theta):
    """The design `model` with the base-parameter factors of `th` (inertias, stiffnesses, dampings) applied."""
    return set_params(model, {n: float(get_param(model, n)) * f for n, f in th.factors().items()})


def _smooth(x: np.ndarray, k: int) -> np.ndarray:
    """Moving average of x (n, c) over ±k rows (edges: the available rows)."""
    if k <= 0:
        return x
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    n = x.shape[0]
    lo = np.clip(np.arange(n) - k, 0, n)
    hi = np.clip(np.arange(n) + k + 1, 0, n)
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


class BacklashSimulator:
    """Simulated spectra of the campaign's runs with a clearance in one mesh, cached (the no-clearance reference
    once per run). `model`: the current model (`model_at`); `infos`: the runs' `RunInfo`."""

    def __init__(self, model, infos, key=None):
        self.model = model
        self.key = key  # what the simulated model was made from (the search reuses the simulator while it holds)
        self.infos = infos
        self._ref: dict[int, np.ndarray] = {}
        self._cache: dict[tuple, np.ndarray | None] = {}
        self._ramps: dict[tuple, np.ndarray | None] = {}  # (model, ramp) → the simulated ramp's record
        self._models: dict[tuple, object] = {}  # (mesh, half clearance) → the model with it
        self.seconds = 0.0
        self.failures: list[str] = []

    def _record(self, model, info, rpm, dur: float, name: str):
        """A simulated record (n, n_ch) of `model` at the run's torque, `rpm` (a speed or a ramp's (start, end)),
        `dur` [s], the run's rate and channels; None where the simulation failed."""
        import time

        from ..simulate import SimulationError, simulate

        chans = [(f"c{k}", dof, q) for k, (dof, q) in enumerate(zip(info.channel_dofs, info.quantities, strict=True))]
        t0 = time.time()
        try:
            m = simulate(model, info.motor_torque_Nm, rpm, dur, sample_rate_hz=float(info.run.fs), seed=SEED,
                         channels=chans, name=f"{name}-sim")
        except (SimulationError, ValueError) as exc:
            self.failures.append(f"{name}: {exc}")
            return None
        finally:
            self.seconds += time.time() - t0
        return np.asarray(m.data, dtype=np.float64)

    def _spectrum(self, model, i: int) -> np.ndarray | None:
        info = self.infos[i]
        run = info.run
        fs = float(run.fs)
        seg = info.spectra.segment
        lo, hi = info.band
        if seg is not None:
            # a run-up's segment: the whole ramp simulated once per model (its history is the segment's start),
            # cut where the measured segment lies and prepared as it was (`problem.prepare_run`)
            key = (id(model), seg["ramp"])
            if key not in self._ramps:
                self._ramps[key] = self._record(model, info, tuple(seg["ramp_rpm"]), float(seg["ramp_s"]), seg["ramp"])
            rec = self._ramps[key]
            if rec is None or rec.shape[0] < seg["i0"] + seg["n"]:
                return None
            data = rec[seg["i0"]: seg["i0"] + seg["n"]]
            t = np.arange(data.shape[0]) / fs
            Ps = []
            for k, q in enumerate(info.quantities):
                x = data[:, k] - np.polyval(np.polyfit(t, data[:, k], 2 if q == "angle" else 1), t)
                f, P = welch_numpy(x, fs, int(run.nperseg), detrend="linear")
                Ps.append(P[(f >= lo) & (f <= hi)])
            return np.stack(Ps, axis=1)
        dur = float(min(max(float(run.record_s), MIN_SIM_SECONDS), MAX_SIM_SECONDS))
        data = self._record(model, info, info.rotor_speed_rpm, dur, info.name)
        if data is None:
            return None
        Ps = []
        for k in range(data.shape[1]):
            x = data[:, k]
            f, P = welch_numpy(x - x.mean(), fs, int(run.nperseg))
            Ps.append(P[(f >= lo) & (f <= hi)])
        return np.stack(Ps, axis=1)

    def excess_power(self, i: int, mesh: str, half_clearance: float) -> np.ndarray | None:
        """(n_f, n_ch) the run's simulated Welch spectrum with the clearance minus the one without, smoothed over
        ±`SMOOTH_BINS` bins [unit²/Hz]; None where a simulation failed."""
        key = (i, mesh, float(half_clearance))
        if key in self._cache:
            return self._cache[key]
        if i not in self._ref:
            self._ref[i] = self._spectrum(self.model, i)
        ref = self._ref[i]
        out = None
        if ref is not None:
            from ..model import elements as el

            key_m = (mesh, float(half_clearance))
            if key_m not in self._models:  # one model object per clearance: a simulated ramp is cached by it
                self._models[key_m] = eqx.tree_at(lambda x: x.backlash, self.model,
                                                  el.Backlash(**{mesh: float(half_clearance)}),
                                                  is_leaf=lambda x: x is None)
            P = self._spectrum(self._models[key_m], i)
            if P is not None and P.shape == ref.shape:
                out = _smooth(P - ref, SMOOTH_BINS)
        self._cache[key] = out
        return out


def with_excess(prob: lk.Problem, excess) -> lk.Problem:
    """`prob` with the runs' added model power replaced by `excess` (a sequence of (n_f, n_ch) arrays)."""
    runs = [eqx.tree_at(lambda r: r.excess, r, jnp.asarray(m, dtype=jnp.float64))
            for r, m in zip(prob.runs, excess, strict=True)]
    # the same pytree as `prob` (its chain starts kept), so that every compiled likelihood is reused
    return lk.make_problem(runs, prob.model, prob.ctx, prob.floors, prob.log_floor0, prob.noise0)


def current_excess(prob: lk.Problem) -> list[np.ndarray]:
    return [np.asarray(r.excess) for r in prob.runs]
