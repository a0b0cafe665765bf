"""PNG figures of the model ladder (paper Figures 23–24): every variant's spectrum against the measurement, and the
last step against the measurement per channel. matplotlib (Agg), imported lazily by `commands.ladder.run_ladder`."""

from __future__ import annotations

from pathlib import Path

from ._layout import db, model_db


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _db(P):
    return db(P)


def ladder_png(path: str | Path, result: dict, *, title: str = "") -> Path:
    """One row per variant (A at the top), one column per channel: the variant's model PSD over the measured one
    (grey), its misfit in the row label — the layout of the paper's Figure 23 with the measurement added."""
    plt = _plt()
    vs = result["variants"]
    chans = list(result["channels"])
    fig, axes = plt.subplots(len(vs), len(chans), figsize=(6.5 * len(chans), 1.55 * len(vs) + 1.0), sharex=True,
                             sharey="col", squeeze=False)
    f = result["freqs_hz"]
    for c, ch in enumerate(chans):
        Pm = _db(result["measured_psd"][:, c])
        for r, v in enumerate(vs):
            ax = axes[r, c]
            ax.plot(f, Pm, color="0.65", lw=0.6, label="measured")
            ax.plot(v.get("freqs_hz", f), model_db(v["psd"][:, c], Pm), lw=0.8, color=f"C{r}",
                    label=f"variant {v['name']}")
            ax.set_xscale("log")
            ax.grid(True, which="both", lw=0.3)
            label = f"{v['name']}  ({v['misfit_db']:.1f} dB)" if c == 0 else v["name"]
            ax.text(0.01, 0.92, label, transform=ax.transAxes, fontsize=8, va="top", weight="bold")
            if r == 0:
                ax.set_title(f"{ch} [dB re 1 (rad/s)²/Hz]", fontsize=8)
        axes[-1, c].set_xlabel("frequency [Hz]")
    axes[0, -1].legend(loc="upper right", fontsize=7)
    fig.suptitle(title + "  —  A: torsional, rigid shafts … G: + bearings, EMAG, housing (Table 6); "
                 "misfit over all channels", fontsize=8)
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
        Pm = _db(result["measured_psd"][:, c])
        ax.plot(f, Pm, color=f"C{c}", lw=0.8, label=f"{ch} measured")
        ax.plot(v.get("freqs_hz", f), model_db(v["psd"][:, c], Pm), color=f"C{c}", lw=0.8, ls="--",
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
