"""Errors raised at the I/O edge.

`InputError` carries one sentence that names the file, the key or column, the value found and what was expected.
The CLI turns it into exit status 2 with that sentence on stderr, never a traceback.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input: a file, key, value or option that does not meet the contract."""

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message

    def __str__(self) -> str:  # one sentence, no repr noise
        return self.message


def require_file(path, *, not_found: str, expected: str) -> None:
    """Raise the one-sentence `InputError` for an input file that is missing (`"{path}: {not_found}"`) or a
    directory (`"{path}: is a directory; expected {expected}."`)."""
    from pathlib import Path

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: {not_found}")
    if path.is_dir():
        raise InputError(f"{path}: is a directory; expected {expected}.")
