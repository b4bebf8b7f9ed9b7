"""The tool's own error: bad input, a bad setting or a run that cannot proceed.

Every error that the user can fix (a file, key, video, frame or column that is wrong) derives
from :class:`BkindError`, and its message names what is wrong. The command line shows these as
one line (``bkind: error: ...``, exit code 1, or 2 for a :class:`UsageError`); anything else is
a bug and keeps its traceback (exit code :data:`EXIT_BUG`).
"""

from __future__ import annotations

EXIT_BUG = 70
"""Exit code of the command line after an unexpected exception (a bug): ``EX_SOFTWARE``."""


class BkindError(ValueError):
    """An error in the user's input or request; the message says what and where."""

    exit_code = 1


class UsageError(BkindError):
    """Command-line options that do not fit together (exit code 2, as argparse's own)."""

    exit_code = 2


class MissingDependencyError(BkindError, ImportError):
    """An optional package that a requested feature needs is not installed.

    The message says which package and how to install it.
    """
