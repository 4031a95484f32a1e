"""The console of one training stage: a progress bar on a terminal, and one line per stage in every case.

:class:`TrainConsoleCallback` replaces a ``step N/M: loss ...`` line per logging step. On a terminal
(:func:`rbencore_nav.core.progress.progress_enabled`) it draws one bar over the optimizer steps with the last
loss. When the stage ends it logs one INFO line, on a terminal or not (a log file, CI): the steps, the wall time
and the loss at each 10 % of the steps::

    warmstart: 1500 steps in 92 s; loss at 10 %, 20 %, ..., 100 % of the steps: 1.23 0.91 ... 0.0051

So the console has one line per training stage whatever the step count (the progress marks are in the line, not
one line each). Every Trainer log dict still goes to DEBUG (``-v``). Only the main process (rank 0) writes.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

from transformers import TrainerCallback

from rbencore_nav.core.progress import progress_enabled, train_progress_callback

logger = logging.getLogger(__name__)

PROGRESS_EVERY = 0.1  # fraction of the steps between two losses of the stage's line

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
    """One stage's console: a bar on a terminal; one INFO line at the end with the loss at each ``every`` of the
    steps; the log dicts at DEBUG.

    Args:
        desc: The stage's name, first on its line (e.g. ``warmstart``).
        every: Fraction of the steps between two losses of the line.
    """

    def __init__(self, desc: str = "train", every: float = PROGRESS_EVERY) -> None:
        self.desc = desc
        self.every = every
        self.bar = train_progress_callback(desc) if progress_enabled() else None
        self.marks: list[int] = []
        self.loss: float | None = None
        self.losses: list[float | None] = []  # the loss logged at (or last before) each mark passed
        self._mark_steps: list[int] = []
        self._t0 = 0.0

    def on_train_begin(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:  # noqa: D102
        self._t0 = time.perf_counter()
        self.loss = None
        self.losses, self._mark_steps = [], []
        self.marks = progress_marks(int(state.max_steps), self.every) if state.max_steps else []
        if self.bar is not None:
            self.bar.on_train_begin(args, state, control, **kwargs)

    def on_step_end(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:  # noqa: D102
        if self.bar is not None:
            self.bar.on_step_end(args, state, control, **kwargs)
        passed = [m for m in self.marks if m <= state.global_step]
        self.losses += [self.loss] * len(passed)  # the Trainer logs a step after its on_step_end: see on_log
        self._mark_steps += [state.global_step] * len(passed)
        self.marks = [m for m in self.marks if m > state.global_step]

    def on_log(self, args: Any, state: Any, control: Any, logs: Any = None, **kwargs: Any) -> None:  # noqa: D102
        if not logs or not state.is_world_process_zero:
            return
        if "loss" in logs:
            self.loss = float(logs["loss"])
            for i, step in enumerate(self._mark_steps):
                if step == state.global_step:
                    self.losses[i] = self.loss
        logger.debug("%s step %d/%d: %s", self.desc, state.global_step, state.max_steps,
                     ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in logs.items()))
        if self.bar is not None:
            self.bar.on_log(args, state, control, logs=logs, **kwargs)

    def on_train_end(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:  # noqa: D102
        if self.bar is not None:
            self.bar.on_train_end(args, state, control, **kwargs)
        if state.is_world_process_zero:
            logger.info("%s", self.summary_line(int(state.global_step), int(state.max_steps or 0),
                                                time.perf_counter() - self._t0))

    def summary_line(self, steps: int, max_steps: int, seconds: float) -> str:
        """The stage's one line: steps (``N/M`` when stopped early), wall time, the loss at each mark passed.

        Args:
            steps: Optimizer steps done.
            max_steps: Steps planned.
            seconds: Wall time of the training loop.

        Returns:
            E.g. ``warmstart: 20 steps in 3.1 s; loss at 10 %, ..., 100 % of the steps: 2.1 1.9 ... 0.52`` (with
            fewer steps than marks, the losses are per step: ``loss at steps 1-4: ...``).
        """
        done = f"{steps} steps" if steps >= max_steps else f"{steps}/{max_steps} steps (stopped early)"
        line = f"{self.desc}: {done} in {seconds:.1f} s"
        if all(v is None for v in self.losses):
            return line
        n = len(self.losses)
        if len(progress_marks(max_steps, self.every)) < round(1 / self.every):  # one mark per step
            where = "step 1" if n == 1 else f"steps 1-{n}"
        else:
            pct = round(100 * self.every)
            where = (f"{pct} %" if n == 1 else f"{pct} %, ..., {pct * n} %") + " of the steps"
        return line + f"; loss at {where}: " + " ".join("-" if v is None else f"{v:.3g}"
                                                                      for v in self.losses)
