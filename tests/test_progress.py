"""Progress: plain periodic lines on a non-terminal stream, nothing when quiet, a tqdm bar on a terminal."""

import io
import re

import pytest

from torsion_jax import progress
from torsion_jax.progress import Progress, set_quiet


@pytest.fixture(autouse=True)
def _reset(monkeypatch):
    monkeypatch.delenv("TORSION_JAX_QUIET", raising=False)
    set_quiet(None)
    yield
    set_quiet(None)


def test_plain_lines_carry_step_total_elapsed_and_info():
    s = io.StringIO()
    with Progress("fit", total=3, stream=s, interval_s=0.0) as bar:
        for loss in (0.5, 0.25, 0.125):
            bar.update(loss=loss)
    lines = s.getvalue().splitlines()
    assert len(lines) == 3
    assert re.fullmatch(r"fit: step 3/3, elapsed \d+ s, loss 0\.125", lines[-1])
    assert lines[0].startswith("fit: step 1/3, elapsed ")


def test_lines_are_rate_limited_but_the_last_step_is_shown():
    s = io.StringIO()
    bar = Progress("diagnose", total=50, unit="candidate", stream=s, interval_s=3600.0)
    for _ in range(50):
        bar.update()
    bar.note("accepted gear_backlash at mesh1")
    lines = s.getvalue().splitlines()
    # the first update (no line yet) and the last one (done), then the note
    assert [ln.split(",")[0] for ln in lines] == [
        "diagnose: candidate 1/50",
        "diagnose: candidate 50/50",
        "diagnose: accepted gear_backlash at mesh1",
    ]


@pytest.mark.parametrize("how", ["set_quiet", "env", "argument"])
def test_quiet_writes_nothing(monkeypatch, how):
    s = io.StringIO()
    kw = {}
    if how == "set_quiet":
        set_quiet(True)
    elif how == "env":
        monkeypatch.setenv("TORSION_JAX_QUIET", "1")
    else:
        kw["quiet"] = True
    with Progress("sweep", total=2, stream=s, interval_s=0.0, **kw) as bar:
        bar.update()
        bar.note("x")
        bar.update()
    assert s.getvalue() == "" and bar.n == 2


def test_a_terminal_gets_a_tqdm_bar():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    s = Tty()
    with Progress("fit", total=4, stream=s) as bar:
        assert bar._bar is not None
        bar.update(4)
        assert bar._bar.n == 4
    assert "fit:" in s.getvalue() and "| 0/4 [" in s.getvalue() and "fit: step" not in s.getvalue()


def test_cli_quiet_flag_sets_the_module_switch(tmp_path):
    from torsion_jax.cli import main

    assert not progress.is_quiet()
    with pytest.raises(SystemExit):
        main(["--quiet", "import", "--help"])
    rc = main(["--quiet", "modes", "rdu1"])
    assert rc == 0 and progress.is_quiet()
