"""Plots of sweeps, sensitivities and tolerance studies (matplotlib, Agg backend; imported lazily by the callers).

Every function writes one PNG and returns its path; none of them computes physics — they draw what `sweep/`,
`tolerance.py` and `modal.py` computed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


_FAMILY_COLOURS = {"rotor": "tab:red", "mesh1": "tab:blue", "mesh2": "tab:green", "chain": "tab:purple",
                   "emag": "tab:orange", "shaft": "tab:brown"}


def campbell_diagram(freq_hz: Sequence[float], orders, rpm_range: tuple[float, float], path: str | Path, *,
                     title: str = "Campbell diagram", rpm_max: float | None = None, mode_labels=None) -> Path:
    """Campbell diagram: modes (horizontal lines), excitation orders (k · n lines, by family), the operating speed
    range (shaded) and the crossings inside it (circles).

    **Arguments:** `freq_hz` (m,) [Hz]; `orders` a list of `Order`; `rpm_range` rotor speed [rpm]; `path` PNG.
    """
    plt = _plt()
    freq = np.asarray(freq_hz, float)
    lo, hi = rpm_range
    xmax = rpm_max or 1.25 * hi
    rpm = np.linspace(0.0, xmax, 200)
    fig, ax = plt.subplots(figsize=(10, 6.5))
    ax.axvspan(lo, hi, color="0.92", zorder=0, label="operating range")
    fmax = max(freq.max() * 1.15, 1.0)
    fmin = max(freq.min() * 0.5, 1.0)
    seen = set()
    for o in orders:
        c = _FAMILY_COLOURS.get(o.family, "0.4")
        lab = o.family if o.family not in seen else None
        seen.add(o.family)
        ax.plot(rpm, o.order * rpm / 60.0, color=c, lw=0.9, alpha=0.8, label=lab)
        y_end = o.order * xmax / 60.0
        if fmin < y_end < fmax:
            ax.text(xmax, y_end, f" {o.name}", fontsize=6, color=c, va="center")
        elif y_end >= fmax:
            x_top = 60.0 * fmax / o.order
            ax.text(x_top, fmax, o.name, fontsize=6, color=c, rotation=70, va="bottom", ha="left")
    for i, f in enumerate(freq):
        ax.axhline(f, color="k", lw=1.1, ls="--")
        ax.text(0.01 * xmax, f * 1.02, (mode_labels[i] if mode_labels else f"mode {i + 1}") + f"  {f:.0f} Hz",
                fontsize=7, va="bottom")
        for o in orders:
            r = 60.0 * f / o.order
            if lo <= r <= hi:
                ax.plot(r, f, "o", ms=7, mfc="none", mec="crimson", mew=1.6, zorder=5)
    ax.plot([], [], "o", mfc="none", mec="crimson", mew=1.6, label="crossing in range")
    ax.set_yscale("log")
    ax.set_ylim(fmin, fmax)
    ax.set_xlim(0.0, xmax)
    ax.set_xlabel("rotor speed [rpm]")
    ax.set_ylabel("frequency [Hz]")
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize=7, ncol=2)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def sensitivity_heatmap(sens, freq_hz, names: Sequence[str], path: str | Path, *,
                        title: str = "Normalised sensitivities ∂ln f / ∂ln p") -> Path:
    """Mode × parameter heat map of normalised sensitivities (diverging colours, values annotated)."""
    plt = _plt()
    S = np.asarray(sens, float)
    m, P = S.shape
    fig, ax = plt.subplots(figsize=(max(8, 0.6 * P + 2), 0.5 * m + 2.2))
    lim = max(np.abs(S).max(), 1e-12)
    im = ax.imshow(S, cmap="RdBu_r", vmin=-lim, vmax=lim, aspect="auto")
    for i in range(m):
        for j in range(P):
            if abs(S[i, j]) >= 0.005:
                ax.text(j, i, f"{S[i, j]:+.2f}", ha="center", va="center", fontsize=6,
                        color="w" if abs(S[i, j]) > 0.6 * lim else "k")
    ax.set_xticks(range(P))
    ax.set_xticklabels(names, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(m))
    ax.set_yticklabels([f"mode {i + 1} ({f:.0f} Hz)" for i, f in enumerate(freq_hz)], fontsize=7)
    fig.colorbar(im, ax=ax, shrink=0.8)
    ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def tolerance_histograms(result, path: str | Path, *, bins: int = 40) -> Path:
    """One histogram per mode of the Monte Carlo eigenfrequencies, with the nominal value, the 5–95 % band, the
    order lines of the operating range within reach (shaded ±band) and P(near an order) in the title."""
    plt = _plt()
    f = np.asarray(result.frequencies_hz)
    m = f.shape[1]
    cols = 4 if m > 4 else m
    rows = -(-m // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 2.6 * rows), squeeze=False)
    lo, hi = result.rpm[0] / 60.0, result.rpm[1] / 60.0
    for i in range(rows * cols):
        ax = axes[i // cols][i % cols]
        if i >= m:
            ax.axis("off")
            continue
        x = f[:, i]
        ax.hist(x, bins=bins, color="tab:blue", alpha=0.75)
        ax.axvline(result.nominal_hz[i], color="k", lw=1.2)
        for q in (5, 95):
            ax.axvline(np.percentile(x, q), color="0.4", lw=0.8, ls=":")
        x0, x1 = ax.get_xlim()
        for o in result.orders:
            a, b = o.order * lo, o.order * hi
            if b >= x0 and a <= x1:
                ax.axvspan(max(a, x0), min(b, x1), color="crimson", alpha=0.12)
        ax.set_xlim(x0, x1)
        ax.set_title(f"mode {i + 1}: P(±{result.band_pct:g} % of an order) = {result.p_near[i]:.2f}", fontsize=7)
        ax.set_xlabel("frequency [Hz]", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.suptitle("Tolerance Monte Carlo: eigenfrequency distributions (red: order lines in the speed range)",
                 fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def sobol_bars(result, path: str | Path, modes: Sequence[int] | None = None) -> Path:
    """First-order Sobol indices (with bootstrap error bars) beside the linearised estimate, per mode."""
    plt = _plt()
    m = result.frequencies_hz.shape[1]
    modes = list(range(m)) if modes is None else list(modes)
    P = len(result.names)
    fig, axes = plt.subplots(len(modes), 1, figsize=(max(6, 0.7 * P + 2), 1.6 * len(modes) + 1), squeeze=False)
    x = np.arange(P)
    for ax, i in zip(axes[:, 0], modes, strict=True):
        ax.bar(x - 0.2, result.sobol.first[i], 0.4, yerr=result.sobol.first_se[i], label="Sobol S_i", color="tab:blue")
        ax.bar(x + 0.2, result.linear[i], 0.4, label="linearised", color="tab:orange")
        ax.set_ylabel(f"mode {i + 1}", fontsize=7)
        ax.set_ylim(0, 1.05)
        ax.set_xticks(x)
        ax.set_xticklabels([] if ax is not axes[-1, 0] else result.names, rotation=45, ha="right", fontsize=7)
    axes[0, 0].legend(fontsize=7)
    axes[0, 0].set_title("Which tolerances matter: first-order Sobol indices vs the linearised estimate", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def sweep_scatter(table, x: str, path: str | Path, *, y: str = "min_margin_pct", colour: str | None = None,
                  max_points: int = 20000) -> Path:
    """Scatter of a sweep column against a swept parameter (e.g. margin against stiffness.mesh1)."""
    plt = _plt()
    xs = np.asarray(table[x])
    ys = np.asarray(table[y])
    idx = np.arange(len(xs))
    if len(idx) > max_points:
        idx = np.random.default_rng(0).choice(idx, max_points, replace=False)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    if colour is not None:
        sc = ax.scatter(xs[idx], ys[idx], c=np.asarray(table[colour])[idx], s=6, cmap="viridis")
        fig.colorbar(sc, ax=ax, label=colour)
    else:
        ax.scatter(xs[idx], ys[idx], s=6)
    if xs.min() > 0 and xs.max() / xs.min() > 8:
        ax.set_xscale("log")
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.grid(alpha=0.3)
    ax.set_title(f"design sweep: {y} against {x} ({len(xs)} designs)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def margin_gain_bars(changes: Sequence[dict], baseline_pct: float, path: str | Path) -> Path:
    """Bar chart of the minimum margin after each candidate design change (exact and linear prediction)."""
    plt = _plt()
    labels = [c["change"] for c in changes]
    exact = [c["min_margin_pct"] for c in changes]
    pred = [c["predicted_min_margin_pct"] for c in changes]
    y = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(labels) + 1.5))
    ax.barh(y - 0.2, exact, 0.4, label="exact (re-solved)", color="tab:green")
    ax.barh(y + 0.2, pred, 0.4, label="predicted from sensitivities", color="tab:gray")
    ax.axvline(baseline_pct, color="k", ls="--", lw=1, label="current design")
    ax.set_yticks(y)
    ax.set_yticklabels(labels, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("min_margin_pct of the modes considered [%]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
