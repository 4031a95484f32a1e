"""The console: progress bars that stay quiet where nobody watches (no TTY, ``CI`` set, or ``TQDM_DISABLE=1``),
and the logging handler every process of a command writes through (:func:`configure_console`)."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

from rbencore_nav.core.redact import redact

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


QUIET_ENV = {"TRANSFORMERS_VERBOSITY": "error", "TRANSFORMERS_NO_ADVISORY_WARNINGS": "1",
             "HF_HUB_DISABLE_PROGRESS_BARS": "1", "TOKENIZERS_PARALLELISM": "false",
             "PYGAME_HIDE_SUPPORT_PROMPT": "1", "SDL_AUDIODRIVER": "dummy"}
"""Environment set (unless already set) before any library is imported: no transformers "Loading weights" bars or
advisory warnings, no hub bars, no pygame prompt or SDL audio probing. ``-vv`` keeps the libraries' defaults."""


class ConsoleFormatter(logging.Formatter):
    """INFO as the bare message (results, progress notes), WARNING and above prefixed with the level; ``verbose``
    adds the logger name (and tracebacks)."""

    def __init__(self, verbose: int) -> None:
        super().__init__()
        self.verbose = verbose

    def format(self, record: logging.LogRecord) -> str:
        """The console line of ``record`` (secrets redacted)."""
        msg = record.getMessage()
        if record.exc_info and self.verbose:
            msg += "\n" + self.formatException(record.exc_info)
        if self.verbose:
            return redact(f"{record.levelname.lower()} {record.name}: {msg}")
        return redact(msg if record.levelno <= logging.INFO else f"{record.levelname.lower()}: {msg}")


def configure_console(verbose: int) -> None:
    """Show this package's INFO (``verbose`` 1: DEBUG) and other libraries' WARNING (2: INFO) on stderr.

    The CLI calls it once; a worker process it spawns calls it again (:func:`console_for`), since logging
    handlers and warning filters are not inherited by a spawned process.

    Args:
        verbose: The ``-v`` count.
    """
    import warnings

    if verbose < 2:
        for key, value in QUIET_ENV.items():
            os.environ.setdefault(key, value)
        quiet_transformers()
        warnings.filterwarnings("ignore", category=FutureWarning)
        warnings.filterwarnings("ignore", category=UserWarning, module=r"(torch|transformers|peft|accelerate)\.")
    root = logging.getLogger()
    handler = ConsoleHandler()
    handler.setFormatter(ConsoleFormatter(verbose))
    handler.setLevel(logging.DEBUG if verbose else logging.INFO)
    for old in [h for h in root.handlers if isinstance(h, ConsoleHandler)]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(logging.INFO if verbose >= 2 else logging.WARNING)
    logging.getLogger("rbencore_nav").setLevel(logging.DEBUG if verbose else logging.INFO)


def console_verbosity() -> int | None:
    """The ``verbose`` of the console :func:`configure_console` installed in this process; None without one (a
    library call, a test): hand it to a worker process so that it writes to the console as this one does."""
    for h in logging.getLogger().handlers:
        if isinstance(h, ConsoleHandler) and isinstance(h.formatter, ConsoleFormatter):
            return h.formatter.verbose if h.level <= logging.INFO else None  # None inside console_for(None)
    return None


@contextmanager
def console_for(verbose: int | None) -> Iterator[None]:
    """The console of a piece of work that may run in a worker process.

    ``verbose`` an int: the work's INFO lines are shown. None: only its warnings are (in the main process the
    console's handler is raised to WARNING for the duration), so that the lines of a run do not multiply with its
    workers (one seed's stages are shown, not every seed's). A spawned worker process has no console of its own:
    it gets one, drawing no progress bars (a second process's bar would overwrite the first's).

    Args:
        verbose: The parent's :func:`console_verbosity`, or None to keep the work quiet.
    """
    import multiprocessing

    handlers = [h for h in logging.getLogger().handlers if isinstance(h, ConsoleHandler)]
    if not handlers and multiprocessing.parent_process() is not None:  # a spawned worker
        os.environ["TQDM_DISABLE"] = "1"
        configure_console(0 if verbose is None else verbose)
        handlers = [h for h in logging.getLogger().handlers if isinstance(h, ConsoleHandler)]
    levels = [h.level for h in handlers]
    if verbose is None:
        for h in handlers:
            h.setLevel(max(h.level, logging.WARNING))
    try:
        yield
    finally:
        for h, level in zip(handlers, levels, strict=True):
            h.setLevel(level)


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
