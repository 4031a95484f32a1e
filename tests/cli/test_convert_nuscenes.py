"""``rbencore-nav convert nuscenes`` end to end, in-process."""

from __future__ import annotations

import json

import pytest

from rbencore_nav.cli.main import main
from rbencore_nav.datasets.records import read_jsonl
from rbencore_nav.datasets.samples_nuscenes import make_nuscenes_samples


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
    rows = list(read_jsonl(out / "demos.jsonl"))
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
    assert msg.startswith("rbencore-nav convert nuscenes: error: ") and str(path) in msg
    assert token in msg and "planning_target" in msg and "expected 6 points, got 1" in msg


def test_skip_invalid_threshold(samples, tmp_path, capsys):
    path, token = _bad_file(samples, tmp_path)
    args = ["convert", "nuscenes", "--annotations", str(path), "--out", str(tmp_path / "o"), "--skip-invalid"]
    assert main(args) == 1  # 1 of 4 skipped > 5 %
    assert f"skipped {token} [planning_target]" in capsys.readouterr().out
    assert main([*args, "--max-invalid-fraction", "0.5"]) == 0
    assert len(list(read_jsonl(tmp_path / "o" / "demos.jsonl"))) == 3


def test_help_and_missing_source(capsys):
    for argv in (["convert", "--help"], ["convert", "nuscenes", "--help"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0
    assert "--annotations" in capsys.readouterr().out
    assert main(["convert"]) == 2
