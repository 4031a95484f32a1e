"""``rbencore-nav convert nuscenes`` end to end, in-process."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.cli.main import main
from rbencore_nav.core.paths import safe_file_name
from rbencore_nav.core.strict_json import iter_jsonl
from rbencore_nav.datasets.nuscenes.samples import make_nuscenes_samples


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    return make_nuscenes_samples(tmp_path_factory.mktemp("nusc"), n_train=3, n_val=4, seed=1)


def test_convert_nuscenes_end_to_end(samples, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["convert", "nuscenes", "--annotations", str(samples.val), "--split-file", str(samples.split),
               "--split", "val", "--images-dir", str(samples.images), "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "converted: 4" in text and "Collidable Objects" in text and "eval bundle:" in text
    rows = [r for _, r in iter_jsonl(out / "demos.jsonl")]
    assert [r["id"] for r in rows] == list(samples.val_tokens)
    report = json.loads((out / "report.json").read_text())
    assert report["n_converted"] == 4 and report["config"]["split"] == "val"
    assert (out / "eval_bundle" / "planning_gt.npz").is_file()


def test_json_report_and_limit(samples, tmp_path, capsys):
    rc = main(["convert", "nuscenes", "--annotations", str(samples.train), "--out", str(tmp_path), "--limit", "2",
               "--seed", "3", "--json"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_selected"] == 2 and report["config"]["seed"] == 3 and report["images"]["source"] == "none"


def _bad_file(samples, tmp_path):
    records = json.loads(samples.val.read_text())
    records[1]["planning_target"] = "Planned Trajectory:\n[(0.0,1.0)]"
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(records))
    return path, records[1]["token"]


def test_malformed_record_fails_with_token_and_field(samples, tmp_path, capsys):
    path, token = _bad_file(samples, tmp_path)
    rc = main(["convert", "nuscenes", "--annotations", str(path), "--out", str(tmp_path / "o")])
    assert rc == 2
    msg = capsys.readouterr().err  # errors go to stderr (exit-code contract)
    last = msg.splitlines()[-1]  # a warning (no images) may come first; the error is the last line
    assert last.startswith("rbencore-nav convert nuscenes: error: ") and str(path) in last
    assert token in msg and "planning_target" in msg and "expected 6 points, got 1" in msg


def test_skip_invalid_threshold(samples, tmp_path, capsys):
    path, token = _bad_file(samples, tmp_path)
    args = ["convert", "nuscenes", "--annotations", str(path), "--out", str(tmp_path / "o"), "--skip-invalid"]
    assert main(args) == 1  # 1 of 4 skipped > 5 %
    assert f"skipped {token} [planning_target]" in capsys.readouterr().out
    assert main([*args, "--max-invalid-frac", "0.5"]) == 0
    assert len(list(iter_jsonl(tmp_path / "o" / "demos.jsonl"))) == 3


def test_help_and_missing_source(capsys):
    for argv in (["convert", "--help"], ["convert", "nuscenes", "--help"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0
    assert "--annotations" in capsys.readouterr().out
    assert main(["convert"]) == 2


# ------------------------------------------------------------------------- numbers on the bundled val file

BUNDLED = Path(__file__).resolve().parents[2] / "rbencore_nav" / "data" / "samples" / "nuscenes"
# The paper's App. D example trajectory (val record 0 of the bundled samples), typed from the paper.
PAPER_PLAN = [[0.05, 4.55], [0.09, 9.14], [0.12, 12.84], [0.19, 17.51], [0.22, 22.14], [0.25, 26.6]]


def test_convert_bundled_val_counts_and_fields(tmp_path, capsys):
    raw = json.loads((BUNDLED / "data_samples_val.json").read_text())
    out = tmp_path / "out"
    rc = main(["convert", "nuscenes", "--annotations", str(BUNDLED / "data_samples_val.json"), "--split-file",
               str(BUNDLED / "split.json"), "--split", "val", "--images-dir", str(BUNDLED / "images"),
               "--out", str(out), "--json"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    # counts read off the raw annotations: 8 records, chain_of_thoughts null in 1, experiences null in 2
    n_cot = sum(r.get("chain_of_thoughts") is not None for r in raw)
    n_exp = sum(r.get("experiences") is not None for r in raw)
    assert (len(raw), n_cot, n_exp) == (8, 7, 6)
    assert (report["n_records"], report["n_selected"], report["n_converted"], report["n_skipped"]) == (8, 8, 8, 0)
    prim = report["primitives"]
    assert (prim["Collidable Objects"]["present"], prim["Driving Plan"]["present"]) == (n_cot, n_cot)
    assert (prim["Experience"]["present"], prim["Experience"]["absent"]) == (n_exp, 8 - n_exp)
    assert prim["Experience"]["absent_tokens"] == [r["token"] for r in raw if r.get("experiences") is None]
    assert report["images"] == {"source": "images_dir", "found": 8}
    rows = [r for _, r in iter_jsonl(out / "demos.jsonl")]
    assert [r["id"] for r in rows] == [r["token"] for r in raw]
    first = rows[0]
    assert first["action"] == PAPER_PLAN
    assert first["primitives"]["Mission Goal"] == "FORWARD"  # final x = 0.25 m: |x| < 2 m
    assert first["primitives"]["Driving Plan"] == "STOP"  # the paper example's plan
    image = first["context"]["images"][0]  # placed inside --out under the token's one-to-one name
    assert image == f"images/{safe_file_name(raw[0]['token'], '.jpg')}"
    assert (out / image).read_bytes() == (BUNDLED / "images" / f"{raw[0]['token']}.jpg").read_bytes()
    for r, demo in zip(raw, rows, strict=True):  # action = ego_fut_traj without the current (0, 0)
        np.testing.assert_allclose(demo["action"], np.asarray(r["ego_fut_traj"])[1:], atol=0)


# ----------------------------------------------------------------- a hand-placed box through the converter


def _frames() -> list[list[dict]]:
    """7 frames (now + 6 future) of three hand-placed boxes.

    * car, heading +y (yaw = pi/2), 2 m wide, 4 m long, centre (-5.1, 12.3 + k) m in frame k: corners
      x = -6.1 / -4.1, y = 10.3 + k / 14.3 + k (vertices off the integer grid: the rounding rule matters);
    * pedestrian, 1.5 x 1.5 m at (3, 20) m: corners x = 2.25 / 3.75, y = 19.25 / 20.75, all on half cells
      (round half to even matters); stp3 class set only;
    * truck along +x (yaw = 0), 6 m long, 2 m wide at (48, 0) m: x = 45 / 51 (beyond the +50 m edge), y = -1 / 1.
    """
    return [[{"name": "vehicle.car", "x": -5.1, "y": 12.3 + k, "w": 2.0, "l": 4.0, "yaw": math.pi / 2},
             {"name": "human.pedestrian.adult", "x": 3.0, "y": 20.0, "w": 1.5, "l": 1.5, "yaw": 0.0},
             {"name": "vehicle.truck", "x": 48.0, "y": 0.0, "w": 2.0, "l": 6.0, "yaw": 0.0}] for k in range(7)]


def _hand_cells(k: int, with_pedestrian: bool) -> set[tuple[int, int]]:
    """Occupied (row, col) cells of frame k, by hand from the grid convention.

    Grid (UniAD occflow; docs/metrics.md): x, y in [-50, 50) m, 0.5 m cells, 200 x 200, first cell
    centre -49.75 m, ``[row = y index, col = x index]``. A corner c becomes the integer vertex
    round((c + 50) / 0.5) (round half to even); the polygon on those vertices is filled including its boundary,
    clipped to the grid.
    * car: cols round(87.8) = 88 .. round(91.8) = 92; rows round(120.6 + 2k) = 121 + 2k .. round(128.6 + 2k)
      = 129 + 2k -> 9 x 5 = 45 cells;
    * pedestrian: cols round(104.5) = 104 .. round(107.5) = 108, rows round(138.5) = 138 .. round(141.5) = 142
      -> 5 x 5 = 25 cells (half up would give 105 / 139, a floor 107 / 141);
    * truck: cols 190 .. 202, clipped to 190 .. 199; rows 98 .. 102 -> 5 x 10 = 50 cells.
    """
    cells = {(r, c) for r in range(121 + 2 * k, 130 + 2 * k) for c in range(88, 93)}
    cells |= {(r, c) for r in range(98, 103) for c in range(190, 200)}
    if with_pedestrian:
        cells |= {(r, c) for r in range(138, 143) for c in range(104, 109)}
    return cells


def _cells(frame: np.ndarray) -> set[tuple[int, int]]:
    assert set(np.unique(frame).tolist()) <= {0, 1}
    return set(map(tuple, np.argwhere(frame == 1).tolist()))


def test_convert_rasterises_a_hand_placed_box(tmp_path):
    record = json.loads((BUNDLED / "data_samples_val.json").read_text())[0]  # the paper example, no objects
    record["gt_boxes"] = _frames()
    (tmp_path / "ann.json").write_text(json.dumps([record]))
    assert main(["convert", "nuscenes", "--annotations", str(tmp_path / "ann.json"), "--out", str(tmp_path / "o"),
                 "--json"]) == 0
    with np.load(tmp_path / "o" / "eval_bundle" / "planning_gt.npz") as z:
        assert z["tokens"].tolist() == [record["token"]]
        occ, occ3 = z["occ"][0], z["occ_stp3"][0]
    assert occ.shape == occ3.shape == (6, 200, 200)
    for t in range(6):  # bundle step t = annotation frame t + 1
        assert _cells(occ[t]) == _hand_cells(t + 1, with_pedestrian=False), t
        assert _cells(occ3[t]) == _hand_cells(t + 1, with_pedestrian=True), t
    assert [len(_cells(occ[t])) for t in range(6)] == [95] * 6  # 45 + 50


@pytest.fixture
def hostile(samples, tmp_path):
    """Annotations whose tokens escape --images-dir: ``../outside/evil``, an absolute path, and a token whose
    ``<token>.jpg`` is a symlink pointing out; the fourth record is ordinary."""
    import os
    import shutil

    from rbencore_nav.datasets.nuscenes.convert import load_annotations

    images, outside = tmp_path / "images", tmp_path / "outside"
    shutil.copytree(samples.images, images)
    outside.mkdir()
    (outside / "evil.jpg").write_bytes(b"not for you")
    records = load_annotations(samples.val)
    records[0]["token"] = "../outside/evil"
    records[1]["token"] = str(outside / "evil")
    (images / f"{records[2]['token']}.jpg").unlink()
    os.symlink(outside / "evil.jpg", images / f"{records[2]['token']}.jpg")
    ann = tmp_path / "ann.json"
    ann.write_text(json.dumps(records))
    return ann, images, records


def test_tokens_escaping_the_images_dir_are_refused(hostile, tmp_path, capsys):
    ann, images, records = hostile
    argv = ["convert", "nuscenes", "--annotations", str(ann), "--images-dir", str(images)]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert f"{ann}: record '../outside/evil': field 'image': ../outside/evil.jpg resolves to " in err
    assert "outside" in err and "--allow-external-paths" in err
    assert main([*argv, "--out", str(tmp_path / "b"), "--skip-invalid", "--max-invalid-frac", "1"]) == 0
    report = json.loads((tmp_path / "b" / "report.json").read_text())
    assert [(s["token"], s["field"]) for s in report["skipped"]] == [(r["token"], "image") for r in records[:3]]
    assert report["n_converted"] == len(records) - 3
    out = tmp_path / "c"
    assert main([*argv, "--out", str(out), "--allow-external-paths"]) == 0
    rows = [r for _, r in iter_jsonl(out / "demos.jsonl")]
    assert len(rows) == len(records)
    for r in rows:  # every image lies inside --out, so the demonstrations load without the flag
        assert (out / r["context"]["images"][0]).resolve().is_relative_to(out.resolve())
    assert (out / rows[0]["context"]["images"][0]).read_bytes() == b"not for you"
