"""Shared figure helpers: model curves clipped to where they say something, peak labels that do not overlap."""

from __future__ import annotations

import numpy as np

# A model PSD more than this far below the lowest measured level carries no information on the plot (beyond the
# model's excitation band its PSD falls to ~0, i.e. −180 dB or less); such values are not drawn.
MODEL_FLOOR_BELOW_MEASURED_DB = 40.0


def db(P) -> np.ndarray:
    """10 log10 P, with NaN (not drawn) where P ≤ 0."""
    P = np.asarray(P, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(P > 0, 10.0 * np.log10(np.where(P > 0, P, 1.0)), np.nan)


def model_db(P, measured_db) -> np.ndarray:
    """A model's PSD in dB, NaN where it lies more than `MODEL_FLOOR_BELOW_MEASURED_DB` below the measured curve's
    1st percentile (outside the model's band): the line stops there instead of plunging to −180 dB or below."""
    L = db(P)
    m = np.asarray(measured_db, dtype=float)
    m = m[np.isfinite(m)]
    if m.size == 0:
        return L
    floor = float(np.percentile(m, 1)) - MODEL_FLOOR_BELOW_MEASURED_DB
    return np.where(L >= floor, L, np.nan)


def set_db_limits(ax, *curves, margin_db: float = 10.0) -> None:
    """y-limits from the finite values of the curves (a robust bottom: 0.5th percentile), with a margin on top for
    the peak labels."""
    vals = np.concatenate([np.asarray(c, dtype=float).ravel() for c in curves])
    vals = vals[np.isfinite(vals)]
    if vals.size:
        ax.set_ylim(float(np.percentile(vals, 0.5)) - margin_db, float(vals.max()) + 3 * margin_db)


def place_labels(ax, items, *, curves=(), min_px: float = 11.0, fontsize: float = 6.0) -> list[str]:
    """Draw vertical labels at peaks, most important first, skipping any closer than `min_px` pixels (horizontally)
    to one already drawn, so that no two labels overlap. Each label starts above every curve near its peak (within
    `min_px / 2` pixels), so it does not cross a line either. Call after the axis scale and limits are final.

    **Arguments:** `items`: `(x, y, text, color)` in priority order; `curves`: `(x, y)` arrays of the plotted lines.
    **Returns:** the texts drawn.
    """
    fig = ax.figure
    fig.canvas.draw()  # final transforms (log axis, limits, layout)
    placed: list[float] = []
    drawn = []
    x0, x1 = ax.get_xlim()
    for x, y, text, color in items:
        if not (min(x0, x1) <= x <= max(x0, x1)) or not np.isfinite(y):
            continue
        px = ax.transData.transform((x, y))[0]
        ax.plot([x], [y], "v", color=color, ms=4)
        if any(abs(px - q) < min_px for q in placed):
            continue
        placed.append(px)
        top = y
        for cx, cy in curves:
            cpx = ax.transData.transform(np.column_stack([np.asarray(cx, float), np.zeros(len(cx))]))[:, 0]
            near = np.abs(cpx - px) <= min_px / 2
            vals = np.asarray(cy, float)[near]
            vals = vals[np.isfinite(vals)]
            if vals.size:
                top = max(top, float(vals.max()))
        ax.annotate(text, (x, top), xytext=(0, 7), textcoords="offset points", fontsize=fontsize, rotation=90,
                    ha="center", va="bottom", color=color, annotation_clip=True)
        drawn.append(text)
    return drawn


def spaced(ax, positions, *, axis: str = "y", min_px: float = 8.0) -> list[int]:
    """Indices of `positions` (data coordinates, in priority order) to label so that no two labels along `axis` are
    closer than `min_px` pixels: the others are left unlabelled (their lines are still drawn)."""
    ax.figure.canvas.draw()
    k = 1 if axis == "y" else 0
    keep: list[int] = []
    placed: list[float] = []
    for i, v in enumerate(positions):
        pt = (0.0, v) if axis == "y" else (v, 0.0)
        px = ax.transData.transform(pt)[k]
        if all(abs(px - q) >= min_px for q in placed):
            keep.append(i)
            placed.append(px)
    return keep
