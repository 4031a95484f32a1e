"""Scene-grouped, seeded train / test holdout of NaviTrace samples, stored as ``split.json``.

NaviTrace has about two tasks per scene (one image, several instructions), and the paper holds out a fraction of
the *scenes*, so that no evaluation image is seen in training. The parquet has no scene column: a scene is
identified by its image, either by the SHA-256 of the encoded bytes (``scene_key="image"``, the default) or of the
decoded RGB pixels and size (``"pixels"``: re-encoded copies of one photo are one scene). Samples sharing a scene id
always fall on the same side.

``split.json`` layout (``format`` / ``version`` identify it)::

    {"format": "rbencore-nav/navitrace-scene-split", "version": 1, "holdout": 0.2, "seed": 0, "scene_key": "image",
     "train": {"sample_ids": [...], "scene_ids": [...]}, "test": {"sample_ids": [...], "scene_ids": [...]},
     "scene_of": {sample_id: scene_id, ...}}

Example:
    >>> split = scene_holdout({"a": "s1", "b": "s1", "c": "s2", "d": "s3"}, 0.34, seed=0)
    >>> set(split.test_samples) | set(split.train_samples) == {"a", "b", "c", "d"}
    True
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

SPLIT_FORMAT = "rbencore-nav/navitrace-scene-split"
SPLIT_VERSION = 1
SCENE_KEYS: tuple[str, ...] = ("image", "pixels")
PARTS: tuple[str, ...] = ("train", "test")


def scene_id(sample: Any, key: str = "image") -> str:
    """The scene of a :class:`~rbencore_nav.datasets.navitrace.convert.NaviTraceSample`: 16 hex digits of a SHA-256.

    Args:
        sample: The sample (``image_bytes``, ``load_image``).
        key: ``"image"`` (hash of the encoded bytes) or ``"pixels"`` (hash of width, height and RGB pixels).
    """
    if key == "image":
        digest = hashlib.sha256(sample.image_bytes)
    elif key == "pixels":
        img = sample.load_image()
        digest = hashlib.sha256(f"{img.size[0]}x{img.size[1]}:".encode() + img.tobytes())
    else:
        raise ValueError(f"scene key {key!r} is not supported; valid: {', '.join(SCENE_KEYS)}")
    return digest.hexdigest()[:16]


@dataclass(frozen=True)
class SceneSplit:
    """A scene-grouped holdout.

    Attributes:
        holdout: Requested fraction of scenes held out, in (0, 1).
        seed: Seed of the scene permutation.
        scene_key: How scene ids were computed (:data:`SCENE_KEYS`).
        scene_of: ``{sample_id: scene_id}`` of every sample.
        test_scenes: The held-out scene ids, sorted.
    """

    holdout: float
    seed: int
    scene_key: str
    scene_of: Mapping[str, str]
    test_scenes: tuple[str, ...]

    def samples(self, part: str) -> tuple[str, ...]:
        """Sorted sample ids of ``part`` (``"train"`` or ``"test"``)."""
        if part not in PARTS:
            raise KeyError(f"split part {part!r} is not one of {PARTS}")
        held = set(self.test_scenes)
        return tuple(sorted(s for s, sc in self.scene_of.items() if (sc in held) == (part == "test")))

    def scenes(self, part: str) -> tuple[str, ...]:
        """Sorted scene ids of ``part``."""
        held = set(self.test_scenes)
        if part not in PARTS:
            raise KeyError(f"split part {part!r} is not one of {PARTS}")
        return tuple(sorted({sc for sc in self.scene_of.values() if (sc in held) == (part == "test")}))

    @property
    def train_samples(self) -> tuple[str, ...]:
        """Sample ids of the train side."""
        return self.samples("train")

    @property
    def test_samples(self) -> tuple[str, ...]:
        """Sample ids of the held-out (test) side."""
        return self.samples("test")

    def to_dict(self) -> dict[str, Any]:
        """The ``split.json`` content (format, version, parameters, ids per side)."""
        return {"format": SPLIT_FORMAT, "version": SPLIT_VERSION, "holdout": self.holdout, "seed": self.seed,
                "scene_key": self.scene_key,
                **{p: {"sample_ids": list(self.samples(p)), "scene_ids": list(self.scenes(p))} for p in PARTS},
                "scene_of": dict(sorted(self.scene_of.items()))}

    def summary(self) -> dict[str, Any]:
        """Counts per side (scenes, samples) for reports."""
        return {"holdout": self.holdout, "seed": self.seed, "scene_key": self.scene_key,
                **{p: {"n_scenes": len(self.scenes(p)), "n_samples": len(self.samples(p))} for p in PARTS}}


def scene_holdout(scene_of: Mapping[str, str], holdout: float, seed: int = 0, scene_key: str = "image"
                  ) -> SceneSplit:
    """Hold out ``round(holdout * n_scenes)`` scenes (at least 1, at most n - 1), drawn by a seeded permutation.

    Args:
        scene_of: ``{sample_id: scene_id}``.
        holdout: Fraction of scenes in the test side, in (0, 1).
        seed: Permutation seed (``numpy.random.default_rng(seed)`` over the sorted scene ids).
        scene_key: Recorded in the split (how the scene ids were made).

    Returns:
        The :class:`SceneSplit`; the same inputs always give the same split.
    """
    if not 0.0 < holdout < 1.0:
        raise ValueError(f"holdout must be a fraction in (0, 1), got {holdout}")
    scenes = sorted(set(scene_of.values()))
    if len(scenes) < 2:
        raise ValueError(f"a scene holdout needs at least 2 scenes, got {len(scenes)} ({len(scene_of)} samples)")
    n_test = min(len(scenes) - 1, max(1, int(round(holdout * len(scenes)))))
    order = np.random.default_rng(int(seed)).permutation(len(scenes))
    test = tuple(sorted(scenes[i] for i in order[:n_test]))
    return SceneSplit(float(holdout), int(seed), scene_key, dict(scene_of), test)


def write_split(path: str | Path, split: SceneSplit) -> Path:
    """Write ``split.json`` atomically; returns the path."""
    from rbencore_nav.core.provenance import atomic_write_json

    atomic_write_json(Path(path), split.to_dict())
    return Path(path)


def read_split(path: str | Path) -> SceneSplit:
    """Read and check a ``split.json``; errors name the file and the field.

    Checks: format and version, both sides present, no sample on both sides, no scene on both sides, every sample's
    scene listed on its side, ``scene_of`` covering exactly the listed samples.
    """
    from rbencore_nav.core.strict_json import load_json

    p = Path(path)
    d = load_json(p)
    if not isinstance(d, dict) or d.get("format") != SPLIT_FORMAT:
        raise ValueError(f"{p}: not a NaviTrace scene split (field 'format' must be {SPLIT_FORMAT!r})")
    if d.get("version") != SPLIT_VERSION:
        raise ValueError(f"{p}: field 'version' is {d.get('version')!r}, supported: {SPLIT_VERSION}")
    sides = {part: _side(d, part, p) for part in PARTS}
    scene_of = d.get("scene_of")
    if not isinstance(scene_of, dict) or not all(isinstance(v, str) for v in scene_of.values()):
        raise ValueError(f"{p}: field 'scene_of' must map sample ids to scene ids")
    _check_disjoint(sides, scene_of, p)
    return SceneSplit(float(d.get("holdout", 0.0)), int(d.get("seed", 0)), str(d.get("scene_key", "image")),
                      dict(scene_of), tuple(sorted(sides["test"][1])))


def _side(d: Mapping[str, Any], part: str, p: Path) -> tuple[set[str], set[str]]:
    side = d.get(part)
    if not isinstance(side, dict):
        raise ValueError(f"{p}: field {part!r} is missing or not an object")
    out = []
    for key in ("sample_ids", "scene_ids"):
        ids = side.get(key)
        if not isinstance(ids, list) or not all(isinstance(x, str) and x for x in ids):
            raise ValueError(f"{p}: field '{part}.{key}' must be a list of non-empty strings")
        if len(set(ids)) != len(ids):
            raise ValueError(f"{p}: field '{part}.{key}' repeats ids")
        out.append(set(ids))
    return out[0], out[1]


def _check_disjoint(sides: Mapping[str, tuple[set[str], set[str]]], scene_of: Mapping[str, str], p: Path) -> None:
    (tr_s, tr_sc), (te_s, te_sc) = sides["train"], sides["test"]
    both = sorted(tr_s & te_s)
    if both:
        raise ValueError(f"{p}: samples on both sides (fields 'train.sample_ids' / 'test.sample_ids'): {both[:5]}")
    both = sorted(tr_sc & te_sc)
    if both:
        raise ValueError(f"{p}: scenes on both sides (fields 'train.scene_ids' / 'test.scene_ids'): {both[:5]}")
    if set(scene_of) != tr_s | te_s:
        odd = sorted(set(scene_of) ^ (tr_s | te_s))
        raise ValueError(f"{p}: field 'scene_of' and the listed samples differ: {odd[:5]}")
    for part, (samples, scenes) in sides.items():
        bad = sorted(s for s in samples if scene_of[s] not in scenes)
        if bad:
            raise ValueError(f"{p}: field '{part}.sample_ids': samples whose scene is not in '{part}.scene_ids': "
                             f"{bad[:5]}")


def split_demos(demos: Iterable[Any], split: SceneSplit, where: str = "split.json") -> tuple[list[Any], list[Any]]:
    """``(train, test)`` demonstrations by their ``meta["sample_id"]`` (order kept).

    A demonstration whose sample is not in the split is an error naming it (a split made from another conversion).
    """
    test = set(split.test_samples)
    train, held, unknown = [], [], []
    for d in demos:
        sid = d.meta.get("sample_id")
        if sid not in split.scene_of:
            unknown.append(d.id)
        (held if sid in test else train).append(d)
    if unknown:
        raise ValueError(f"{where}: {len(unknown)} demonstrations belong to no sample of the split, e.g. "
                         f"{unknown[:3]} (was the split written by another conversion?)")
    return train, held


def parse_id_list(value: str) -> list[str]:
    """Sample ids from ``SPLIT.json[:train|test]`` (default side: test), a file with one id per line, or
    ``a,b,c``; raises ``ValueError`` when none result."""
    ids = _split_ids(value)
    if ids is None:
        path = Path(value)
        items: Sequence[str] = path.read_text(encoding="utf-8").splitlines() if path.is_file() else value.split(",")
        ids = [x.strip() for x in items if x.strip()]
    if not ids:
        raise ValueError(f"{value!r}: no sample ids")
    return ids


def _split_ids(value: str) -> list[str] | None:
    """The ids of ``FILE.json[:PART]`` when ``FILE.json`` exists (it must be a scene split), else None."""
    file, sep, part = value.rpartition(":")
    if not (sep and part in PARTS):
        file, part = value, "test"
    if not (file.endswith(".json") and Path(file).is_file()):
        return None
    return list(read_split(file).samples(part))
