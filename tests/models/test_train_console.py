"""The training console without a terminal: one INFO line per 10 % of the steps, the log dicts at DEBUG."""

from __future__ import annotations

import logging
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


def test_one_line_per_tenth_and_debug_logs(caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("rbencore_nav.models.train_console.progress_enabled", lambda: False)
    cb = TrainConsoleCallback("warmstart")
    state = SimpleNamespace(max_steps=25, global_step=0, is_world_process_zero=True)
    with caplog.at_level(logging.DEBUG, logger="rbencore_nav.models.train_console"):
        cb.on_train_begin(None, state, None)
        for step in range(1, 26):
            state.global_step = step
            if step % 5 == 0:
                cb.on_log(None, state, None, logs={"loss": 2.0 / step, "grad_norm": 1.5})
            cb.on_step_end(None, state, None)
    info = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    debug = [r.getMessage() for r in caplog.records if r.levelno == logging.DEBUG]
    assert len(info) == 10 and len(debug) == 5
    assert info[0].startswith("warmstart: 12 % (3/25 steps, ") and "loss" not in info[0]  # no loss logged yet
    assert info[1].startswith("warmstart: 20 % (5/25 steps, ") and info[1].endswith(", loss 0.4)")
    assert info[-1].startswith("warmstart: 100 % (25/25 steps, ") and info[-1].endswith(", loss 0.08)")
    assert debug[0] == "warmstart step 5/25: loss 0.4, grad_norm 1.5"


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
