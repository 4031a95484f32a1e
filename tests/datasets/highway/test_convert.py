"""highway-env demonstrations: frames, texts, determinism across workers, eval bundle."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.core.records import Demonstration
from rbencore_nav.core.strict_json import iter_jsonl
from rbencore_nav.datasets.highway import texts
from rbencore_nav.datasets.highway.convert import generate_highway_demos, retrieve_experience, split_episodes
from rbencore_nav.datasets.highway.frames import ego_to_world, history_points, world_to_ego

pytest.importorskip("highway_env")


def test_world_to_ego_hand_literals_and_roundtrip():
    pts = np.array([[15.0, 8.0], [10.0, 0.0]])
    out = world_to_ego(pts, np.array([10.0, 4.0]), 0.0)
    np.testing.assert_allclose(out, [[4.0, 5.0], [-4.0, 0.0]])  # world +y (lane right) is ego +x
    rot = world_to_ego(np.array([[0.0, 1.0]]), np.zeros(2), np.pi / 2)  # road pointing to world +y
    np.testing.assert_allclose(rot, [[0.0, 1.0]], atol=1e-12)
    back = ego_to_world(out, np.array([10.0, 4.0]), 0.0)
    np.testing.assert_allclose(back, pts)
    assert pts[0, 0] == 15.0  # input untouched


def test_history_back_extrapolation_and_last_point():
    h0 = history_points([], [], np.array([100.0, 4.0]), np.array([20.0, 0.0]), 0.0)
    np.testing.assert_allclose(h0, [[0, -40], [0, -30], [0, -20], [0, -10]])
    past_p = [np.array([88.0, 4.0]), np.array([95.0, 5.0])]
    past_v = [np.array([14.0, 0.0]), np.array([14.0, 2.0])]
    h = history_points(past_p, past_v, np.array([100.0, 4.0]), np.array([10.0, 0.0]), 0.0)
    np.testing.assert_allclose(h[-1], [1.0, -5.0])  # the previous position, not "now"
    np.testing.assert_allclose(h[-2], [0.0, -12.0])
    np.testing.assert_allclose(h[0], [0.0, -26.0])  # 88 - 14 * 0.5 * 2 = 74 -> -26


def test_labels_and_context_text():
    assert texts.mission_goal(np.array([[0, 1]] * 5 + [[1.6, 30]])) == "CHANGE LANE RIGHT"
    assert texts.mission_goal(np.array([[0, 1]] * 5 + [[-1.6, 30]])) == "CHANGE LANE LEFT"
    assert texts.mission_goal(np.array([[0, 1]] * 5 + [[1.4, 30]])) == "KEEP LANE"
    assert texts.speed_label(20.0, 21.6) == "ACCELERATION"
    assert texts.speed_label(20.0, 18.4) == "DECELERATION"
    assert texts.speed_label(20.0, 21.4) == "CONSTANT SPEED"
    state = texts.EgoState(speed=20.0, yaw=0.0, yaw_rate=0.0, accel=0.5, steering=0.0)
    hist = np.array([[0.0, -40.0], [0.0, -30.0], [0.0, -20.0], [0.5, -9.0]])
    text = texts.context_text(state, hist)
    assert " - Velocity (vx,vy): (0.00,10.00)" in text
    assert " - Acceleration (ax,ay): (-1.00,-2.00)" in text  # (-0.5, 9) - (0.5, 11)
    assert "Historical Trajectory (last 2 seconds): [(0.0,-40.0), (0.0,-30.0), (0.0,-20.0), (0.5,-9.0)]" in text
    assert "Mission Goal" not in text
    names = [p.name for p in texts.HIGHWAY_PRIMITIVES]
    assert names[-1] == "Weather" and texts.WEATHER.tag == "<What is the weather like?>"


def test_retrieve_experience_excludes_same_episode_and_breaks_ties_first():
    feats = np.zeros((4, 10))
    feats[:, 0] = [10.0, 10.0, 11.0, 11.0]
    episodes = np.array([0, 0, 1, 2])
    idx, d2 = retrieve_experience(feats, episodes, pool=np.array([0, 1, 2, 3]))
    assert idx.tolist() == [2, 2, 3, 2]  # never its own episode; ties (0 -> 2 or 3) -> first pool entry
    np.testing.assert_allclose(d2, [0.25, 0.25, 0.0, 0.0])
    idx, _ = retrieve_experience(feats, episodes, pool=np.array([0, 1]))
    assert idx.tolist() == [-1, -1, 0, 0]
    assert [e for e, v in split_episodes(5, 0.2).items() if v == 'dev'] == [4]
    assert [e for e, v in split_episodes(3, 0.5).items() if v == 'dev'] == [1, 2]


def test_lane_change_right_shows_positive_x():
    from rbencore_nav.datasets.highway import env as henv
    from rbencore_nav.datasets.highway.recorder import EpisodeRecord, ego_arrays, ego_future, others_array

    cfg = henv.resolve_config(henv.DATA_CONFIG, {"vehicles_count": 1, "initial_lane_id": 0})
    env = henv.make_env(henv.DEFAULT_ENV_ID, cfg, render=False)
    env.reset(seed=3)
    ego = henv.install_expert(env, 25.0, 1.5)
    ego.enable_lane_change = False
    ego.target_lane_index = (ego.lane_index[0], ego.lane_index[1], ego.lane_index[2] + 1)  # the lane to the right
    ego_log, others = [], []
    for _ in range(7):
        ego_log.append(ego_arrays(ego, henv.road_heading(ego)))
        others.append(others_array(env))
        env.step(None)
    rec = EpisodeRecord(0, np.asarray(ego_log), np.stack(others), 3, ego.LENGTH, ego.WIDTH, 0)
    fut = ego_future(rec, 0)
    assert fut[-1, 0] > 3.0 and fut[-1, 1] > 30.0
    assert texts.mission_goal(fut) == "CHANGE LANE RIGHT"
    env.close()


def _digest(folder: Path) -> dict[str, str]:
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.suffix in (".jsonl", ".png"):
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("hw")
    reports = {w: generate_highway_demos(base / f"w{w}", n_episodes=3, steps_per_episode=6, seed=7, workers=w)
               for w in (1, 2)}
    return base, reports


def test_byte_identical_for_1_and_2_workers(runs):
    base, reports = runs
    d1, d2 = _digest(base / "w1"), _digest(base / "w2")
    assert len(d1) == 4 + 18 and d1 == d2
    assert reports[1].label_distribution == reports[2].label_distribution
    # 3 episodes at dev fraction 0.2: round(0.6) = 1 dev episode (no test), so both runs write an eval bundle
    assert reports[1].n_dev == reports[2].n_dev == 6 and reports[1].n_test == 0
    assert reports[1].split_episodes == {"train": 2, "dev": 1, "test": 0} and reports[1].bundle and reports[2].bundle
    with np.load(Path(reports[1].bundle) / "planning_gt.npz") as z1, \
            np.load(Path(reports[2].bundle) / "planning_gt.npz") as z2:
        assert z1.files == z2.files and len(z1["tokens"]) == 6
        for k in z1.files:
            np.testing.assert_array_equal(z1[k], z2[k])


def test_demos_content(runs):
    base, report = runs[0], runs[1][1]
    rows = [r for _, r in iter_jsonl(base / "w1" / "demos.jsonl")]
    assert len(rows) == report.n_demos == report.n_train + report.n_dev + report.n_test and report.n_dev == 6
    names = {p.name for p in texts.HIGHWAY_PRIMITIVES}
    for row in rows:
        demo = Demonstration.from_dict(row)
        assert demo.action.shape == (6, 2) and demo.action[-1, 1] > 10.0
        assert set(demo.primitives) == names and all(demo.primitives[n].strip() for n in names)
        ctx = demo.context.text
        assert "Mission Goal" not in ctx and "KEEP LANE" not in ctx and "CHANGE LANE" not in ctx
        # the context carries the perception block the primitives about other cars are computed from
        assert "*****Perception:*****" in ctx and "\nLane " in ctx
        assert demo.primitives["Mission Goal"] in texts.GOALS
        assert (base / "w1" / demo.context.images[0]).is_file()
        assert demo.meta["episode"] != int(demo.meta["experience_from"].split("-e")[1][:5])
    report_json = json.loads((base / "w1" / "report.json").read_text())
    assert report_json["env"]["versions"]["highway-env"] and report_json["label_distribution"]["mission_goal"]


def test_eval_bundle_loads_and_gt_replay_is_perfect(runs, tmp_path):
    from rbencore_nav.cli.main import main
    from rbencore_nav.evaluation.reference_files import load_planning_gt

    base, report = runs[0], runs[1][1]
    gt = load_planning_gt(report.bundle)
    val = [Demonstration.from_dict(r) for _, r in iter_jsonl(base / "w1" / "dev.jsonl")]
    assert list(gt.tokens) == [d.id for d in val]
    np.testing.assert_allclose(gt.traj, np.stack([d.action for d in val]))
    assert gt.occ.any() and gt.occ.max() == 1  # other cars rasterised, no 255 frames
    preds = tmp_path / "preds.json"
    preds.write_text(json.dumps({d.id: d.action.tolist() for d in val}))
    rc = main(["eval", "--metric", "uniad", "--metric", "stp3", "--gt", report.bundle, "--pred", str(preds),
               "--out", str(tmp_path / "res")])
    assert rc == 0
    results = json.loads((tmp_path / "res" / "summary.json").read_text())["results"]
    assert {r["metric"] for r in results} == {"uniad", "stp3"}
    for r in results:
        assert r["counts"]["n_valid"] == len(val) and r["counts"]["n_gt_collision"] == 0
        assert r["summary"]["l2"]["avg"] == 0.0 and r["summary"]["collision"]["avg"] == 0.0


def test_split_episodes_by_fraction():
    s = split_episodes(10, 0.2, 0.3)
    assert [s[e] for e in range(10)] == ["train"] * 5 + ["dev"] * 2 + ["test"] * 3
    assert set(split_episodes(3, 0.1, 0.0).values()) == {"train", "dev"}  # a positive fraction gets one episode
    with pytest.raises(ValueError, match="record at least 3 episodes"):
        split_episodes(2, 0.5, 0.5)


def test_perception_block_and_restatement():
    scene = texts.SceneView(lane=1, n_lanes=3, cars=np.array([
        [0.2, 23.4, 21.0, 1], [0.0, 50.0, 30.0, 1],   # ego lane: the nearer one ahead is listed
        [-4.0, 12.0, 25.4, 0], [-4.1, -9.0, 27.0, 0],  # left lane ahead and behind
        [4.0, -40.0, 20.0, 2],                         # right lane, behind but beyond 30 m: not listed
        [0.0, -5.0, 20.0, 1]]))                        # ego lane behind: never listed
    block = texts.perception_context_text(scene)
    assert block.splitlines() == ["*****Perception:*****", "Lane 2 of 3", " - same lane ahead: (0,23), 21 m/s",
                                  " - left lane ahead: (-4,12), 25 m/s", " - left lane behind: (-4,-9), 27 m/s"]
    assert texts.perception_text(scene) == "Lane 2 of 3; 3 cars listed; nearest: left lane behind at (-4,-9)"
    empty = texts.SceneView(lane=0, n_lanes=2, cars=np.zeros((0, 4)))
    assert texts.perception_context_text(empty).endswith(" - no car nearby")
    assert set(texts.PRIMITIVE_ROLES) == {p.name for p in texts.HIGHWAY_PRIMITIVES}
