"""Progress bars that do not flood a log: redrawn at most every 30 s when stderr is not a terminal."""

from __future__ import annotations

import sys
from typing import Any

#: Seconds between redraws on a terminal and in a file or pipe.
TTY_INTERVAL, FILE_INTERVAL = 0.5, 30.0


def progress_bar(iterable: Any = None, **kwargs: Any):
    """``tqdm(iterable, **kwargs)`` with ``mininterval`` set for where stderr goes. Postfix updates go through
    :func:`set_postfix`, which respects that interval (tqdm's own ``set_postfix`` redraws every call)."""
    from tqdm.auto import tqdm  # a widget in notebooks, the plain bar elsewhere

    kwargs.setdefault("mininterval", TTY_INTERVAL if sys.stderr.isatty() else FILE_INTERVAL)
    return tqdm(iterable, **kwargs)


def set_postfix(bar: Any, **values: Any) -> None:
    """Set ``bar``'s postfix, redrawn with its next timed refresh rather than at once."""
    bar.set_postfix(refresh=False, **values)
