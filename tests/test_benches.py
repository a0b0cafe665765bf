"""A campaign from a bench other than the reference one, diagnosed as a new user would (the CLI, the sidecars as
written, nothing declared): encoder speeds by edge timing at 25,600 Hz, three other loads at another speed, other
channel names (`synthetic.BENCHES["encoder"]`). The unit is the design (no hidden effect): the right answer is no
cause, and the chain's form and size come from the generator's time-domain laws (quantised, jittered angles,
differenced), not from the PSD form the diagnosis fits — its expected angle noise is their closed form
√((Ω δt)² + q²/12)."""

from __future__ import annotations

import json
import math

import pytest

from torsion_jax import synthetic as syn
from torsion_jax.cli import main
from torsion_jax.model.orders import dof_speed_ratios


@pytest.fixture(scope="module")
def encoder_diagnosis(tmp_path_factory):
    root = tmp_path_factory.mktemp("encoder_bench")
    truth = syn.make_bench_campaign(root / "campaign", "encoder", [], seed=1, duration_s=2.0)
    out = root / "out"
    assert main(["diagnose", str(root / "campaign"), "--out", str(out), "--quiet"]) == 0
    return truth, json.loads((out / "diagnosis.json").read_text())


def test_the_encoder_bench_has_no_false_cause(encoder_diagnosis):
    _, d = encoder_diagnosis
    assert d["accepted"] == []


def test_the_encoder_chain_is_found_with_its_angle_noise(encoder_diagnosis, rdu1):
    truth, d = encoder_diagnosis
    bench = syn.BENCHES["encoder"]
    ratios = dof_speed_ratios(rdu1)
    q = 2 * math.pi / bench.counts_per_rev
    for run, chans in d["measurement_chain"].items():
        for name, dof in zip(bench.channels, ("rotor", "driveshaft"), strict=True):
            e = chans[name]
            assert e["form"] == "encoder", (run, name, e)
            assert e["chosen_by"] == "held-out likelihood"
            rivals = [v for k, v in e["evidence_nats"].items() if k.startswith("white") and "+" not in k]
            assert len(rivals) == 2 and min(rivals) > 50, e  # white, and white with the differenced signal
            omega = bench.rotor_speed_rpm * math.pi / 30 * abs(ratios[dof])
            expect = math.sqrt((omega * bench.timer_jitter_s) ** 2 + q**2 / 12)
            assert e["angle_noise_rms_rad"] == pytest.approx(expect, rel=0.15), (run, name)
