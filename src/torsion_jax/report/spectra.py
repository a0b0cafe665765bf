"""PNG figures of the spectrum command: PSD overlays, Campbell diagrams, order spectra (matplotlib, Agg).

Imported lazily by `commands.spectrum.run_spectrum`; matplotlib itself is imported only when a figure is drawn.
The data they draw are `spectra.ChannelSpectrum` (`spectra/record.py`) and `spectra.Campbell` (`spectra/orders.py`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _db(P):
    return 10.0 * np.log10(np.maximum(np.asarray(P, dtype=float), 1e-300))


def _label_items(peaks, designations, color, n_max=14):
    """The most prominent designated peaks first (unknowns only if room is left), as `_layout.place_labels` items."""
    order = sorted(range(len(peaks)), key=lambda i: (designations[i] == "unknown", -peaks[i].prominence_db))[:n_max]
    return [(peaks[i].frequency_hz, peaks[i].level_db, designations[i], color) for i in order]


def psd_overlay(path: str | Path, measured, simulated=None, *, title: str = "", log_frequency: bool = True) -> Path:
    """Measured (and simulated) PSD of one channel in dB, peaks annotated with their designations.

    **Arguments:** `measured`, `simulated`: objects with `f`, `P`, `peaks`, `designations`, `quantity` (the
    `spectra.ChannelSpectrum` of a run); `log_frequency`: log or linear frequency axis.

    The simulated curve is not drawn where it falls far below the measurement (outside the model's excitation band);
    labels that would overlap are left out (the measured ones first, then the simulated ones where room is left).
    """
    from ._layout import db, model_db, place_labels, set_db_limits

    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 5), dpi=110)
    try:
        sl = slice(1, None)  # DC left off (log axis)
        Lm = db(measured.P)[sl]
        ax.plot(measured.f[sl], Lm, lw=0.8, color="C0", label="measured")
        items = _label_items(measured.peaks, measured.designations, "C0")
        curves = [(measured.f[sl], Lm)]
        if simulated is not None:
            Ls = model_db(simulated.P, Lm)[sl]
            ax.plot(simulated.f[sl], Ls, lw=0.8, color="C3", alpha=0.85, label="simulated (design model)")
            items += _label_items(simulated.peaks, simulated.designations, "C3", n_max=8)
            curves.append((simulated.f[sl], Ls))
        if log_frequency:
            ax.set_xscale("log")
        ax.set_xlim(measured.f[1], measured.f[-1])
        set_db_limits(ax, *(c[1] for c in curves))
        unit = "(rad/s)²/Hz" if measured.quantity == "angular_velocity" else "rad²/Hz"
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel(f"PSD [dB re 1 {unit}]")
        ax.set_title(title)
        ax.grid(True, which="both", lw=0.3, alpha=0.6)
        ax.legend(loc="upper right", fontsize=8)
        fig.tight_layout()
        place_labels(ax, items, curves=curves)
        fig.savefig(path)
    finally:
        plt.close(fig)
    return Path(path)


def campbell_png(
    path: str | Path, cb, *, title: str = "", fmax_hz: float | None = None, n_orders: int = 12,
    unit: str = "(rad/s)²/Hz",
) -> Path:
    """Campbell diagram of a ramp: spectrogram in dB over rotor speed and frequency, order lines (f = k·n/60) and
    mode lines (horizontal)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 6), dpi=110)
    try:
        f = cb.frequency_hz
        shown = sorted(cb.order_lines, key=lambda x: x[1])[-n_orders:]
        if fmax_hz is None and shown:  # up to a little above the highest order line at top speed
            fmax_hz = 1.3 * max(o for _, o in shown) * float(np.max(cb.rotor_speed_rpm)) / 60.0
        fmax = min(fmax_hz or f[-1], f[-1])
        keep = (f > 0) & (f <= fmax)
        L = _db(cb.psd[:, keep])
        lo = np.percentile(L, 5)
        # slices in order of their (measured) speed, which vibration can make locally non-monotone in time
        o = np.argsort(cb.rotor_speed_rpm, kind="stable")
        x = cb.rotor_speed_rpm[o]
        mid = 0.5 * (x[1:] + x[:-1])
        xe = np.concatenate(
            [
                [x[0] - (mid[0] - x[0]) if x.size > 1 else x[0] - 1],
                mid,
                [x[-1] + (x[-1] - mid[-1]) if x.size > 1 else x[-1] + 1],
            ]
        )
        fk = f[keep]
        fe = np.concatenate(
            [[fk[0] - 0.5 * (fk[1] - fk[0])], 0.5 * (fk[1:] + fk[:-1]), [fk[-1] + 0.5 * (fk[-1] - fk[-2])]]
        )
        mesh = ax.pcolormesh(xe, fe, L[o].T, shading="flat", cmap="viridis", vmin=lo)
        fig.colorbar(mesh, ax=ax, label=f"PSD [dB re 1 {unit}]")
        rpm = np.array([cb.rotor_speed_rpm.min(), cb.rotor_speed_rpm.max()])
        ax.set_ylim(f[keep][0], fmax)
        ax.set_xlim(xe[0], xe[-1])
        from ._layout import spaced

        ends = []
        for name, order in shown:
            fo = order * rpm / 60.0
            ax.plot(rpm, fo, "w--", lw=0.5, alpha=0.45)
            if fo[-1] <= fmax:
                ends.append((name, fo[-1]))
        for i in spaced(ax, [e[1] for e in ends]):  # labels of near lines would overlap: the lower order wins
            ax.text(rpm[-1], ends[i][1], f"{ends[i][0]} ", color="w", fontsize=6, ha="right", va="bottom")
        modes = [(name, fm) for name, fm in cb.mode_lines if fm <= fmax]
        for _, fm in modes:
            ax.axhline(fm, color="r", lw=0.6, ls=":", alpha=0.7)
        for i in spaced(ax, [m[1] for m in modes]):
            ax.text(rpm[0], modes[i][1], f" {modes[i][0]}", color="tomato", fontsize=6, ha="left", va="bottom")
        ax.set_ylim(f[keep][0], fmax)
        ax.set_xlabel("rotor speed [rpm]")
        ax.set_ylabel("frequency [Hz]")
        ax.set_title(title or f"Campbell diagram: {cb.channel}")
        fig.tight_layout()
        fig.savefig(path)
    finally:
        plt.close(fig)
    return Path(path)


def order_spectrum_png(
    path: str | Path, orders, P, lines=(), *, title: str = "", max_order: float | None = None
) -> Path:
    """Order spectrum in dB (computed order tracking), with the model's excitation orders marked."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 4.5), dpi=110)
    try:
        orders = np.asarray(orders)
        top = max_order or min(orders[-1], 4.0 * max([o for _, o in lines], default=orders[-1] / 4))
        keep = (orders > 0) & (orders <= top)
        ax.plot(orders[keep], _db(P)[keep], lw=0.8)
        ax.set_xscale("log")
        ax.set_xlim(orders[keep][0], orders[keep][-1])
        fig.canvas.draw()
        placed: list[float] = []
        for name, o in sorted(lines, key=lambda x: x[1]):
            if o <= top:
                ax.axvline(o, color="0.5", lw=0.5, ls=":")
                px = ax.transData.transform((o, 0.0))[0]
                if all(abs(px - q) >= 9.0 for q in placed):  # labels of near orders would overlap: first one only
                    placed.append(px)
                    ax.text(o, ax.get_ylim()[1], name, rotation=90, fontsize=6, va="top", ha="right", color="0.3")
        ax.set_xlabel("order [-] (cycles per rotor revolution)")
        ax.set_ylabel("order PSD [dB re 1 (rad/s)²/order]")
        ax.set_title(title)
        ax.grid(True, which="both", lw=0.3, alpha=0.6)
        fig.tight_layout()
        fig.savefig(path)
    finally:
        plt.close(fig)
    return Path(path)
