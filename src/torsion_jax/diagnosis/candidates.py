"""Candidate causes (the cause vocabulary of docs/formats.md): each a model extension with its own parameters, as the
entries of `Theta` it frees (by name: `parameters.Entry`), the switches it turns on, and a grid of starting values (a spectral likelihood has almost no gradient when a model
peak does not overlap the measured one, docs/physics.md §5, so every candidate starts from the best point of a grid).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..model.drive_unit import ELEMENTS
from . import parameters as dp

# candidate parameter ranges of the start grids (not fitted to any data: generic physical ranges)
STIFFNESS_LOG_GRID = np.linspace(math.log(0.4), math.log(2.5), 13)
DAMPING_LOG_GRID = np.linspace(math.log(0.2), math.log(5.0), 9)
FREEWHEEL_TS_GRID = np.geomspace(1.0, 1000.0, 7)  # stiffening torque of the freewheel law [N m]
FREEWHEEL_K0_LOG = np.log([0.5, 0.7, 1.0, 1.4])
# lateral bearing stiffness [N/m]: the range of rolling-element bearings of this size class (ball bearings 1e7–1e8,
# PHYSICS §3), widened a decade either way — a physical range of the part, not of one unit. Not relative to the
# stage's mesh stiffness (tried on 2026-12-24: 0.375–375 × k_mesh, the same grid on stage 1, 3.75e7–3.75e10 on the
# steel stage 2): on the rotor-shaft calibration unit a false `bearing_compliance mesh2` then passed all three tests
# (guard margin +5.46, Λ margin +3204) and was kept out only by the true cause's larger Λ; with this grid it sits
# below the likelihood-ratio threshold. Bearings of both stages are alike while their meshes differ 12×.
BEARING_GRID = np.geomspace(3e6, 3e9, 10)
RIPPLE_LEVELS = np.array([0.03, 0.1, 0.3, 1.0])  # start amplitudes of the load-independent law [noise RMS]
# start amplitudes of the load-proportional law [% of the mean motor torque]: 0.1–3 %, the span of current-harmonic
# torque ripple of permanent-magnet motors under field-oriented control (first principles, not fitted)
RIPPLE_REL_LEVELS = np.array([0.1, 0.3, 1.0, 3.0])
MSV_LEVELS = np.array([0.03, 0.1, 0.3])  # rectangle depth (c_max − c_min)/c̄ (spur gears 0.1–0.4)
MSV_CONTACT_RATIOS = np.array([1.3, 1.5, 1.7])  # spur-gear profile contact ratios
MSV_EDGE_WIDTH = 0.02  # start edge width of the rectangle [mesh cycles] (fitted)
MSV_PHASES = np.array([0.0, 0.5, 1.0, 1.5]) * math.pi


@dataclass
class Candidate:
    """One candidate cause: `cause`, `location`, the entries of `Theta` it frees (`free`, its own parameters; the
    measurement chain is always freed too), the switches it turns on ({entry: value}), and its start grid (a list
    of {entry: value})."""

    cause: str
    location: str
    free: list
    switches: dict = field(default_factory=dict)
    starts: list = field(default_factory=list)
    n_params: int = 0
    describe: str = ""

    @property
    def key(self) -> tuple[str, str]:
        return (self.cause, self.location)

    def mask(self, like: dp.Theta) -> dp.Theta:
        """The 0/1 mask of the entries it frees, with the measurement chain (`parameters.nuisance_mask`)."""
        return dp.union(dp.mask(like, self.free), dp.nuisance_mask(like))

    def start(self, theta: dp.Theta, start: dict) -> dp.Theta:
        """`theta` with the switches on and the entries of one start of the grid set."""
        return dp.set_entries(theta, self.switches | start)


def _e(name: str, *idx: int):
    return (name, tuple(idx))


def build_candidates(n_emag: int, emag_orders: tuple[float, ...], *, accepted: set, z_current: dp.Theta):
    """All candidates of the vocabulary not yet accepted."""
    out: list[Candidate] = []
    # parameter errors: stiffnesses and dampings (inertias come from CAD and are the best-known values of a design)
    for j, e in enumerate(ELEMENTS):
        i = _e("log_stiffness", j)
        out.append(Candidate("parameter_error", f"stiffness.{e}", [i], starts=[{i: float(v)} for v in STIFFNESS_LOG_GRID],
                             n_params=1, describe=f"stiffness.{e} differs from its design value"))
    for j, e in enumerate(ELEMENTS):
        i = _e("log_damping", j)
        out.append(Candidate("parameter_error", f"damping.{e}", [i], starts=[{i: float(v)} for v in DAMPING_LOG_GRID],
                             n_params=1, describe=f"damping.{e} differs from its design value"))
    # motor torque ripple at the EMAG orders, under one of two laws: the same amplitude at every load (cogging) or
    # one proportional to the mean motor torque (current harmonics). The law is a start value of the switch
    # `ripple_law` (not fitted): the screening's best start chooses it, and it counts as one parameter more.
    rip = dp.field_entries(z_current, "ripple")
    i_law = _e("ripple_law")
    starts = []
    for law, levels in ((0.0, RIPPLE_LEVELS), (1.0, RIPPLE_REL_LEVELS)):
        for lv in levels:
            starts.append({_e("ripple", k, 0): float(lv) for k in range(n_emag)}
                          | {_e("ripple", k, 1): 0.0 for k in range(n_emag)} | {i_law: law})
    out.append(Candidate("motor_torque_ripple", "motor", rip, starts=starts, n_params=len(rip) + 1,
                         describe="torque ripple at EMAG orders " + ", ".join(f"{o:g}" for o in emag_orders)
                         + " (load-independent or proportional to the motor torque)"))
    # mesh stiffness variation: the smoothed rectangle of single/double tooth contact (depth, contact ratio, edge
    # width, phase), every harmonic of the mesh frequency in the band
    for s, mesh in enumerate(dp.MESHES):
        idx = [_e("msv", s, k) for k in range(dp.N_MSV_PARAMS)]
        starts = []
        for lv in MSV_LEVELS:
            for eps in MSV_CONTACT_RATIOS:
                for ph in MSV_PHASES:
                    starts.append({idx[0]: float(lv), idx[1]: math.log((eps - 1.0) / (2.0 - eps)),
                                   idx[2]: math.log(MSV_EDGE_WIDTH), idx[3]: float(ph)})
        out.append(Candidate("mesh_stiffness_variation", mesh, idx, starts=starts, n_params=len(idx),
                             describe=f"{mesh} stiffness varies over the mesh cycle (single/double tooth contact)"))
    # freewheel stiffening: T_s and the small-twist stiffness
    i_ts = _e("log_fw_ts")
    i_k = _e("log_stiffness", ELEMENTS.index("freewheel"))
    starts = [{i_ts: math.log(t), i_k: float(k)} for t in FREEWHEEL_TS_GRID for k in FREEWHEEL_K0_LOG]
    out.append(Candidate("freewheel_nonlinear_stiffness", "freewheel", [i_ts, i_k], switches={_e("fw_on"): 1.0},
                         starts=starts, n_params=2, describe="the freewheel stiffens with its torque"))
    # bearing compliance per stage
    for s, mesh in enumerate(dp.MESHES):
        i = _e("log_bearing", s)
        iz = _e("log_bearing_zeta", s)
        # stiffness and damping ratio of the stage's bearings (the ratio starts at the eMBD default)
        out.append(Candidate("bearing_compliance", mesh, [i, iz], switches={_e("bearing_on", s): 1.0},
                             starts=[{i: math.log(k), iz: math.log(dp.BEARING_DAMPING_RATIO)} for k in BEARING_GRID],
                             n_params=2, describe=f"the bearings of the {mesh} stage are compliant"))
    out = [c for c in out if c.key not in accepted]
    # a parameter already freed by an accepted extension (the freewheel law frees stiffness.freewheel) stays a
    # candidate; it is then refitted from its current value
    for c in out:
        for st in c.starts:
            for i in list(st):
                if i in c.free and c.cause == "parameter_error":
                    st[i] = dp.get(z_current, i) + st[i]
    return out
