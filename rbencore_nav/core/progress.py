"""Progress bars that stay quiet where nobody watches (no TTY, ``CI`` set, or ``TQDM_DISABLE=1``)."""

from __future__ import annotations

import logging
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

    # disable=False: progress_enabled() already honoured TQDM_DISABLE (tqdm would read it again as a default)
    return tqdm(total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True, disable=False)


def progress(items: Iterable[T], *, total: int | None = None, desc: str = "") -> Iterator[T]:
    """``tqdm(items)`` when :func:`progress_enabled`, else the items unchanged."""
    if not progress_enabled():
        yield from items
        return
    from tqdm.auto import tqdm

    yield from tqdm(items, total=total, desc=desc, leave=False, dynamic_ncols=True, disable=False)


class ConsoleHandler(logging.Handler):
    """A logging handler for the console: writes to the current ``sys.stderr`` (so captured streams work) and,
    while progress bars may be drawn, through ``tqdm.write`` so a log line never breaks a bar."""

    def emit(self, record: logging.LogRecord) -> None:
        """Write one formatted record (through ``tqdm.write`` while a bar may be drawn)."""
        try:
            msg = self.format(record)
            if progress_enabled():
                from tqdm.auto import tqdm

                tqdm.write(msg, file=sys.stderr)
            else:
                sys.stderr.write(msg + "\n")
                sys.stderr.flush()
        except Exception:  # noqa: BLE001 - logging must never raise
            self.handleError(record)


def quiet_transformers() -> None:
    """Silence transformers' advisory warnings and "Loading weights" bars when it is already imported (the
    environment variables of the CLI cover a later import)."""
    mod = sys.modules.get("transformers")
    if mod is None:
        return
    tl = mod.utils.logging
    tl.set_verbosity_error()
    tl.disable_progress_bar()


def train_progress_callback(desc: str = "train") -> Any:
    """A ``transformers.TrainerCallback`` drawing one bar over the optimizer steps (with ETA and the last loss) on
    rank 0 when :func:`progress_enabled`; it does nothing otherwise. Use it instead of the Trainer's own
    ``ProgressCallback`` (``disable_tqdm=True``), which also prints every log dict."""
    from transformers import TrainerCallback

    class _TrainProgress(TrainerCallback):
        def __init__(self) -> None:
            self.bar: Any = None
            self.done = 0

        def on_train_begin(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:
            if state.is_world_process_zero:
                self.bar = progress_bar(state.max_steps or None, desc=desc, unit="step")
            self.done = 0

        def on_step_end(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:
            if self.bar is not None:
                self.bar.update(state.global_step - self.done)
                self.done = state.global_step

        def on_log(self, args: Any, state: Any, control: Any, logs: Any = None, **kwargs: Any) -> None:
            if self.bar is not None and logs and "loss" in logs:
                self.bar.set_postfix_str(f"loss {float(logs['loss']):.4g}")

        def on_train_end(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:
            if self.bar is not None:
                self.bar.close()
                self.bar = None

    return _TrainProgress()
