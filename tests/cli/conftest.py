"""Shared helpers of the CLI tests: run ``rbencore-nav`` in-process (exit code, stdout, stderr) and a NaviTrace
scenario whose scores are derived by hand."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from rbencore_nav.cli.main import main


@dataclass(frozen=True)
class CliResult:
    """Exit code and captured output of one in-process ``rbencore-nav`` call."""

    rc: int
    out: str
    err: str


@pytest.fixture
def cli(capsys: pytest.CaptureFixture) -> Callable[..., CliResult]:
    """``cli(*argv) -> CliResult``; an argparse usage error (``SystemExit``) gives its code like the process."""

    def run(*argv: object) -> CliResult:
        capsys.readouterr()
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as exc:
            rc = exc.code if isinstance(exc.code, int) else -1
        cap = capsys.readouterr()
        return CliResult(rc, cap.out, cap.err)

    return run


@pytest.fixture
def input_file(tmp_path: Path) -> Callable[[str, str | bytes], Path]:
    """``input_file(name, content) -> path``: ``content`` (text as UTF-8, or raw bytes) written to ``tmp_path/name``."""

    def write(name: str, content: str | bytes) -> Path:
        path = tmp_path / name
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        return path

    return write


# ------------------------------------------------------------------------------- a hand-scored NaviTrace row

HAND_W, HAND_H = 100, 80
HAND_PRED = [[0.9, 0.875], [0.9, 0.5], [0.9, 0.125]]  # normalised; pixels (90, 70), (90, 40), (90, 10)
HAND_GT_NEAR = [[50.0, 70.0], [50.0, 10.0]]  # a vertical GT 40 px left of the prediction
HAND_GT_FAR = [[10.0, 70.0], [10.0, 10.0]]  # 80 px left of it


def _hand_costs() -> dict[str, float]:
    """The costs of the hand-scored instance, derived by hand (NaviTrace eq. 1-8; scorer 2a7bfcb).

    Image 100 x 80 (W x H); mask rows 0..39 Sidewalk (id 15), rows 40..79 Road (id 13). Published raw penalties
    (navitrace_evaluation src/category_penalty.tsv = paper Table IV), x 0.8: Road 400 -> 320 for Human, 0 for
    Bicycle; Sidewalk 0 for Human, 400 -> 320 for Bicycle.

    * Pixels: int(0.9 * 100) = 90, int(0.875 * 80) = 70, int(0.5 * 80) = 40, int(0.125 * 80) = 10.
    * The 2-point GT is resampled by arc length to the prediction's 3 points: (50, 70), (50, 40), (50, 10).
    * DTW: every pair is >= 40 px apart and the diagonal pairs are exactly 40, so DTW = 3 x 40 = 120; FDE = 40.
    * Penalty: Bresenham pixels of (90, 70) -> (90, 40) are rows 70..40 (31 px) and of (90, 40) -> (90, 10) rows
      40..10 (31 px): 62 values (row 40 twice). All lie >= 39 px from the GT raster (column 50, anti-aliased
      neighbours at most one column off), beyond the 35 px band, so each pays its class value:
      Human: rows 40..70 (31) + row 40 again = 32 Road pixels x 320 = 10240 -> 10240 / 62;
      Bicycle: rows 10..39 = 30 Sidewalk pixels x 320 = 9600 -> 9600 / 62.
    * The far GT (Human only, listed first): DTW 3 x 80 = 240, FDE 80, the same penalty -> larger cost, so the
      min over GTs picks GT #1 (the near one).
    """
    return {"Human": 120 + 40 + 10240 / 62, "Bicycle": 120 + 40 + 9600 / 62,
            "Human_far": 240 + 80 + 10240 / 62}


@dataclass(frozen=True)
class HandNaviTrace:
    """A one-scenario NaviTrace parquet folder with predictions whose scores are derived by hand."""

    root: Path
    pred: Path  # {"trace"} rows
    text_pred: Path  # the same as model text
    responses: Path  # one XML VQA response per (sample, embodiment)
    sample_id: str
    costs: dict[str, float]

    def score(self, key: str) -> float:
        """``(3234.75 - cost) / 3234.75 * 100`` (no clipping)."""
        return (3234.75 - self.costs[key]) / 3234.75 * 100


@pytest.fixture
def hand_navitrace(tmp_path: Path) -> HandNaviTrace:
    import io
    import json

    import numpy as np
    from PIL import Image

    from rbencore_nav.datasets.navitrace.samples import write_parquet

    seg = np.full((HAND_H, HAND_W), 13, dtype=np.int64)
    seg[:40] = 15
    buf = io.BytesIO()
    Image.fromarray(np.full((HAND_H, HAND_W, 3), 128, np.uint8), "RGB").save(buf, format="PNG")
    sid = "hand_000"
    row = {"sample_id": sid, "task": "Go straight", "embodiments": ["Human", "Bicycle"],
           "image": {"bytes": buf.getvalue(), "path": "hand_000.png"}, "segmentation_mask": seg.tolist(),
           "ground_truth": {"Human": [HAND_GT_FAR, HAND_GT_NEAR], "Bicycle": [HAND_GT_NEAR], "Legged Robot": None,
                            "Wheeled Robot": None},
           "category": ["Accessibility"], "context": "", "metadata": {
               "city": "Zurich", "country": "Switzerland", "lighting_conditions": "Daylight",
               "natural_structured": "Structured", "task_type": "Navigation", "urban_rural": "Urban",
               "weather_conditions": "Sunny"}}
    root = tmp_path / "hand_nav"
    write_parquet([row], root / "data" / "validation-00000-of-00001.parquet")
    pred, text_pred, responses = root / "model.jsonl", root / "model_text.jsonl", root / "responses.jsonl"
    pred.write_text("".join(json.dumps({"sample_id": sid, "embodiment": e, "trace": HAND_PRED}) + "\n"
                            for e in ("Human", "Bicycle")))
    text = "Trace: [" + ", ".join(f"[{x}, {y}]" for x, y in HAND_PRED) + "]"
    text_pred.write_text("".join(json.dumps({"sample_id": sid, "embodiment": e, "text": text}) + "\n"
                                 for e in ("Human", "Bicycle")))
    responses.write_text("".join(json.dumps({"sample_id": sid, "embodiment": e, "text": f"<Terrain>\nFlat {e}.\n"
                                             "</Terrain>\n<Plan>\nStep 1: Go.\n</Plan>"}) + "\n"
                                 for e in ("Human", "Bicycle")))
    return HandNaviTrace(root, pred, text_pred, responses, sid, _hand_costs())
