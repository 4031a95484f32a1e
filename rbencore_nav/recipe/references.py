"""Non-neural reference planners for the driving tables: constant velocity and a ridge regression on the numbers
of the context text, fitted on the training split.

Both read only what the model reads (the context of a demonstration; constant velocity may use the simulator ego
state when a demonstration records it), so they bound what a planner can get from the context without learning
to reason: a trained model that does not beat the ridge row has not learned more than a linear map of the text.

Ridge features (:class:`ContextFeaturizer`): every line of the context text is split into its *template* (the
line with each number replaced by ``#``) and its numbers; the feature vector holds, for every template seen in
training (sorted), a presence flag and its numbers (zero-padded to the most numbers that template had). The
target is the future minus the constant-velocity reference of :func:`rbencore_nav.encore.action_format.cv_reference`
(the regression learns departures from "keep going as now"). Features are standardised with the training
statistics and the penalty ``lam`` is on the standardised weights (the intercept is not penalised).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rbencore_nav.core.records import DRIVING_HORIZON, Demonstration

_NUMBER = re.compile(r"-?\d+(?:\.\d+)?")
RIDGE_LAMBDA = 1.0
"""Default ridge penalty on standardised features."""


def constant_velocity_predictions(demos: Sequence[Demonstration]) -> dict[str, list[list[float]]]:
    """Open-loop constant velocity for each demonstration.

    Uses the simulator ego state when the demonstration has one (``meta.ego_state``: straight along the ego
    heading at the current speed), else the context's constant-velocity reference
    (:func:`~rbencore_nav.encore.action_format.cv_reference`: its velocity line, else its history). A
    demonstration with neither is an error naming it.

    Returns:
        ``{demo id: (6, 2) waypoints as lists}`` [m], rounded to 0.1 mm.
    """
    from rbencore_nav.datasets.highway.frames import constant_velocity_plan
    from rbencore_nav.encore.action_format import cv_reference

    out = {}
    for d in demos:
        st = d.meta.get("ego_state")
        if st is not None:
            traj = constant_velocity_plan(float(st["speed"]), float(st["yaw"]))
        else:
            traj = cv_reference(d)
        out[d.id] = traj.round(4).tolist()
    return out


def _lines(text: str) -> list[tuple[str, list[float]]]:
    return [(_NUMBER.sub("#", line.strip()), [float(x) for x in _NUMBER.findall(line)])
            for line in text.splitlines() if line.strip()]


@dataclass(frozen=True)
class ContextFeaturizer:
    """Fixed-length numeric features of context texts (module docstring).

    Attributes:
        widths: ``(template, number of numbers)`` per template, sorted by template.
    """

    widths: tuple[tuple[str, int], ...]

    @classmethod
    def fit(cls, texts: Sequence[str]) -> ContextFeaturizer:
        """The templates (and their widest number count) of ``texts``."""
        width: dict[str, int] = {}
        for text in texts:
            for tpl, nums in _lines(text):
                width[tpl] = max(width.get(tpl, 0), len(nums))
        return cls(tuple(sorted(width.items())))

    @property
    def dim(self) -> int:
        """Feature vector length."""
        return sum(1 + w for _, w in self.widths)

    def transform(self, texts: Sequence[str]) -> np.ndarray:
        """``(N, dim)`` float64 features; lines of an unseen template are ignored (they carry no fitted weight)."""
        offset, pos = {}, 0
        for tpl, w in self.widths:
            offset[tpl] = (pos, w)
            pos += 1 + w
        out = np.zeros((len(texts), pos))
        for i, text in enumerate(texts):
            for tpl, nums in _lines(text):
                if tpl in offset:
                    o, w = offset[tpl]
                    out[i, o] = 1.0
                    out[i, o + 1:o + 1 + min(w, len(nums))] = nums[:w]
        return out


@dataclass(frozen=True)
class RidgePlanner:
    """A fitted ridge regression from context features to the departure from constant velocity.

    Attributes:
        featurizer: The context featurizer.
        mean, scale: ``(dim,)`` training feature mean and standard deviation (1 where constant).
        weights: ``(dim + 1, 12)`` standardised weights, intercept last.
        lam: The penalty it was fitted with.
        n_train: Training demonstrations.
    """

    featurizer: ContextFeaturizer
    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    lam: float
    n_train: int

    @classmethod
    def fit(cls, demos: Sequence[Demonstration], lam: float = RIDGE_LAMBDA) -> RidgePlanner:
        """Fit on training demonstrations (their context text and action).

        Raises:
            ValueError: No demonstrations, or a demonstration without a constant-velocity reference.
        """
        from rbencore_nav.encore.action_format import cv_reference

        if not demos:
            raise ValueError("ridge reference: no training demonstrations")
        feat = ContextFeaturizer.fit([d.context.text for d in demos])
        x = feat.transform([d.context.text for d in demos])
        y = np.stack([np.asarray(d.action, dtype=np.float64) - cv_reference(d) for d in demos]).reshape(len(demos), -1)
        mean, scale = x.mean(0), x.std(0)
        scale = np.where(scale > 0, scale, 1.0)
        z = np.hstack([(x - mean) / scale, np.ones((len(x), 1))])
        pen = lam * np.eye(z.shape[1])
        pen[-1, -1] = 0.0
        w = np.linalg.solve(z.T @ z + pen, z.T @ y)
        return cls(feat, mean, scale, w, float(lam), len(demos))

    def predict(self, demos: Sequence[Demonstration]) -> dict[str, list[list[float]]]:
        """``{demo id: (6, 2) waypoints}`` [m], rounded to 0.1 mm."""
        from rbencore_nav.encore.action_format import cv_reference

        if not demos:
            return {}
        x = self.featurizer.transform([d.context.text for d in demos])
        z = np.hstack([(x - self.mean) / self.scale, np.ones((len(x), 1))])
        dev = (z @ self.weights).reshape(len(demos), DRIVING_HORIZON, 2)
        return {d.id: (cv_reference(d) + dev[i]).round(4).tolist() for i, d in enumerate(demos)}
