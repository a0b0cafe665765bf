"""Design-file validation (docs/formats.md §1 and §5): every bad file raises `InputError` with one sentence that names the
file and the key. Bad files are made by editing the text of the bundled RDU-1 design."""

import math
import re

import numpy as np
import pytest

import torsion_jax as tj
from torsion_jax.errors import InputError


def rdu1_text() -> str:
    return tj.bundled_path("rdu1").read_text()


def edit(text: str, section: str, key: str, value: str | None) -> str:
    """Set `key = value` in `[section]` (value None: delete the line; key absent: add it at the section's end)."""
    lines = text.splitlines()
    out, cur, done = [], None, False
    for ln in lines:
        m = re.match(r"\s*\[([^\]]+)\]", ln)
        if m:
            if cur == section and not done and value is not None:
                out.append(f"{key} = {value}")
                done = True
            cur = m.group(1).strip()
        elif cur == section and re.match(rf"\s*{re.escape(key)}\s*=", ln):
            done = True
            if value is not None:
                out.append(f"{key} = {value}")
            continue
        out.append(ln)
    if cur == section and not done and value is not None:
        out.append(f"{key} = {value}")
        done = True
    assert done, f"could not edit {section}.{key}"
    return "\n".join(out) + "\n"


def drop_section(text: str, section: str) -> str:
    out, skip = [], False
    for ln in text.splitlines():
        m = re.match(r"\s*\[([^\]]+)\]", ln)
        if m:
            skip = m.group(1).strip() == section
        if not skip:
            out.append(ln)
    return "\n".join(out) + "\n"


# (id, text transformation, regex the message must match)
BAD_CASES = [
    ("missing_key", lambda t: edit(t, "inertia", "rotor", None), r"inertia\.rotor.*missing"),
    ("missing_stiffness_key", lambda t: edit(t, "stiffness", "chain", None), r"stiffness\.chain.*missing"),
    ("unknown_key", lambda t: edit(t, "inertia", "flywheel", "1.0"), r"unknown key 'inertia\.flywheel'"),
    ("unknown_section", lambda t: t + "\n[gearbox]\nratio = 3.0\n", r"unknown section \[gearbox\]"),
    ("missing_section", lambda t: drop_section(t, "motor"), r"section \[motor\] is missing"),
    ("zero_inertia", lambda t: edit(t, "inertia", "pinion1", "0.0"), r"inertia\.pinion1.*0\.0.*positive"),
    ("negative_inertia", lambda t: edit(t, "inertia", "sprocket", "-2e-2"), r"inertia\.sprocket.*positive"),
    ("negative_radius", lambda t: edit(t, "radius", "chainring", "-72.9e-3"), r"radius\.chainring.*positive"),
    ("zero_stiffness", lambda t: edit(t, "stiffness", "mesh2", "0"), r"stiffness\.mesh2.*positive"),
    ("negative_stiffness", lambda t: edit(t, "stiffness", "freewheel", "-1000.0"), r"stiffness\.freewheel.*positive"),
    ("negative_damping", lambda t: edit(t, "damping", "chain", "-4.0"), r"damping\.chain.*non-negative"),
    ("nan_stiffness", lambda t: edit(t, "stiffness", "mesh1", "nan"), r"stiffness\.mesh1.*nan.*finite"),
    ("inf_inertia", lambda t: edit(t, "inertia", "rotor", "inf"), r"inertia\.rotor.*inf.*finite"),
    ("neg_inf_damping", lambda t: edit(t, "damping", "freewheel", "-inf"), r"damping\.freewheel.*finite"),
    ("nan_excitation", lambda t: edit(t, "excitation", "motor_torque_noise_Nm", "nan"),
     r"excitation\.motor_torque_noise_Nm.*finite"),
    ("non_integer_teeth", lambda t: edit(t, "teeth", "pinion1", "13.5"), r"teeth\.pinion1.*13\.5.*integer"),
    ("string_teeth", lambda t: edit(t, "teeth", "sprocket", '"18"'), r"teeth\.sprocket.*'18'.*integer"),
    ("zero_teeth", lambda t: edit(t, "teeth", "wheel2", "0"), r"teeth\.wheel2.*positive integer"),
    ("bool_inertia", lambda t: edit(t, "inertia", "wheel1", "true"), r"inertia\.wheel1.*True.*a number"),
    ("bool_stiffness", lambda t: edit(t, "stiffness", "chain", "false"), r"stiffness\.chain.*False.*a number"),
    ("string_radius", lambda t: edit(t, "radius", "wheel1", '"26.8 mm"'), r"radius\.wheel1.*26\.8 mm.*a number"),
    ("radius_teeth_mismatch", lambda t: edit(t, "radius", "wheel1", "28.0e-3"),
     r"radius\.wheel1/radius\.pinion1.*teeth\.wheel1/teeth\.pinion1.*2 %"),
    ("chain_ratio_mismatch", lambda t: edit(t, "teeth", "sprocket", "17"),
     r"radius\.sprocket/radius\.chainring.*teeth.*2 %"),
    ("wrong_units", lambda t: edit(t, "meta", "units", '"imperial"'), r"meta\.units.*imperial.*SI"),
    ("units_not_string", lambda t: edit(t, "meta", "units", "1"), r"meta\.units"),
    ("negative_te_list", lambda t: edit(t, "excitation", "transmission_error_mesh1_m", "[1.5e-6, -0.5e-6]"),
     r"excitation\.transmission_error_mesh1_m.*non-negative"),
    ("empty_te_list", lambda t: edit(t, "excitation", "transmission_error_mesh2_m", "[]"),
     r"excitation\.transmission_error_mesh2_m.*non-empty"),
    ("pole_pairs_float", lambda t: edit(t, "motor", "pole_pairs", "4.0"), r"motor\.pole_pairs.*integer"),
    ("bench_load", lambda t: edit(t, "test_bench", "load", '"inertial"'), r"test_bench\.load.*inertial.*viscous"),
    ("bench_freewheel", lambda t: edit(t, "test_bench", "freewheel_locked", '"yes"'),
     r"test_bench\.freewheel_locked.*true or false"),
    ("section_not_table", lambda t: drop_section(t, "motor").replace("[meta]", "motor = 4\n\n[meta]", 1),
     r"'motor'.*expected a table"),
    ("not_toml", lambda t: t.replace("[inertia]", "[inertia", 1), r"not valid TOML"),
    ("not_utf8", None, r"not a UTF-8"),
]


def write_bad(tmp_path, case) -> "Path":  # noqa: F821
    name, fn, _ = case
    p = tmp_path / f"{name}.toml"
    if fn is None:
        p.write_bytes(b"\xff\xfe[meta]\nname = \x80\n")
    else:
        p.write_text(fn(rdu1_text()))
    return p


def test_bundled_design_loads():
    m = tj.load_design("rdu1")
    assert m.name == "RDU-1"
    assert float(m.inertia.sprocket) == 2.0e-2 and float(m.stiffness.mesh1) == 8.0e6
    assert m.teeth.chainring == 36 and m.motor.pole_pairs == 4
    assert m.inertia.rotor.dtype == np.float64
    np.testing.assert_allclose(np.asarray(m.excitation.transmission_error_mesh1_m), [1.5e-6, 0.5e-6])
    assert tj.load_design(tj.bundled_path("rdu1")).name == "RDU-1"  # by path as well as by name


def test_edit_roundtrip_is_identity(tmp_path):
    """The editing helper itself: setting a key to its own value gives a design equal to the bundled one."""
    p = tmp_path / "same.toml"
    p.write_text(edit(rdu1_text(), "stiffness", "chain", "1.0e6"))
    a, b = tj.load_design(p), tj.load_design("rdu1")
    assert float(a.stiffness.chain) == float(b.stiffness.chain)
    p.write_text(edit(rdu1_text(), "stiffness", "chain", "1.1e6"))
    assert math.isclose(float(tj.load_design(p).stiffness.chain), 1.1e6)


@pytest.mark.parametrize("case", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_design_raises_input_error(tmp_path, case):
    p = write_bad(tmp_path, case)
    before = p.read_bytes()
    with pytest.raises(InputError, match=case[2]) as exc:
        tj.load_design(p)
    msg = str(exc.value)
    assert str(p) in msg  # names the file
    assert "\n" not in msg  # one sentence, one line
    assert p.read_bytes() == before  # input never modified


def test_missing_file(tmp_path):
    p = tmp_path / "nowhere.toml"
    with pytest.raises(InputError, match=r"nowhere\.toml.*not found"):
        tj.load_design(p)


def test_directory_is_not_a_design(tmp_path):
    with pytest.raises(InputError, match="is a directory"):
        tj.load_design(tmp_path)


def test_radius_teeth_within_two_percent_is_accepted(tmp_path):
    """A radius ratio 1.5 % off the teeth ratio is allowed (manufacturing profile shift), 2.5 % is not."""
    t = rdu1_text()
    # teeth ratio 67/13; pinion1 radius kept, wheel1 radius set to 1.015 and 1.025 × pinion1·67/13
    for factor, ok in ((1.015, True), (1.025, False)):
        p = tmp_path / f"r{factor}.toml"
        p.write_text(edit(t, "radius", "wheel1", repr(5.2e-3 * 67 / 13 * factor)))
        if ok:
            assert tj.load_design(p).radius.wheel1 > 0
        else:
            with pytest.raises(InputError, match=r"radius\.wheel1"):
                tj.load_design(p)
