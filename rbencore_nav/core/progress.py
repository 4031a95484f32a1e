"""Progress bars that stay quiet where nobody watches (no TTY, ``CI`` set, or ``TQDM_DISABLE=1``)."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")


def progress_enabled() -> bool:
    """True when stderr is a terminal and neither ``CI`` nor ``TQDM_DISABLE`` is set."""
    return sys.stderr.isatty() and not os.environ.get("CI") and os.environ.get("TQDM_DISABLE", "0") in ("", "0")


class _NoBar:
    """The do-nothing bar used when progress is disabled."""

    def update(self, n: int = 1) -> None:  # noqa: D102
        return None

    def set_postfix_str(self, s: str) -> None:  # noqa: D102
        return None

    def close(self) -> None:  # noqa: D102
        return None

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: Any) -> None:
        return None


def progress_bar(total: int | None, desc: str = "", unit: str = "it") -> Any:
    """A ``tqdm`` bar (with ETA) when :func:`progress_enabled`, else an object with the same ``update`` /
    ``set_postfix_str`` / ``close`` methods that does nothing; both are context managers."""
    if not progress_enabled():
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True)


def progress(items: Iterable[T], *, total: int | None = None, desc: str = "") -> Iterator[T]:
    """``tqdm(items)`` when :func:`progress_enabled`, else the items unchanged."""
    if not progress_enabled():
        yield from items
        return
    from tqdm.auto import tqdm

    yield from tqdm(items, total=total, desc=desc, leave=False, dynamic_ncols=True)
