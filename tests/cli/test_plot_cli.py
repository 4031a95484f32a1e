"""``rbencore-nav plot`` end to end: PNG resolution, titles, legends, collision marks and scores as drawn.

Each figure is inspected just before ``plot`` writes it (a spy on ``plot_cmd._save``); the PNG on disk is read
back with PIL: every figure is written at the one ``viz.style.DPI`` (cropped to its content) next to a PDF.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from PIL import Image

from rbencore_nav.cli.main import main
from rbencore_nav.evaluation.gt_bundle import save_planning_bundle
from rbencore_nav.viz import style

REPO = Path(__file__).resolve().parents[2]

COLLISION_RGB = to_rgb(style.COLLISION_COLOR)


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> list[dict]:
    """What each saved figure shows: per axes its title, legend texts, collision-mark offsets, lines, images."""
    from rbencore_nav.cli import plot_cmd

    seen: list[dict] = []
    save = plot_cmd._save

    def spy(fig, path):
        axes = []
        for ax in fig.axes:
            if not ax.get_visible() or not ax.get_title():  # hidden panels, colour bars
                continue
            legend = ax.get_legend() or (fig.legends[0] if fig.legends else None)
            marks = [c.get_offsets().tolist() for c in ax.collections
                     if len(c.get_offsets()) and len(c.get_facecolor())
                     and np.allclose(c.get_facecolor()[0][:3], COLLISION_RGB)]
            axes.append({"title": ax.get_title(), "legend": [t.get_text() for t in legend.get_texts()] if legend
                         else [], "marks": marks, "lines": {ln.get_label(): ln.get_xydata().tolist()
                                                             for ln in ax.get_lines()},
                         "images": [im.get_array() for im in ax.get_images()]})
        seen.append({"name": path.name, "axes": axes})
        return save(fig, path)

    monkeypatch.setattr(plot_cmd, "_save", spy)
    return seen


def _png_dpi(path) -> int:
    with Image.open(path) as im:
        assert path.with_suffix(".pdf").read_bytes()[:4] == b"%PDF"
        return round(im.info["dpi"][0])


def _bundle(tmp_path):
    """Three tokens; a box on rows 110..113, cols 96..103 (x in [-2, 2), y in [5, 7) m) in every frame.

    GT: x = 10 m, y = 1..6 m (footprint cols trunc(98..101 + 20) = 118..121: clear of the box).
    Prediction m: x = 0, y = 1..6 m. Its footprint rows trunc(97..104 + 2y) are 99..106, 101..108, 103..110,
    105..112, 107..114, 109..116 and cols 98..101: it first reaches row 110 at y = 3, so steps 2, 3, 4, 5 collide
    (counted: the GT is clear) -> red marks at (0, 3), (0, 4), (0, 5), (0, 6).
    """
    occ = np.zeros((3, 6, 200, 200), np.uint8)
    occ[:, :, 110:114, 96:104] = 1
    steps = np.arange(1, 7, dtype=float)
    gt = np.tile(np.stack([np.full(6, 10.0), steps], axis=1), (3, 1, 1))
    save_planning_bundle(tmp_path / "gt", ["t0", "t1", "t2"], gt, np.ones((3, 6, 2), np.uint8), occ)
    pred = np.stack([np.zeros(6), steps], axis=1)
    (tmp_path / "p.json").write_text(json.dumps({f"t{i}": pred.tolist() for i in range(3)}))
    return tmp_path / "gt"


def test_plot_bev_per_token_and_grid(tmp_path, capsys, figures):
    gt = _bundle(tmp_path)
    rc = main(["plot", "bev", "--gt", str(gt), "--pred", f"m={tmp_path / 'p.json'}", "--first", "2",
               "--out", str(tmp_path / "out")])
    assert rc == 0
    assert sorted(p.name for p in (tmp_path / "out").glob("*.png")) == ["t0.png", "t1.png"]
    assert [f["name"] for f in figures] == ["t0.png", "t1.png"]
    for fig, token in zip(figures, ("t0", "t1"), strict=True):
        assert _png_dpi(tmp_path / "out" / f"{token}.png") == style.DPI
        (ax,) = fig["axes"]
        # m: x = 0 vs GT x = 10 at every step -> mean L2 10.00 m; 4 colliding steps
        i = int(token[1])
        assert ax["title"] == f"sample {i + 1} of 3, token {token}\nm: L2 10.00 m, collision 4/6 steps"
        assert ax["legend"] == ["GT", "m", "collision: m", "obstacles (by time step)"]
        assert ax["marks"] == [[[0.0, 3.0], [0.0, 4.0], [0.0, 5.0], [0.0, 6.0]]]
        assert ax["lines"]["m"] == [[0.0, 0.0]] + [[0.0, y] for y in range(1, 7)]  # drawn from the origin
    assert capsys.readouterr().out.count("wrote ") == 4  # PNG + PDF each
    figures.clear()
    assert main(["plot", "bev", "--gt", str(gt), "--pred", f"m={tmp_path / 'p.json'}", "--tokens", "t2,t0",
                 "--grid", "--out", str(tmp_path / "grid")]) == 0
    assert _png_dpi(tmp_path / "grid" / "bev_grid.png") == style.DPI
    (fig,) = figures
    assert [a["title"].split("\n")[0] for a in fig["axes"]] == ["sample 3 of 3, token t2", "sample 1 of 3, token t0"]
    assert fig["axes"][0]["legend"] == ["GT", "m", "collision: m", "obstacles (by time step)"]  # one figure legend
    assert all(a["marks"] == [[[0.0, 3.0], [0.0, 4.0], [0.0, 5.0], [0.0, 6.0]]] for a in fig["axes"])
    assert main(["plot", "bev", "--gt", str(gt), "--tokens", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "tokens not in the GT: ['nope']" in capsys.readouterr().err


def test_plot_bev_without_collisions_has_no_marks(tmp_path, figures):
    gt = _bundle(tmp_path)
    (tmp_path / "replay.json").write_text(json.dumps({f"t{i}": [[10.0, y] for y in range(1, 7)] for i in range(3)}))
    assert main(["plot", "bev", "--gt", str(gt), "--pred", f"replay={tmp_path / 'replay.json'}", "--tokens", "t1",
                 "--out", str(tmp_path / "out")]) == 0
    (ax,) = figures[0]["axes"]
    assert ax["legend"] == ["GT", "replay", "obstacles (by time step)"] and ax["marks"] == []
    assert ax["title"] == "sample 2 of 3, token t1\nreplay: L2 0.00 m, collision 0/6 steps"


def test_plot_bev_with_the_front_camera_of_the_bundled_sample(tmp_path, cli, figures):
    """The shipped sample's camera (f 32 px, principal point (32, 14.4), 1.5 m above the ground): the GT drawn on
    the image is u = 32 + 32 x / y, v = 14.4 + 48 / y of its waypoints, beside the BEV."""
    from rbencore_nav.evaluation.reference_files import load_planning_gt

    sample = REPO / "rbencore_nav" / "data" / "samples" / "nuscenes"
    args = ["plot", "bev", "--gt", sample / "eval_bundle", "--first", "2", "--annotations",
            sample / "data_samples_val.json", "--pred", f"noisy={sample / 'preds' / 'noisy_gt.json'}"]
    res = cli(*args, "--out", tmp_path / "out")
    assert res.rc == 0, res.err
    assert "front camera: 2 of 2 tokens; 0 of 24 projected waypoints behind the camera" in res.err
    gt = load_planning_gt(sample / "eval_bundle")
    for fig, traj in zip(figures, gt.traj[:2], strict=True):
        camera, bev = fig["axes"]
        assert camera["title"].startswith("front camera (64 x 32 px)") and len(camera["images"]) == 1
        assert np.allclose(camera["lines"]["GT"], np.column_stack([32 + 32 * traj[:, 0] / traj[:, 1],
                                                                   14.4 + 48 / traj[:, 1]]))
        assert set(camera["lines"]) == {"GT", "noisy"} and bev["title"].startswith("sample ")
        assert bev["legend"][:2] == ["GT", "noisy"]
    assert cli(*args, "--grid", "--out", tmp_path / "g").rc == 2
    records = json.loads((sample / "data_samples_val.json").read_text())
    records[0]["calibrated_sensor"]["CAM_FRONT"]["rotation"] = [2.0, 0, 0, 0]
    (tmp_path / "bad.json").write_text(json.dumps(records))
    res = cli(*args[:6], "--annotations", tmp_path / "bad.json", "--images-dir", sample / "images",
              "--out", tmp_path / "bad")
    assert res.rc == 2 and f"record {records[0]['token']!r}: field calibrated_sensor.CAM_FRONT.rotation: not a " \
                          "unit quaternion" in res.err and "Traceback" not in res.err


def test_plot_navitrace_hand_scored(hand_navitrace, tmp_path, capsys, figures):
    h = hand_navitrace
    rc = main(["plot", "navitrace", "--gt", str(h.root), "--pred", f"m={h.pred}", "--pred", f"txt={h.text_pred}",
               "--penalty-mask", "--out", str(tmp_path / "out")])
    assert rc == 0
    assert sorted(p.name for p in (tmp_path / "out").glob("*.png")) == ["hand_000_Bicycle.png", "hand_000_Human.png"]
    by_name = {f["name"]: f["axes"][0] for f in figures}
    mask_label = "penalty mask (darker: higher off-path cost), max 320"
    for emb, legend in (("Human", ["GT 0", "GT 1", "start", "goal (end of GT 0)", "m", "txt", mask_label]),
                        ("Bicycle", ["GT", "start", "goal", "m", "txt", mask_label])):
        assert _png_dpi(tmp_path / "out" / f"hand_000_{emb}.png") == style.DPI
        ax = by_name[f"hand_000_{emb}.png"]
        score = f"{h.score(emb):.2f}"  # Human 89.95, Bicycle 90.27 (conftest: derived by hand)
        assert ax["title"].startswith(f"hand_000 / {emb}\nnavitrace score (0-100, higher is better): "
                                      f"m {score}, txt {score}")
        assert ax["legend"] == legend
        assert ax["lines"]["m"] == ax["lines"]["txt"] == [[90.0, 70.0], [90.0, 40.0], [90.0, 10.0]]
    # Human's penalty mask of GT #1 (x = 10): Road (rows 40..79) pays 0.8 x 400 = 320 beyond 35 px, the
    # Sidewalk (rows 0..39) costs a Human 0, so only Road pixels are shaded and all at 320.
    image, mask = by_name["hand_000_Human.png"]["images"]  # the mask as RGBA: alpha > 0 where penalised
    shaded = np.asarray(mask)[..., 3] > 0
    assert image.shape == (80, 100, 3) and not shaded[:40].any()
    # every shaded pixel costs the image's largest penalty (320): the most opaque shade
    assert set(np.unique(np.asarray(mask)[..., 3][shaded]).tolist()) == {style.NAVITRACE_PENALTY_ALPHA[1]}
    # distance from the GT raster (column 10, rows 10..70) is > 35 px on row 40 from column 46 on
    assert shaded[40].tolist() == [False] * 46 + [True] * 54
    assert capsys.readouterr().out.count("wrote ") == 4
    assert main(["plot", "navitrace", "--gt", str(h.root), "--sample-ids", "missing-id",
                 "--out", str(tmp_path / "o2")]) == 2
    assert f"samples not found in {h.root}: ['missing-id']" in capsys.readouterr().err


def _study(tmp_path):
    """A hand-built ablation.json of a K study (2 K x 2 seeds) and the refine/warmstart folders of one run."""
    cells = []
    for seed in (0, 1):
        for k in (1, 2):
            cells.append({"value": k, "seed": seed, "k": k, "d": 0.5, "cell": f"K{k}_s{seed}",
                          "metrics": {"uniad.l2.avg": 1.0 + k, "uniad.collision.avg": 2.0 / k},
                          "units": {"uniad.l2.avg": "m", "uniad.collision.avg": "percent"},
                          "refined_freq": {"A": 0.5, "B": 0.2}, "candidate_freq": {"A": 0.5, "B": 0.5},
                          "n_refined": 8, "n_candidates": 8 * k, "warm_keep_rate": {"A": 0.5, "B": 0.5},
                          "n_warm_traces": 16})
    study = {"param": "refine.k", "column": "K", "presets": ["uniad"], "cells": cells,
             "baselines": {"No reasoning": {"metrics": {"uniad.l2.avg": 2.5, "uniad.collision.avg": 1.0}}},
             "fit": None}
    (tmp_path / "study").mkdir()
    (tmp_path / "study" / "ablation.json").write_text(json.dumps(study))
    run = tmp_path / "run"
    (run / "refine").mkdir(parents=True)
    (run / "warmstart").mkdir()
    stats = {"n_demos": 8, "n_candidates": 32, "primitives": [{"name": "A", "freq_refined": 0.75,
                                                               "freq_candidates": 0.5}]}
    (run / "refine" / "stage.json").write_text(json.dumps({"stage": "refine", "k": 4, "warmstart_rate": 0.7,
                                                           "primitive_stats": stats, "config": {}}))
    (run / "warmstart" / "stage.json").write_text(json.dumps({"keep_rate": {"A": 0.69}, "n_traces": 32}))
    return tmp_path / "study", run


def test_plot_study_and_refined(tmp_path, cli):
    study, run = _study(tmp_path)
    res = cli("plot", "study", study, "--out", tmp_path / "figs")
    assert res.rc == 0, res.err
    assert sorted(p.name for p in (tmp_path / "figs").glob("*.png")) == [
        "metrics_vs_K.png", "primitive_freq_vs_K.png", "refined_distribution.png"]  # no fit: no k_scaling.png
    assert res.out.count("wrote ") == 6  # PNG + PDF each
    res = cli("plot", "refined", "--run", f"highway={run}", "--run", f"again={run / 'refine'}",
              "--out", tmp_path / "refined")
    assert res.rc == 0 and (tmp_path / "refined" / "refined_distribution.png").stat().st_size > 1000
    assert (tmp_path / "refined" / "refined_distribution.pdf").is_file()
    res = cli("plot", "refined", "--run", f"highway={run}", "--out", tmp_path / "refined.png")
    assert res.rc == 2 and "is a folder" in res.err  # --out is always a folder
    from rbencore_nav.cli.plot_cmd import refined_run

    r = refined_run("highway", run)
    assert (r.k, r.d, r.n, r.freq, r.warm_rate, r.n_warm) == (4, 0.3, 8, {"A": 0.75}, {"A": 0.69}, 32)
    assert refined_run("x", run / "refine") == r.__class__("x", *list(r.__dict__.values())[1:])  # same run
    res = cli("plot", "study", tmp_path / "nothing")
    assert res.rc == 2 and "ablation.json: not found" in res.err
