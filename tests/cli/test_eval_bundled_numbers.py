"""``rbencore-nav eval`` end to end on the bundled samples: every number is derived here, independently.

The expectations are computed in this file with plain numpy from the raw sample files (``np.load`` of the npz,
``json`` of the predictions, ``pyarrow`` of the parquet; skimage's ``line_aa`` for the NaviTrace GT raster, the
function the official scorer calls). Nothing from ``rbencore_nav.metrics`` computes an expectation; the only
package imports are the CLI entry point and the path of the bundled samples.

Sources of the definitions (the reference code, not ours):
    * planning (UniAD ``PlanningMetric`` at OpenDriveLab/UniAD dd161b22, Agent-Driver ``metric_uniad.py`` /
      ``metric_stp3.py`` at USC-GVL/Agent-Driver 3ea566e9): L2 and GT-masked box collision per 0.5 s step;
      ``uniad`` reports steps 1, 3, 5, ``stp3`` the mean of steps 0..s; Avg. = mean of the three columns;
    * NaviTrace (leggedrobotics/navitrace_evaluation ``run_evaluation.ipynb`` at 2a7bfcb; arXiv 2510.26909 eq. 1-8):
      ``cost = DTW + FDE + mean penalty`` per GT, min over GTs, ``score = (3234.75 - cost) / 3234.75 * 100``.
"""

from __future__ import annotations

import csv
import io
import json
import pickle
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.cli.main import main

SAMPLES = Path(__file__).resolve().parents[2] / "rbencore_nav" / "data" / "samples"
BUNDLE = SAMPLES / "nuscenes" / "eval_bundle"
PREDS = SAMPLES / "nuscenes" / "preds"
NAV = SAMPLES / "navitrace"

# ------------------------------------------------------------------------------------ planning oracle (numpy)

# The reference ego footprint: the 1.85 m x 4.084 m box, centre 0.5 m ahead of the waypoint, never rotated.
# In grid units (p - bx) / dx with bx = -49.75 m (first cell centre), dx = 0.5 m:
#   x in [-0.925, 0.925]                  -> [97.65, 101.35]  -> cell centres inside: cols 98..101
#   y in [0.5 - 2.042, 0.5 + 2.042] m     -> [96.416, 104.584] -> rows 97..104       (8 x 4 = 32 cells)
# A waypoint (x, y) moves every cell to (trunc(row + y / dx), trunc(col + x / dx)), clipped to [0, 199]; the step
# "hits" when any covered cell is non-zero (255 frames included).
_ROWS, _COLS = np.meshgrid(np.arange(97, 105), np.arange(98, 102), indexing="ij")


def _hits(traj: np.ndarray, occ: np.ndarray) -> np.ndarray:
    """(T,) footprint hits of one (T, 2) trajectory on one (T, 200, 200) grid ``[row = y, col = x]``."""
    out = np.zeros(len(traj), dtype=bool)
    for t, (x, y) in enumerate(traj):
        rr = np.clip(np.trunc(_ROWS + y / 0.5).astype(int), 0, 199)
        cc = np.clip(np.trunc(_COLS + x / 0.5).astype(int), 0, 199)
        out[t] = bool((occ[t][rr, cc] != 0).any())
    return out


def _planning_oracle(pred: dict[str, list], traj: np.ndarray, mask: np.ndarray, occ: np.ndarray,
                     tokens: list[str]) -> dict[str, np.ndarray]:
    """Per-sample L2 (mask applied per coordinate before the root) and GT-masked collisions, per step."""
    p = np.stack([np.asarray(pred[t], dtype=np.float64) for t in tokens])
    l2 = np.sqrt((((p - traj) ** 2) * mask).sum(axis=-1))  # (N, 6)
    gt_hit = np.stack([_hits(traj[i], occ[i]) for i in range(len(tokens))])
    col = np.stack([_hits(p[i], occ[i]) for i in range(len(tokens))]) & ~gt_hit
    # Agent-Driver's gt_collision counter: samples whose GT hits a frame that is not all 255
    real = ~(occ == 255).all(axis=(2, 3))
    return {"l2": l2, "col": col, "l2_step": l2.mean(axis=0), "col_step": col.sum(axis=0) / len(tokens),
            "n_gt_collision": int((gt_hit & real).any(axis=1).sum())}


def _columns(per_step: np.ndarray, averaging: str) -> dict[str, float]:
    """uniad: value at steps 1, 3, 5; stp3: mean of steps 0..s; Avg. = mean of the three."""
    vals = [float(per_step[s] if averaging == "at" else per_step[: s + 1].mean()) for s in (1, 3, 5)]
    return {"1s": vals[0], "2s": vals[1], "3s": vals[2], "avg": float(np.mean(vals))}


def _bundle() -> dict[str, np.ndarray]:
    with np.load(BUNDLE / "planning_gt.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _table_rows(text: str) -> list[list[str]]:
    return [[c.strip() for c in ln.split("│")[1:-1]] for ln in text.splitlines() if "│" in ln]


def _run(argv: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(argv)
    return rc, buf.getvalue()


@pytest.fixture(scope="module")
def bundled(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """``rbencore-nav eval --out DIR`` with no inputs: the bundled samples (uniad + stp3 + navitrace tables)."""
    out = tmp_path_factory.mktemp("bundled") / "res"
    rc, text = _run(["eval", "--out", str(out)])
    assert rc == 0, text
    summary = json.loads((out / "summary.json").read_text())
    return {"out": out, "text": text, "results": {(r["metric"], r["pred_name"]): r for r in summary["results"]}}


def _per_sample(out: Path, result: dict) -> list[dict[str, str]]:
    with open(out / result["per_sample_csv"], newline="") as fh:
        return list(csv.DictReader(fh))


def _check_planning(result: dict, rows: list[dict[str, str]], exp: dict, preset: str, tokens: list[str],
                    n_masked: int) -> None:
    averaging = "at" if preset == "uniad" else "mean_upto"
    s = result["summary"]
    l2 = _columns(exp["l2_step"], averaging)
    col = {k: 100.0 * v for k, v in _columns(exp["col_step"], averaging).items()}
    for key in ("1s", "2s", "3s", "avg"):
        assert s["l2_float64"][key] == pytest.approx(l2[key], abs=1e-12), (preset, key)
        assert s["l2"][key] == pytest.approx(l2[key], rel=2e-6)  # the reference's float32 state
        assert s["collision_float64"][key] == pytest.approx(col[key], abs=1e-12), (preset, key)
        assert s["collision"][key] == pytest.approx(col[key], rel=2e-6, abs=1e-9)
    assert s["collision_counts"] == exp["col"].sum(axis=0).tolist()
    assert result["counts"] == {"n_samples": len(tokens), "n_valid": len(tokens), "n_invalid": 0, "n_missing": 0,
                                "n_extra": 0, "n_fallback": 0, "n_gt_collision": exp["n_gt_collision"], "n_masked_steps": n_masked}
    assert [r["sample_id"] for r in rows] == tokens
    steps = ("0.5s", "1s", "1.5s", "2s", "2.5s", "3s")
    got = np.array([[float(r[f"l2_{h}"]) for h in steps] for r in rows])
    np.testing.assert_allclose(got, exp["l2"], rtol=0, atol=1e-12)
    assert [[int(r[f"col_{h}"]) for h in steps] for r in rows] == exp["col"].astype(int).tolist()


@pytest.mark.parametrize("preset", ["uniad", "stp3"])
@pytest.mark.parametrize("pred_name", ["constant_velocity", "noisy_gt"])
def test_bundled_planning_numbers(bundled: dict, preset: str, pred_name: str) -> None:
    z = _bundle()
    tokens = z["tokens"].tolist()
    pred = json.loads((PREDS / f"{pred_name}.json").read_text())
    occ = z["occ"] if preset == "uniad" else z["occ_stp3"]  # stp3: vehicles + pedestrians
    exp = _planning_oracle(pred, z["traj"], z["mask"].astype(np.float64), occ, tokens)
    result = bundled["results"][(preset, pred_name)]
    rows = _per_sample(bundled["out"], result)
    _check_planning(result, rows, exp, preset, tokens, n_masked=int((z["mask"] == 0).all(axis=-1).sum()))
    # the printed table shows the same numbers to 2 decimals
    l2 = _columns(exp["l2_step"], "at" if preset == "uniad" else "mean_upto")
    row = [pred_name, "L2 (m)", *(f"{l2[k]:.2f}" for k in ("1s", "2s", "3s", "avg")), "8", "0", "0", "0", "0"]
    title = f"{preset} (metric v1)"
    section = bundled["text"].split(title, 1)[1].split("(metric v1", 1)[0]
    assert row in _table_rows(section)


def test_bundled_planning_hand_values(bundled: dict) -> None:
    """Two numbers by hand, so the oracle itself is pinned: the constant-velocity plan of the paper example."""
    # Val record 0 is the paper's App. D example: GT future (0.05, 4.55) ... (0.25, 26.60); the constant-velocity
    # plan repeats its first step: k * (0.05, 4.55). At 3 s (k = 6): (0.30, 27.30) vs (0.25, 26.60) ->
    # L2 = sqrt(0.05^2 + 0.70^2) = sqrt(0.4925).
    res = bundled["results"][("uniad", "constant_velocity")]
    first = _per_sample(bundled["out"], res)[0]
    assert float(first["l2_3s"]) == pytest.approx(np.sqrt(0.05 ** 2 + 0.70 ** 2), abs=1e-9)
    assert float(first["l2_0.5s"]) == 0.0  # step 1 of a constant-velocity plan is the GT's first step
    # No bundled plan collides: the generator keeps every object clear of the ego path (3.2 m / 7 m margins).
    for key in (("uniad", "constant_velocity"), ("stp3", "noisy_gt")):
        assert bundled["results"][key]["summary"]["collision_counts"] == [0] * 6


def _box_edges(z: dict[str, np.ndarray]) -> dict[str, list]:
    """A plan whose footprint ends exactly at the rear row of a vehicle box at odd steps and one row short of it
    at even steps (the GT where a frame has no vehicle).

    With r = the lowest occupied row of the frame and c an occupied column in it, the waypoint
    x = (c - 99.5) / 2 puts the footprint columns at trunc(98..101 + c - 99.5) = c-2..c+1 (c among them) and
    y = (r - 103.5) / 2 puts its rows at trunc(97..104 + r - 103.5) = r-7..r: the front row r touches the box.
    y = (r - 104.5) / 2 moves the rows to r-8..r-1, all below every occupied row: no hit. A footprint one row
    longer or shorter, or shifted by half a cell, flips these outcomes.
    """
    plan = {}
    for i, tok in enumerate(z["tokens"].tolist()):
        steps = []
        for t in range(6):
            cells = np.argwhere(z["occ"][i, t] == 1)
            if len(cells):
                r = int(cells[:, 0].min())
                c = int(cells[cells[:, 0] == r][0, 1])
                steps.append([(c - 99.5) / 2, (r - (103.5 if t % 2 else 104.5)) / 2])
            else:
                steps.append(z["traj"][i, t].tolist())
        plan[tok] = steps
    return plan


@pytest.mark.parametrize("gt_kind", ["bundle", "reference_pickles"])
def test_collisions_on_the_bundled_gt(tmp_path: Path, gt_kind: str) -> None:
    """Non-zero collision numbers on the bundled GT, also read from the reference-layout pickles."""
    z = _bundle()
    tokens = z["tokens"].tolist()
    # tokens 1, 2, 3, 5, 7 have vehicles in all 6 future frames (tokens 0, 4, 6 have none): 5 of 8 samples touch
    # a box at the odd steps (1 s, 2 s, 3 s) and none at the even ones. uniad (value at 1 s / 2 s / 3 s):
    # 5 / 8 = 62.5 % each, Avg 62.5; stp3 (mean of steps 0..s): (0 + 62.5) / 2 = 31.25 % for every column.
    assert [i for i in range(8) if z["occ"][i].any()] == [1, 2, 3, 5, 7]
    assert all(z["occ"][i, t].any() for i in (1, 2, 3, 5, 7) for t in range(6))
    plan = _box_edges(z)
    (tmp_path / "edges.json").write_text(json.dumps(plan))
    gt = BUNDLE if gt_kind == "bundle" else SAMPLES / "nuscenes" / "metrics"
    argv = ["eval", "--metric", "uniad", "--metric", "stp3", "--pred", str(tmp_path / "edges.json"),
            "--gt", str(gt), "--out", str(tmp_path / "res")]
    rc, text = _run(argv + (["--allow-pickle"] if gt_kind == "reference_pickles" else []))
    assert rc == 0, text
    results = {r["metric"]: r for r in json.loads((tmp_path / "res" / "summary.json").read_text())["results"]}
    for preset, occ, pct in (("uniad", z["occ"], 62.5), ("stp3", z["occ_stp3"], 31.25)):
        exp = _planning_oracle(plan, z["traj"], z["mask"].astype(np.float64), occ, tokens)
        assert exp["col"].sum(axis=0).tolist() == [0, 5, 0, 5, 0, 5]  # the hand count above, from the oracle
        rows = _per_sample(tmp_path / "res", results[preset])
        _check_planning(results[preset], rows, exp, preset, tokens, n_masked=0)
        assert results[preset]["summary"]["collision_float64"] == pytest.approx(
            {"1s": pct, "2s": pct, "3s": pct, "avg": pct}, abs=1e-12)
    rows = _table_rows(text)
    assert ["", "Col. (%)", "62.50", "62.50", "62.50", "62.50", "", "", "", "", ""] in rows
    assert ["", "Col. (%)", "31.25", "31.25", "31.25", "31.25", "", "", "", "", ""] in rows


def test_reference_pickles_hold_the_bundle_arrays() -> None:
    """The reference-layout pickles carry the same GT as the npz (uniad: 7 frames, index 0 = now; stp3 stored
    row-flipped, as Agent-Driver's ``stp3_gt_seg.pkl``), read here with plain pickle."""
    z = _bundle()
    folder = SAMPLES / "nuscenes" / "metrics"
    loaded = {}
    for name in ("gt_traj", "gt_traj_mask", "uniad_gt_seg", "stp3_gt_seg"):
        with open(folder / f"{name}.pkl", "rb") as fh:
            loaded[name] = pickle.load(fh)  # our own shipped files
    for i, tok in enumerate(z["tokens"].tolist()):
        np.testing.assert_array_equal(loaded["gt_traj"][tok][0], z["traj"][i])
        np.testing.assert_array_equal(loaded["gt_traj_mask"][tok][0], z["mask"][i])
        assert loaded["uniad_gt_seg"][tok].shape == (1, 7, 200, 200)
        np.testing.assert_array_equal(loaded["uniad_gt_seg"][tok][0, 1:], z["occ"][i])
        np.testing.assert_array_equal(loaded["stp3_gt_seg"][tok][0, 1:, ::-1, :], z["occ_stp3"][i])


# ------------------------------------------------------------------------------------ NaviTrace oracle (numpy)

# Published NaviTrace penalty values (raw, before the scorer's x 0.8) of the six Mapillary-Vistas labels the
# synthetic images use; leggedrobotics/navitrace_evaluation src/category_penalty.tsv at 2a7bfcb, printed as
# Table IV (App. B) of arXiv 2510.26909. Columns: Human, Legged Robot, Wheeled Robot, Bicycle.
_RAW = {27: (1000, 1000, 1000, 1000),  # Sky
        17: (1000, 1000, 1000, 1000),  # Building
        13: (400, 400, 400, 0),  # Road
        2: (200, 200, 300, 300),  # Curb
        15: (0, 0, 0, 400),  # Sidewalk
        30: (800, 800, 800, 800)}  # Vegetation
_EMB = ("Human", "Legged Robot", "Wheeled Robot", "Bicycle")


def _gt_raster(gt: np.ndarray, h: int, w: int) -> np.ndarray:
    """GT pixels (row, col): skimage ``line_aa`` per segment on ``int(round(.))`` vertices, in bounds."""
    from skimage.draw import line_aa

    px = []
    for (x0, y0), (x1, y1) in zip(gt[:-1], gt[1:], strict=True):
        rr, cc, _ = line_aa(int(round(y0)), int(round(x0)), int(round(y1)), int(round(x1)))
        ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        px.append(np.stack([rr[ok], cc[ok]], axis=1))
    return np.concatenate(px)


def _resample(trace: np.ndarray, n: int) -> np.ndarray:
    """Arc-length resampling to n points (the shorter trace is resampled to the longer one's length)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(trace, axis=0), axis=1))])
    t = np.linspace(0.0, 1.0, n)
    return np.stack([np.interp(t, s / s[-1], trace[:, 0]), np.interp(t, s / s[-1], trace[:, 1])], axis=1)


def _dtw(a: np.ndarray, b: np.ndarray) -> float:
    d = np.full((len(a) + 1, len(b) + 1), np.inf)
    d[0, 0] = 0.0
    for i in range(1, len(a) + 1):
        for j in range(1, len(b) + 1):
            d[i, j] = np.linalg.norm(a[i - 1] - b[j - 1]) + min(d[i - 1, j], d[i, j - 1], d[i - 1, j - 1])
    return float(d[-1, -1])


def _vertical_line_score(trace: list, gts: list, seg: np.ndarray, emb: str) -> float:
    """Score of a vertical-line prediction longer than every GT (what ``straight_forward`` is).

    * pixels: ``int(x * W), int(y * H)`` (truncation, no clipping);
    * the prediction (10 points) is longer than each GT (8 points): the GT is resampled, the prediction is kept,
      so none of the reference quirks Q1-Q3 applies;
    * penalty: Bresenham pixels of each consecutive vertex pair of a vertical line are all rows between the two
      vertices, both included (a shared vertex counts twice); each pays 0.8 x the class value when its distance
      to every GT raster pixel is > 35 px; the penalty is their mean;
    * cost = DTW + FDE + penalty per GT, Python ``min`` over the GTs.
    """
    h, w = seg.shape
    pred = np.array([[int(x * w), int(y * h)] for x, y in trace], dtype=np.float64)
    assert (pred[:, 0] == pred[0, 0]).all() and np.all(np.diff(pred[:, 1]) < 0)
    col = int(pred[0, 0])
    rows = np.concatenate([np.arange(int(a), int(b) - 1, -1) for a, b in zip(pred[:-1, 1], pred[1:, 1], strict=True)])
    value = {k: 0.8 * v[_EMB.index(emb)] for k, v in _RAW.items()}
    assert set(np.unique(seg).tolist()) <= set(value)
    costs = []
    for g in gts:
        g = np.asarray(g, dtype=np.float64)
        assert len(g) < len(pred)
        raster = _gt_raster(g, h, w)
        dist = np.sqrt(((raster[None, :, :] - np.stack([rows, np.full_like(rows, col)], axis=1)[:, None, :]) ** 2)
                       .sum(-1)).min(axis=1)
        pen = float(np.mean([value[int(seg[r, col])] if d > 35 else 0.0 for r, d in zip(rows, dist, strict=True)]))
        g_rs = _resample(g, len(pred))
        costs.append(_dtw(pred, g_rs) + float(np.linalg.norm(pred[-1] - g_rs[-1])) + pen)
    raw = costs[0]
    for c in costs[1:]:
        raw = c if c < raw else raw
    return (3234.75 - raw) / 3234.75 * 100


def test_bundled_navitrace_straight_forward_scores(bundled: dict) -> None:
    import pyarrow.parquet as pq

    table = pq.read_table(NAV / "data" / "validation-00000-of-00001.parquet").to_pylist()
    preds = {(r["sample_id"], r["embodiment"]): r["trace"]
             for r in map(json.loads, (NAV / "preds" / "straight_forward.jsonl").read_text().splitlines())}
    expected, groups = {}, {}
    for row in table:
        seg = np.asarray(row["segmentation_mask"], dtype=np.int64)
        assert seg.shape == (96, 128)
        for emb in row["embodiments"]:
            score = _vertical_line_score(preds[(row["sample_id"], emb)], row["ground_truth"][emb], seg, emb)
            expected[(row["sample_id"], emb)] = score
            for g in [f"embodiment: {emb}", *(f"category: {c}" for c in row["category"])]:
                groups.setdefault(g, []).append(score)
    assert len(expected) == 30  # 8 scenarios, 2-4 embodiments each
    result = bundled["results"][("navitrace", "straight_forward")]
    assert result["counts"] == {"n_samples": 30, "n_valid": 30, "n_invalid": 0, "n_missing": 0, "n_extra": 0,
                                "n_scenarios": 8, "n_gt_collision": None, "n_masked_steps": None}
    got = {(r["sample_id"], r["embodiment"]): float(r["score"]) for r in _per_sample(bundled["out"], result)}
    assert got.keys() == expected.keys()
    for key, score in expected.items():
        assert got[key] == pytest.approx(score, abs=1e-9), key
    overall = float(np.mean(list(expected.values())))
    s = result["summary"]
    assert s["overall"]["mean"] == pytest.approx(overall, abs=1e-9)
    for emb in _EMB:
        assert s["per_embodiment"][emb]["mean"] == pytest.approx(np.mean(groups[f"embodiment: {emb}"]), abs=1e-9)
    for name, stats in s["per_category"].items():
        assert stats["mean"] == pytest.approx(np.mean(groups[f"category: {name}"]), abs=1e-9)
        assert stats["n_rows"] == len(groups[f"category: {name}"])
    section = bundled["text"].split("navitrace (metric v1", 1)[1]
    header = next([c.strip() for c in ln.split("┃")[1:-1]] for ln in section.splitlines() if "┃ Group" in ln)
    col = header.index("straight_forward")
    overall_row = next(r for r in _table_rows(section) if r[0] == "Overall")
    assert overall_row[col:col + 2] == [f"{overall:.2f}", "30/0"]
