"""The one base class of coperc's user-facing errors.

Every error that names a bad input (a scenario file, a training config, a checkpoint, a dataset
frame, a message from the bus) derives from `CopercError`, so that the command line catches it
once, prints its message and exits with status 2, never with a traceback.
"""

from __future__ import annotations


class CopercError(Exception):
    """A problem the user can fix, with a message that says what is wrong and where."""
