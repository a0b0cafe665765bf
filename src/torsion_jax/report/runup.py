"""The diagnosis report's run-up evidence: for each ramp of the campaign, the measured Campbell diagram beside the
design model's and the final model's (one colour scale, order lines and the design's tangent modes at the ramp's
torque drawn on), and order cuts — the level
of an order over rotor speed, measured against both models — for every order an accepted cause acts on.

The measured diagram is the spectrogram of the ramp's Welch segments as the diagnosis prepared them (each segment's
speed track removed, `problem.ramp_segments`); the models' are the same frequency-domain model the diagnosis fits,
evaluated at each Welch segment's speed with one Hann segment's line shape (`model_slices`), with the sensor floors.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

from ._layout import db

TWO_PI = 2.0 * math.pi
CUT_HALF_BINS = 3  # an order cut sums the bins within ± this many bins of the order's band in a segment


def ramp_groups(infos) -> dict[str, list[int]]:
    """{ramp name: [index of each of its segments in `infos`, in time order]}."""
    out: dict[str, list[int]] = {}
    for i, info in enumerate(infos):
        seg = info.spectra.segment
        if seg is not None:
            out.setdefault(seg["ramp"], []).append(i)
    return out


@eqx.filter_jit
def _slices_psd(theta, model, ctx, runs):
    from ..diagnosis import parameters as dp

    return jax.vmap(lambda r: dp.run_psd(theta, model, ctx, r))(runs)


def model_slices(theta, prob, i: int) -> np.ndarray:
    """(K, n_f, n_ch) the model PSD of each Welch segment of run-up segment `i` of `prob` under `theta`: the run at
    that Hann segment's speed (ω₁ + α t_k, `freqresp.psd.sweep_offsets`) with one segment's line shape (its chirp),
    its sensor floors and the power of accepted simulated extensions."""
    from ..freqresp.psd import sweep_offsets

    r = prob.runs[i]
    K = int(r.n_avg)
    w = np.asarray(r.rotor_speed) + np.asarray(r.rotor_accel) * np.asarray(sweep_offsets(float(r.span_s), K))
    hop_s = float(r.span_s) / K
    runs = [dataclasses.replace(r, n_avg=1, rotor_speed=jnp.asarray(wk), span_s=jnp.asarray(hop_s)) for wk in w]
    stacked = jtu.tree_map(lambda *xs: jnp.stack(xs), *runs)
    return np.asarray(_slices_psd(theta, prob.model, prob.ctx, stacked))


def cause_orders(accepted, model) -> list[tuple[str, float]]:
    """The orders (of the rotor speed) the accepted causes act on, as (name, order): a torque ripple its EMAG
    orders; a cause at a mesh (mesh-stiffness variation, backlash, bearing compliance) that mesh's order and its
    second harmonic; a cause of no order (a stiffness, a damping, the freewheel law) the first mesh order and the
    first EMAG order, the lines that cross the modes it moves. Without an accepted cause those two."""
    from ..model.orders import emag_orders

    t = model.teeth
    mesh_order = {"mesh1": float(t.pinion1), "mesh2": float(t.pinion2) * float(t.pinion1) / float(t.wheel1)}
    emag = [float(o.order) for o in emag_orders(model)]
    default = [("mesh1", mesh_order["mesh1"])] + ([(f"EMAG {emag[0]:g}", emag[0])] if emag else [])
    out: list[tuple[str, float]] = []
    for a in accepted:
        cause, loc = a["cause"], a["location"]
        if cause == "motor_torque_ripple":
            out += [(f"EMAG {o:g}", o) for o in emag]
        elif loc in mesh_order:
            out += [(loc, mesh_order[loc]), (f"2×{loc}", 2.0 * mesh_order[loc])]
        else:
            out += default
    if not out:
        out = default
    seen, uniq = set(), []
    for name, o in out:
        if round(o, 6) not in seen:
            seen.add(round(o, 6))
            uniq.append((name, o))
    return uniq


def order_cut(f: np.ndarray, P: np.ndarray, order: float, rpm: float, accel: float, span_s: float,
              df: float) -> np.ndarray:
    """(n_ch,) the power [unit²] of an order in one segment: P·df summed over the bins its line covers in the
    segment (o × the rotor frequency across the span of its Welch segments) ± `CUT_HALF_BINS` bins."""
    fr = rpm / 60.0
    half = abs(order * accel / TWO_PI) * span_s / 2.0
    lo, hi = order * fr - half - CUT_HALF_BINS * df, order * fr + half + CUT_HALF_BINS * df
    sel = (f >= lo) & (f <= hi)
    return np.sum(P[sel], axis=0) * df


def write_runup_figures(infos, model, out: Path, accepted, design, final, *,
                        prefix: str = "") -> tuple[list[str], list[str]]:
    """The Campbell diagrams (measured | design model | final model) and the order cuts of each ramp among the
    prepared runs `infos` (`RunInfo`s of a likelihood problem), as PNGs in `out`: `design` and `final` the
    (problem, theta) of the two models on those runs (the diagnosis's own, or a held-out ramp's,
    `diagnosis.core.HeldOut`), `model` the design, `accepted` the accepted causes (their orders are cut), `prefix`
    put before each file name. **Returns:** (file names, the report's lines about them)."""
    import matplotlib.pyplot as plt

    from .. import freqresp as fr
    from ..freqresp.psd import sweep_offsets
    from ..model.orders import emag_orders

    groups = ramp_groups(infos)
    if not groups:
        return [], []
    (prob_design, z_design), (prob_final, z_final) = design, final
    all_infos = infos
    orders = cause_orders(accepted, model)
    t = model.teeth
    lines = [("mesh1", float(t.pinion1)), ("2×mesh1", 2.0 * float(t.pinion1))]
    lines += [(f"EMAG {float(o.order):g}", float(o.order)) for o in emag_orders(model)]
    names, text = [], []
    for ramp, idx in groups.items():
        infos = [all_infos[i] for i in idx]
        modes = [float(x) for x in np.asarray(fr.tangent_modes(model, float(infos[0].motor_torque_Nm))[0])]
        f = np.asarray(infos[0].run.freqs)
        df = float(infos[0].run.fs) / infos[0].run.nperseg
        rpm, meas, des, fin = [], [], [], []
        for i, info in zip(idx, infos, strict=True):
            sp = info.spectra
            K = sp.n_avg
            rpm += list((float(sp.rotor_speed_rad_s) + sp.rotor_accel * np.asarray(sweep_offsets(sp.span_s, K)))
                        * 30.0 / math.pi)
            meas.append(np.asarray(sp.slice_psd))
            des.append(model_slices(z_design, prob_design, i))
            fin.append(model_slices(z_final, prob_final, i))
        rpm = np.asarray(rpm)
        meas, des, fin = (np.concatenate(x, axis=0) for x in (meas, des, fin))
        for c, ch in enumerate(infos[0].channels):
            Lm = db(meas[:, :, c])
            vmin, vmax = np.percentile(Lm, 5), np.max(Lm)
            fig, axes = plt.subplots(1, 3, figsize=(15, 5), sharey=True, squeeze=False)
            fmax = min(f[-1], 1.3 * 2.0 * float(t.pinion1) * rpm.max() / 60.0)
            for ax, (title, arr) in zip(axes[0], (("measured", meas), ("design model", des), ("final model", fin)),
                                        strict=True):
                L = db(arr[:, :, c])
                mesh = ax.pcolormesh(rpm, f, L.T, shading="nearest", cmap="viridis", vmin=vmin, vmax=vmax)
                for name, o in lines:
                    ax.plot(rpm[[0, -1]], o * rpm[[0, -1]] / 60.0, "w--", lw=0.5, alpha=0.5)
                for fm in modes:
                    if f[0] <= fm <= fmax:
                        ax.axhline(fm, color="r", lw=0.6, ls=":", alpha=0.7)
                ax.set_ylim(f[0], fmax)
                ax.set_title(f"{title}", fontsize=10)
                ax.set_xlabel("rotor speed [rpm]")
            axes[0, 0].set_ylabel(f"{ch}: frequency [Hz]")
            fig.colorbar(mesh, ax=axes[0].tolist(), label="PSD [dB]")
            fig.suptitle(f"{ramp}: {infos[0].motor_torque_Nm:g} N m — {ch} (orders dashed: "
                         + ", ".join(n for n, _ in lines) + "; design modes dotted)", fontsize=10)
            name = f"{prefix}campbell_{ramp}_{ch}.png"
            fig.savefig(out / name, dpi=100)
            plt.close(fig)
            names.append(name)
        # order cuts: one point per segment (its Welch average), measured vs both models
        from ..diagnosis import likelihood as lk

        P_des = lk.psd_all(z_design, prob_design)
        P_fin = lk.psd_all(z_final, prob_final)
        seg_rpm = np.asarray([info.spectra.rotor_speed_rpm for info in infos])
        n_ch = len(infos[0].channels)
        fig, axes = plt.subplots(len(orders), n_ch, figsize=(5.5 * n_ch, 2.8 * len(orders)), squeeze=False)
        for r_, (oname, o) in enumerate(orders):
            cuts = {k: [] for k in ("measured", "design model", "final model")}
            for i, info in zip(idx, infos, strict=True):
                sp = info.spectra
                args = (o, sp.rotor_speed_rpm, sp.rotor_accel, sp.span_s, df)
                cuts["measured"].append(order_cut(f, np.asarray(sp.psd), *args))
                cuts["design model"].append(order_cut(f, np.asarray(P_des[i]), *args))
                cuts["final model"].append(order_cut(f, np.asarray(P_fin[i]), *args))
            for c, ch in enumerate(infos[0].channels):
                ax = axes[r_, c]
                for (k, v), style in zip(cuts.items(), (dict(color="0.2", marker="o"), dict(color="tab:blue"),
                                                        dict(color="tab:red", ls="--")), strict=True):
                    ax.plot(seg_rpm, db(np.asarray(v)[:, c]), label=k, **style)
                ax.set_title(f"{ramp}: order {o:g} ({oname}) — {ch}", fontsize=9)
                ax.set_xlabel("rotor speed [rpm]")
                ax.set_ylabel("order power [dB]")
                ax.grid(True, alpha=0.3)
        axes[0, 0].legend(fontsize=8)
        fig.tight_layout()
        name = f"{prefix}order_cuts_{ramp}.png"
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        names.append(name)
        text.append(f"- `{ramp}`: {len(idx)} segments of {infos[0].spectra.record_s:.2f} s, "
                    f"{seg_rpm.min():.0f}–{seg_rpm.max():.0f} rpm at {infos[0].motor_torque_Nm:g} N m; order cuts of "
                    + ", ".join(f"{o:g} ({n})" for n, o in orders) + ".")
    return names, text
