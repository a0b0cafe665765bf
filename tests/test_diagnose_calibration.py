"""The diagnosis on independent data: the golden sample of the reference bench (not made by this project).

A unit built to drawing (`tests/data/calibration/none`, LABEL.json `expected: []`; three steady runs, the first 2 s
of each) must get no cause and nothing left unexplained; its measurement chain must be what the record shows: the
drive-shaft sensor floor within 1 dB of SciPy's Welch level at 6–9 kHz (where the unit's response is > 20 dB below
it), the rotor floor under the rotor's response. A false cause here would send an engineer to change a good part.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.signal

import torsion_jax as tj
from torsion_jax.diagnose import diagnose, diagnosis_json

DATA = Path(__file__).parent / "data" / "calibration" / "none"


@pytest.fixture(scope="module")
def golden():
    meas = [tj.read_measurement(p) for p in sorted(DATA.glob("*.json")) if p.name != "LABEL.json"]
    d = diagnose(tj.load_design("rdu1"), meas)
    return meas, d, diagnosis_json(d)


def test_golden_sample_gets_no_cause(golden):
    _, d, obj = golden
    assert json.loads((DATA / "LABEL.json").read_text())["expected"] == []
    assert obj["accepted"] == [], obj["accepted"]
    assert obj["unexplained"] == [], obj["unexplained"]
    assert abs(obj["final_misfit_db"] - obj["baseline_misfit_db"]) < 1e-9


def test_golden_sample_measurement_chain(golden):
    meas, _, obj = golden
    chain = obj["measurement_chain"]
    assert set(chain) == {m.name for m in meas}
    for m in meas:
        f, P = scipy.signal.welch(m.channel("driveshaft_speed"), fs=m.sample_rate_hz, window="hann", nperseg=8192)
        level = 10 * np.log10(np.mean(P[(f > 6000) & (f < 9000)]))
        assert abs(chain[m.name]["driveshaft_speed"]["noise_floor_db"] - level) < 1.0
        # the rotor's floor lies under its response: below the measured rotor level at the top of the band
        f, P = scipy.signal.welch(m.channel("rotor_speed"), fs=m.sample_rate_hz, window="hann", nperseg=8192)
        top = 10 * np.log10(np.mean(P[(f > 8500) & (f < 9200)]))
        assert chain[m.name]["rotor_speed"]["noise_floor_db"] < top - 3.0
    ex = obj["excitation_nuisance"]
    assert 0.9 < ex["noise_level_factor"] < 1.1 and 4500 < ex["noise_corner_hz"] < 5500
