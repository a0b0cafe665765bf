"""Progress of long runs: a tqdm bar on a terminal, plain periodic lines on any other stderr, nothing when quiet.

A log file, CI or a notebook gets lines such as `fit: step 20/40, elapsed 12 s, loss 0.13`, at most one every
`interval_s` seconds (plus the last step), so that a run of minutes shows it is alive without flooding the log.

```python
from torsion_jax.progress import Progress

with Progress("fit", total=40, unit="step") as bar:
    for i in range(40):
        loss = step()
        bar.update(loss=f"{loss:.3g}")
```

`set_quiet(True)` (the CLI's `--quiet`) or the environment variable `TORSION_JAX_QUIET=1` silences every bar.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any, TextIO

_QUIET: bool | None = None  # None: follow TORSION_JAX_QUIET
DEFAULT_INTERVAL_S = 5.0


def set_quiet(quiet: bool | None = True) -> None:
    """Silence (True) or allow (False) all progress output; `None` follows `TORSION_JAX_QUIET` again."""
    global _QUIET
    _QUIET = quiet


def is_quiet() -> bool:
    """Whether progress output is silenced (`set_quiet`, else the environment variable `TORSION_JAX_QUIET`)."""
    if _QUIET is not None:
        return _QUIET
    return os.environ.get("TORSION_JAX_QUIET", "").strip().lower() not in ("", "0", "false", "no")


def _isatty(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class Progress:
    """Progress of `total` steps of a named task.

    **Arguments:**
    - `desc`: the task, first word of every line (`fit`, `diagnose`, `sweep`).
    - `total`: the number of steps, or `None` when unknown.
    - `unit`: what one step is (`step`, `candidate`, `design`).
    - `interval_s`: the least time between two plain lines [s].
    - `stream`: where to write (default `sys.stderr`, looked up when the bar is made).
    - `quiet`: `True` silences this bar, `None` follows `set_quiet` / `TORSION_JAX_QUIET`.

    **Usage:** `update(n=1, **info)` after each step (the keyword values are shown, e.g. `loss=0.13`),
    `note(text)` for a one-off line (`candidate 3/12: gear_backlash at mesh1`), `close()` at the end (or use `with`).
    """

    def __init__(
        self,
        desc: str,
        total: int | None = None,
        *,
        unit: str = "step",
        interval_s: float = DEFAULT_INTERVAL_S,
        stream: TextIO | None = None,
        quiet: bool | None = None,
    ):
        self.desc = desc
        self.total = total
        self.unit = unit
        self.interval_s = float(interval_s)
        self.stream = stream if stream is not None else sys.stderr
        self.quiet = is_quiet() if quiet is None else bool(quiet)
        self.n = 0
        self.start = time.monotonic()
        self._last = -float("inf")
        self._info: dict[str, Any] = {}
        self._bar = None
        self._closed = False
        if not self.quiet and _isatty(self.stream):
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream, leave=False, dynamic_ncols=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.start

    def line(self) -> str:
        """The plain progress line for the current state."""
        count = f"{self.n}/{self.total}" if self.total is not None else f"{self.n}"
        parts = [f"{self.desc}: {self.unit} {count}", f"elapsed {self.elapsed_s:.0f} s"]
        parts += [f"{k} {v}" for k, v in self._info.items()]
        return ", ".join(parts)

    def update(self, n: int = 1, **info: Any) -> None:
        """Count `n` more steps; `info` (e.g. `loss=0.13`, `candidate="gear_backlash"`) is shown with them."""
        self.n += n
        self._info.update({k: _fmt(v) for k, v in info.items()})
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.update(n)
            if self._info:
                self._bar.set_postfix(self._info, refresh=False)
            return
        now = time.monotonic()
        done = self.total is not None and self.n >= self.total
        if now - self._last >= self.interval_s or done:
            self._write(self.line())
            self._last = now

    def note(self, text: str) -> None:
        """A one-off line, e.g. the candidate now tried; shown above a bar or as a plain line."""
        if self.quiet:
            return
        msg = f"{self.desc}: {text}"
        if self._bar is not None:
            self._bar.write(msg, file=self.stream)
        else:
            self._write(msg)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text + "\n")
            self.stream.flush()
        except (OSError, ValueError):  # a closed or broken stderr must not fail the computation
            pass


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    try:
        import numpy as np

        if isinstance(v, np.generic) or (hasattr(v, "shape") and getattr(v, "shape", None) == ()):
            return f"{float(v):.3g}"
    except (TypeError, ValueError):
        pass
    return str(v)
