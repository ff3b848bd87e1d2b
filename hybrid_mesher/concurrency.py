"""Work run in a thread beside the caller's, where the two are independent."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

__all__ = ["beside"]


@contextmanager
def beside(wanted: bool, fn: Callable[..., Any], *args: Any) -> Iterator[Callable[[], Any]]:
    """``fn(*args)`` in a thread of its own while the caller's block goes on, when
    ``wanted``; yields a function that returns its result (waiting for it), and that calls
    ``fn`` right then when not ``wanted``. Worth it when the caller's work runs without the
    interpreter lock (compiled kernels, scipy's queries) or on one core while a second is
    free; ``fn`` must only read what the caller's block touches."""
    if not wanted:
        yield lambda: fn(*args)
        return
    with ThreadPoolExecutor(1) as pool:
        yield pool.submit(fn, *args).result
