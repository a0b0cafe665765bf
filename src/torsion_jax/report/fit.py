"""Plots of a fit: measured / design-model / fitted-model PSD per run and channel (matplotlib, Agg).

Imported lazily by `commands.fit.run_fit`; the library's import path never loads matplotlib.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_fit(result, out_dir) -> list[Path]:
    """One PNG per run and channel, `fit_<run>_<channel>.png`, in `out_dir`: the measured Welch PSD, the design
    (initial) model and the fitted model over the fit band [dB re 1 unit²/Hz], with the misfits in the legend.

    **Returns:** the paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    written = []
    for run, (S0, S1) in zip(result.runs, result.run_psds(), strict=True):
        for c, ch in enumerate(run.channels):
            fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
            f = run.freqs_hz
            db = lambda P: 10.0 * np.log10(np.maximum(P, 1e-300))  # noqa: E731
            mb = result.misfit_before_runs.get(run.name, {}).get(ch, float("nan"))
            ma = result.misfit_after_runs.get(run.name, {}).get(ch, float("nan"))
            ax.semilogx(f, db(run.psd[:, c]), color="0.35", lw=0.8, label="measured (Welch)")
            ax.semilogx(f, db(S0[:, c]), color="tab:blue", lw=1.0, label=f"design model ({mb:.1f} dB)")
            ax.semilogx(f, db(S1[:, c]), color="tab:red", lw=1.0, label=f"fitted model ({ma:.1f} dB)")
            unit = "(rad/s)²/Hz" if run.quantities[c] == "angular_velocity" else "rad²/Hz"
            ax.set_xlabel("frequency [Hz]")
            ax.set_ylabel(f"PSD [dB re 1 {unit}]")
            ax.set_title(f"{run.name}: {ch} ({run.motor_torque_Nm:g} N m, {run.rotor_speed_rpm:g} rpm)")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(loc="lower left", fontsize=8)
            fig.tight_layout()
            p = out_dir / f"fit_{run.name}_{ch}.png"
            fig.savefig(p)
            plt.close(fig)
            written.append(p)
    return written
