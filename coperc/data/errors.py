"""What goes wrong reading a dataset: a missing or corrupt file, or a sample skipped for one."""

from __future__ import annotations

from pathlib import Path

from coperc.errors import CopercError


class DatasetError(CopercError, ValueError):
    """A dataset file is missing or corrupt; the message names the file, `path` holds it."""

    def __init__(self, message: str, path: Path | None = None):
        # One positional argument, so the error survives being re-raised from DataLoader workers.
        super().__init__(message)
        self.path = path


class DatasetWarning(UserWarning):
    """A bad sample was skipped (on_error="skip"); the message names the file."""


def file_error(path: Path, reason: str) -> DatasetError:
    """DatasetError "<path>: <reason>" about the file `path`."""
    return DatasetError(f"{path}: {reason}", path)
