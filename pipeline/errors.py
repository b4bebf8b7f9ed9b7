"""The tool's own error: bad input, a bad setting or a run that cannot proceed.

Every error that the user can fix (a file, key, video, frame or column that is wrong) derives
from :class:`BkindError`, and its message names what is wrong. The command line shows these as
one line; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class BkindError(ValueError):
    """An error in the user's input or request; the message says what and where."""
