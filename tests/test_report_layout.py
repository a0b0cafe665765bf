"""Figures: a model is not drawn far below the measurement (beyond its band), peak labels never overlap."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from torsion_jax.report._layout import MODEL_FLOOR_BELOW_MEASURED_DB, db, model_db, place_labels  # noqa: E402


def test_model_beyond_its_band_is_not_drawn():
    f = np.linspace(1.0, 10000.0, 2001)
    measured = 1e-8 * (1 + 0.1 * np.sin(f))  # a noise floor near −80 dB
    model = np.where(f < 5000.0, 1e-8, 1e-30)  # the model's excitation stops at 5 kHz: −300 dB beyond
    model[0] = 0.0
    L = model_db(model, db(measured))
    assert np.all(np.isnan(L[f >= 5000.0])) and np.isnan(L[0])
    np.testing.assert_allclose(L[(f > 1.0) & (f < 5000.0)], -80.0, atol=1e-9)
    lowest = np.nanmin(L)
    assert lowest >= np.percentile(db(measured), 1) - MODEL_FLOOR_BELOW_MEASURED_DB


def test_peak_labels_do_not_overlap():
    fig, ax = plt.subplots(figsize=(8, 4), dpi=100)
    f = np.logspace(0, 4, 4000)
    y = -80 + 0 * f
    ax.plot(f, y)
    ax.set_xscale("log")
    ax.set_xlim(1, 1e4)
    ax.set_ylim(-100, 0)
    # a cluster of 20 peaks within a few per cent of 1 kHz, and two far apart
    xs = list(1000.0 * (1 + 0.002 * np.arange(20))) + [10.0, 100.0]
    items = [(x, -50.0, f"line {i}", "C0") for i, x in enumerate(xs)]
    drawn = place_labels(ax, items, curves=[(f, y)], min_px=11.0)
    assert "line 0" in drawn and "line 20" in drawn and "line 21" in drawn and len(drawn) < len(items)
    fig.canvas.draw()
    boxes = [t.get_window_extent() for t in ax.texts]
    assert len(boxes) == len(drawn)
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            assert not boxes[i].overlaps(boxes[j]), (ax.texts[i].get_text(), ax.texts[j].get_text())
    # every label starts above the curves near its peak
    for t in ax.texts:
        assert t.xy[1] >= -50.0
    plt.close(fig)
