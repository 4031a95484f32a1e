"""Progress bars: one bar over the optimizer steps (ETA, last loss) where someone watches, nothing otherwise."""

from __future__ import annotations

from types import SimpleNamespace

from rbencore_nav.core import progress


def _state(step: int, max_steps: int = 3) -> SimpleNamespace:
    return SimpleNamespace(is_world_process_zero=True, global_step=step, max_steps=max_steps)


def test_train_bar_follows_the_steps_with_eta_and_loss(monkeypatch, capsys) -> None:
    monkeypatch.setattr(progress, "progress_enabled", lambda: True)
    cb = progress.train_progress_callback("train warmstart")
    cb.on_train_begin(None, _state(0), None)
    for step in (1, 2, 3):
        cb.on_step_end(None, _state(step), None)
    cb.on_log(None, _state(3), None, logs={"loss": 1.23456, "grad_norm": 0.5})
    bar = cb.bar
    assert (bar.n, bar.total, bar.format_dict["unit"]) == (3, 3, "step") and "loss 1.235" in bar.postfix
    cb.on_train_end(None, _state(3), None)
    assert cb.bar is None
    err = capsys.readouterr().err
    assert "train warmstart" in err and "3/3" in err and "<00:00" in err  # elapsed<remaining: the ETA
    assert "grad_norm" not in err  # no raw log dicts


def test_no_bar_where_nobody_watches(capsys) -> None:
    assert not progress.progress_enabled()  # captured stderr is not a terminal
    cb = progress.train_progress_callback()
    cb.on_train_begin(None, _state(0), None)
    cb.on_step_end(None, _state(1), None)
    cb.on_log(None, _state(1), None, logs={"loss": 2.0})
    cb.on_train_end(None, _state(1), None)
    assert capsys.readouterr().err == ""
    assert isinstance(progress.progress_bar(5, "predict"), progress._NoBar)


def test_non_zero_ranks_draw_nothing(monkeypatch, capsys) -> None:
    monkeypatch.setattr(progress, "progress_enabled", lambda: True)
    cb = progress.train_progress_callback()
    cb.on_train_begin(None, SimpleNamespace(is_world_process_zero=False, global_step=0, max_steps=3), None)
    cb.on_step_end(None, SimpleNamespace(is_world_process_zero=False, global_step=1, max_steps=3), None)
    assert cb.bar is None and capsys.readouterr().err == ""
