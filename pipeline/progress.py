"""Progress bars that stay quiet when nobody is watching.

A bar is shown only when stderr is a terminal and the user did not ask for quiet output
(``bkind -q``); in CI logs and when piping, long loops log nothing per iteration.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

_quiet = False


def set_quiet(quiet: bool) -> None:
    """Disable (``True``) or re-enable progress bars for the whole process."""
    global _quiet
    _quiet = quiet


def enabled() -> bool:
    """Whether progress bars are drawn in this process."""
    return not _quiet and sys.stderr.isatty()


def progress(
    iterable: Iterable[T], desc: str | None = None, total: int | None = None, **kwargs
) -> Iterator[T]:
    """Wrap ``iterable`` in a tqdm bar when bars are enabled, else return it unchanged.

    Parameters
    ----------
    iterable
        What to iterate over.
    desc
        Short label in front of the bar.
    total
        Number of items when ``iterable`` has no ``len``.
    **kwargs
        Passed to :class:`tqdm.tqdm`.
    """
    if not enabled():
        yield from iterable
        return
    from tqdm import tqdm

    yield from tqdm(iterable, desc=desc, total=total, leave=False, dynamic_ncols=True, **kwargs)
