"""The console of one training stage: a progress bar on a terminal, one line per 10 % of the steps otherwise.

:class:`TrainConsoleCallback` replaces a ``step N/M: loss ...`` line per logging step. On a terminal
(:func:`rbencore_nav.core.progress.progress_enabled`) it draws one bar over the optimizer steps with the last
loss; without one (a log file, CI) it logs one INFO line each time another ``every`` fraction of the steps is
done::

    warmstart: 10 % (150/1500 steps, 9 s, loss 1.234)

Every Trainer log dict still goes to DEBUG (``-v``). Only the main process (rank 0) writes. The line with the
stage's wall time and final loss is the trainer's own (``trained N steps in S s``).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

from transformers import TrainerCallback

from rbencore_nav.core.progress import progress_enabled, train_progress_callback

logger = logging.getLogger(__name__)

PROGRESS_EVERY = 0.1  # fraction of the steps between two progress lines without a terminal

__all__ = ["PROGRESS_EVERY", "TrainConsoleCallback", "progress_marks"]


def progress_marks(max_steps: int, every: float = PROGRESS_EVERY) -> list[int]:
    """The steps after which a progress line is written: the first step at or past each multiple of ``every``.

    Args:
        max_steps: The stage's optimizer steps (>= 1; none for 0).
        every: Fraction of the steps between lines, in (0, 1].

    Returns:
        Increasing, distinct steps; the last is ``max_steps``. E.g. 25 steps, 0.1 -> 3, 5, 8, 10, 13, 15, 18, 20,
        23, 25.
    """
    if not 0.0 < every <= 1.0:
        raise ValueError(f"every must be in (0, 1], got {every}")
    n = int(round(1.0 / every))
    return sorted({min(max_steps, math.ceil(max_steps * k / n - 1e-9)) for k in range(1, n + 1)} - {0})


class TrainConsoleCallback(TrainerCallback):
    """One stage's console: a bar on a terminal, else one INFO line per ``every`` of the steps; logs at DEBUG.

    Args:
        desc: The stage's name, first on every line (e.g. ``warmstart``).
        every: Fraction of the steps between two lines without a terminal.
    """

    def __init__(self, desc: str = "train", every: float = PROGRESS_EVERY) -> None:
        self.desc = desc
        self.every = every
        self.bar = train_progress_callback(desc) if progress_enabled() else None
        self.marks: list[int] = []
        self.loss: float | None = None
        self._t0 = 0.0

    def on_train_begin(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:  # noqa: D102
        self._t0 = time.perf_counter()
        self.loss = None
        self.marks = progress_marks(int(state.max_steps), self.every) if state.max_steps else []
        if self.bar is not None:
            self.bar.on_train_begin(args, state, control, **kwargs)

    def on_step_end(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:  # noqa: D102
        if self.bar is not None:
            self.bar.on_step_end(args, state, control, **kwargs)
            return
        passed = [m for m in self.marks if m <= state.global_step]
        if passed and state.is_world_process_zero:
            loss = "" if self.loss is None else f", loss {self.loss:.4g}"
            logger.info("%s: %d %% (%d/%d steps, %.0f s%s)", self.desc, round(100 * state.global_step / state.max_steps),
                        state.global_step, state.max_steps, time.perf_counter() - self._t0, loss)
        self.marks = [m for m in self.marks if m > state.global_step]

    def on_log(self, args: Any, state: Any, control: Any, logs: Any = None, **kwargs: Any) -> None:  # noqa: D102
        if not logs or not state.is_world_process_zero:
            return
        if "loss" in logs:
            self.loss = float(logs["loss"])
        logger.debug("%s step %d/%d: %s", self.desc, state.global_step, state.max_steps,
                     ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in logs.items()))
        if self.bar is not None:
            self.bar.on_log(args, state, control, logs=logs, **kwargs)

    def on_train_end(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:  # noqa: D102
        if self.bar is not None:
            self.bar.on_train_end(args, state, control, **kwargs)
