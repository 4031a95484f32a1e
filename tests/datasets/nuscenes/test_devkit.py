"""``convert nuscenes --dataroot`` through the real nuscenes-devkit on a tiny dataroot (tests/datasets/nuscenes/nuscenes_dataroot.py).

The devkit pins numpy < 2, so it lives in its own environment (``make devkit-venv`` builds ``.venv-devkit``, which
sees the main environment's packages and adds the devkit installed without dependencies). The conversion runs in
that interpreter (``RBENCORE_DEVKIT_PYTHON``; the current one when it imports the devkit itself). The test skips
only when neither is available; ``.ci/run`` sets the variable, and a set variable whose interpreter cannot import the
devkit fails the test.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[3]
ENV_VAR = "RBENCORE_DEVKIT_PYTHON"


def _factory():
    spec = importlib.util.spec_from_file_location("nuscenes_dataroot", Path(__file__).with_name("nuscenes_dataroot.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("nuscenes_dataroot", mod)  # its dataclass needs the module registered
    spec.loader.exec_module(mod)
    return mod


def devkit_python() -> str:
    """The interpreter that runs the devkit; skips when none is configured, fails when a configured one is broken."""
    exe = os.environ.get(ENV_VAR)
    if not exe:
        if importlib.util.find_spec("nuscenes") is not None:
            return sys.executable
        pytest.skip(f"nuscenes-devkit not installed here; `make devkit-venv` and {ENV_VAR}=.venv-devkit/bin/python "
                    "run this test (CI does)")
    try:
        probe = subprocess.run([exe, "-c", "from nuscenes.nuscenes import NuScenes; "
                                "from nuscenes.eval.common.utils import quaternion_yaw"], capture_output=True, text=True)
    except OSError as exc:
        pytest.fail(f"{ENV_VAR}={exe} cannot be run: {exc}")
    if probe.returncode != 0:
        pytest.fail(f"{ENV_VAR}={exe} cannot import nuscenes-devkit: {probe.stderr[-1500:]}")
    return exe


def _record(token: str, i: int) -> dict:
    fut = [(0.1 * (i % 3) * k, 2.5 * k) for k in range(1, 7)]
    return {"token": token, "ego": "*****Ego States:*****\nCurrent State:\n - Velocity (vx,vy): (0.00,2.50)\n"
                                   "Mission Goal: FORWARD\n",
            "planning_target": "Planned Trajectory:\n[" + ", ".join(f"({x:.2f},{y:.2f})" for x, y in fut) + "]"}


def _convert(python: str, *argv: object) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
           "HF_HUB_OFFLINE": "1", "MPLBACKEND": "Agg"}
    res = subprocess.run([python, "-m", "rbencore_nav.cli.main", "convert", "nuscenes", *map(str, argv)], env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]


def _occupancy(bundle: Path) -> dict[str, np.ndarray]:
    from rbencore_nav.evaluation.reference_files import load_planning_gt

    gt = load_planning_gt(bundle)
    return {"tokens": np.asarray(gt.tokens), "occ": gt.occ, "occ_stp3": gt.occ_stp3}


def test_dataroot_route_matches_the_gt_boxes_route(tmp_path: Path) -> None:
    from rbencore_nav.core.paths import safe_file_name
    from rbencore_nav.core.records import Demonstration
    from rbencore_nav.core.strict_json import iter_jsonl

    python = devkit_python()
    root = _factory().write_dataroot(tmp_path / "nuscenes")
    plain = [_record(t, i) for i, t in enumerate(root.tokens)]
    (tmp_path / "plain.json").write_text(json.dumps(plain))
    (tmp_path / "boxed.json").write_text(json.dumps([{**r, "gt_boxes": root.gt_boxes[r["token"]]} for r in plain]))
    _convert(python, "--annotations", tmp_path / "plain.json", "--dataroot", root.root, "--version", root.version,
             "--out", tmp_path / "devkit")
    _convert(sys.executable, "--annotations", tmp_path / "boxed.json", "--out", tmp_path / "boxes")

    demos = [Demonstration.from_dict(d) for _, d in iter_jsonl(tmp_path / "devkit" / "demos.jsonl")]
    assert [d.id for d in demos] == list(root.tokens)
    # each CAM_FRONT file, placed inside --out under the token's one-to-one name
    assert [d.context.images for d in demos] == [(f"images/{safe_file_name(t, '.jpg')}",) for t in root.tokens]
    assert all((tmp_path / "devkit" / d.context.images[0]).read_bytes() == root.front_images[d.id].read_bytes()
               for d in demos)
    via_devkit, via_boxes = _occupancy(tmp_path / "devkit" / "eval_bundle"), _occupancy(tmp_path / "boxes" / "eval_bundle")
    assert list(via_devkit["tokens"]) == list(via_boxes["tokens"]) == list(root.tokens)
    for key in ("occ", "occ_stp3"):
        np.testing.assert_array_equal(via_devkit[key], via_boxes[key])
    occ, stp3 = via_boxes["occ"], via_boxes["occ_stp3"]
    first = list(root.tokens).index("s0k0")
    assert (occ[first, 0] == 1).sum() > 20  # car and truck cells
    assert (stp3[first, 0] == 1).sum() > (occ[first, 0] == 1).sum()  # + the pedestrian
    last = list(root.tokens).index("s0k3")  # the scene's last keyframe: every future frame is past the end
    assert (occ[last] == 255).all() and (occ[first, 3:] == 255).all() and (occ[first, :3] != 255).all()
    report = json.loads((tmp_path / "devkit" / "report.json").read_text())
    assert report["images"] == {"source": "dataroot", "found": len(root.tokens)}
