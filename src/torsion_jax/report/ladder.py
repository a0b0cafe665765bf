"""PNG figures of the model ladder (paper Figures 23–24): every variant's spectrum against the measurement, and the
last step against the measurement per channel. matplotlib (Agg), imported lazily by `ladder.run_ladder`."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _db(P):
    return 10.0 * np.log10(np.maximum(np.asarray(P, float), 1e-300))


def ladder_png(path: str | Path, result: dict, *, title: str = "", channel: int = 0) -> Path:
    """One panel per variant (A at the top), its model PSD of `channel` over the measured one (grey), misfit in the
    panel title — the layout of the paper's Figure 23 with the measurement added."""
    plt = _plt()
    vs = result["variants"]
    fig, axes = plt.subplots(len(vs), 1, figsize=(9, 1.6 * len(vs) + 1.0), sharex=True, sharey=True)
    axes = np.atleast_1d(axes)
    f = result["freqs_hz"]
    Pm = _db(result["measured_psd"][:, channel])
    for ax, v in zip(axes, vs):
        ax.plot(f, Pm, color="0.65", lw=0.7, label="measured")
        ax.plot(v.get("freqs_hz", f), _db(v["psd"][:, channel]), lw=0.8, color="C0", label=f"variant {v['name']}")
        ax.set_xscale("log")
        ax.text(0.005, 0.93, f"{v['name']}: {v['description']}  —  misfit {v['misfit_db']:.1f} dB",
                transform=ax.transAxes, fontsize=7, va="top")
        ax.grid(True, which="both", lw=0.3)
    axes[-1].set_xlabel("frequency [Hz]")
    ch = result["channels"][channel]
    axes[len(vs) // 2].set_ylabel(f"PSD of {ch} [dB re 1 (rad/s)²/Hz]")
    axes[0].legend(loc="upper right", fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def ladder_last_png(path: str | Path, result: dict, *, title: str = "") -> Path:
    """The last variant (dashed) against the measurement (solid), one colour per channel — the paper's Figure 24."""
    plt = _plt()
    v = result["variants"][-1]
    fig, ax = plt.subplots(figsize=(9, 4))
    f = result["freqs_hz"]
    for c, ch in enumerate(result["channels"]):
        ax.plot(f, _db(result["measured_psd"][:, c]), color=f"C{c}", lw=0.8, label=f"{ch} measured")
        ax.plot(v.get("freqs_hz", f), _db(v["psd"][:, c]), color=f"C{c}", lw=0.8, ls="--",
                label=f"{ch} variant {v['name']}")
    ax.set_xscale("log")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD [dB re 1 (rad/s)²/Hz]")
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title or f"variant {v['name']} vs measurement", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
