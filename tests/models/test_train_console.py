"""The training console: one INFO line per stage (steps, wall time, the loss at each 10 %), the log dicts at DEBUG."""

from __future__ import annotations

import logging
import re
from types import SimpleNamespace

import pytest

from rbencore_nav.models.train_console import TrainConsoleCallback, progress_marks


def test_progress_marks_by_hand() -> None:
    assert progress_marks(25) == [3, 5, 8, 10, 13, 15, 18, 20, 23, 25]  # ceil(2.5 k)
    assert progress_marks(100) == list(range(10, 101, 10))
    assert progress_marks(4) == [1, 2, 3, 4]  # fewer steps than lines: one line per step
    assert progress_marks(8, every=0.25) == [2, 4, 6, 8]
    with pytest.raises(ValueError, match="every"):
        progress_marks(10, every=0.0)


def _train(cb: TrainConsoleCallback, max_steps: int, log_every: int, stop: int | None = None) -> None:
    """Drive ``cb`` as the Trainer does: on_step_end, then on_log for a logging step (loss 2 / step)."""
    state = SimpleNamespace(max_steps=max_steps, global_step=0, is_world_process_zero=True)
    cb.on_train_begin(None, state, None)
    for step in range(1, (stop or max_steps) + 1):
        state.global_step = step
        cb.on_step_end(None, state, None)
        if step % log_every == 0:
            cb.on_log(None, state, None, logs={"loss": 2.0 / step, "grad_norm": 1.5})
    cb.on_train_end(None, state, None)


@pytest.mark.parametrize("tty", [False, True])
def test_one_line_per_stage_with_the_loss_at_each_tenth(caplog: pytest.LogCaptureFixture,
                                                        monkeypatch: pytest.MonkeyPatch, tty: bool) -> None:
    monkeypatch.setattr("rbencore_nav.models.train_console.progress_enabled", lambda: tty)
    monkeypatch.setattr("rbencore_nav.core.progress.progress_enabled", lambda: tty)
    with caplog.at_level(logging.DEBUG, logger="rbencore_nav.models.train_console"):
        _train(TrainConsoleCallback("warmstart"), 25, 5)
    info = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    debug = [r.getMessage() for r in caplog.records if r.levelno == logging.DEBUG]
    assert len(info) == 1 and len(debug) == 5  # one line whatever the step count; every log dict at DEBUG
    # marks 3 5 8 10 13 15 18 20 23 25; the loss logged at the mark, else the last one before (none before step 5)
    assert re.fullmatch(r"warmstart: 25 steps in \d+\.\d s; loss at 10 %, \.\.\., 100 % of the steps: "
                        r"- 0\.4 0\.4 0\.2 0\.2 0\.133 0\.133 0\.1 0\.1 0\.08", info[0])
    assert debug[0] == "warmstart step 5/25: loss 0.4, grad_norm 1.5"


def test_the_line_when_stopped_early_or_with_few_steps(caplog: pytest.LogCaptureFixture,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("rbencore_nav.models.train_console.progress_enabled", lambda: False)
    with caplog.at_level(logging.INFO, logger="rbencore_nav.models.train_console"):
        _train(TrainConsoleCallback("bootstrap"), 100, 10, stop=30)  # a time budget stopped it at step 30
        _train(TrainConsoleCallback("all"), 3, 1)  # fewer steps than marks: one loss per step
        _train(TrainConsoleCallback("noreason"), 2, 10)  # nothing logged
    lines = [r.getMessage() for r in caplog.records]
    assert re.fullmatch(r"bootstrap: 30/100 steps \(stopped early\) in \d+\.\d s; loss at 10 %, \.\.\., 30 % "
                        r"of the steps: 0\.2 0\.1 0\.0667", lines[0])
    assert re.fullmatch(r"all: 3 steps in \d+\.\d s; loss at steps 1-3: 2 1 0\.667", lines[1])
    assert re.fullmatch(r"noreason: 2 steps in \d+\.\d s", lines[2])


def test_other_ranks_write_nothing(caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("rbencore_nav.models.train_console.progress_enabled", lambda: False)
    cb = TrainConsoleCallback("refine")
    state = SimpleNamespace(max_steps=10, global_step=0, is_world_process_zero=False)
    with caplog.at_level(logging.DEBUG, logger="rbencore_nav.models.train_console"):
        cb.on_train_begin(None, state, None)
        for step in range(1, 11):
            state.global_step = step
            cb.on_log(None, state, None, logs={"loss": 1.0})
            cb.on_step_end(None, state, None)
    assert not caplog.records
