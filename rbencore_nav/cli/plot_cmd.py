"""Draw predictions over the ground truth: BEV plots for planning, image overlays for NaviTrace.

Examples:
    rbencore-nav plot bev --gt rbencore_nav/data/samples/nuscenes/eval_bundle \\
        --pred noisy=rbencore_nav/data/samples/nuscenes/preds/noisy_gt.json --first 4 --out plots/bev
    rbencore-nav plot bev --gt rbencore_nav/data/samples/nuscenes/eval_bundle --first 2 --out plots/bev_camera \\
        --annotations rbencore_nav/data/samples/nuscenes/data_samples_val.json \\
        --pred noisy=rbencore_nav/data/samples/nuscenes/preds/noisy_gt.json
    rbencore-nav plot bev --gt rbencore_nav/data/samples/nuscenes/eval_bundle --grid --out plots/bev_grid \\
        --pred noisy=rbencore_nav/data/samples/nuscenes/preds/noisy_gt.json \\
        --pred cv=rbencore_nav/data/samples/nuscenes/preds/constant_velocity.json
    rbencore-nav plot navitrace --gt rbencore_nav/data/samples/navitrace --penalty-mask --out plots/nav \\
        --pred noisy=rbencore_nav/data/samples/navitrace/preds/noisy_gt.jsonl
    rbencore-nav plot study docs/figures/ablation_tiny --out plots/study   # a study's figures from its ablation.json
    rbencore-nav plot refined --run highway=runs/demo --run nuscenes=runs/demo_driving --out plots/refined

Every figure is written as ``.png`` and ``.pdf``; ``--out`` is always a folder. ``bev`` writes one
``<token>.png`` per token (or one ``bev_grid.png`` with --grid; with --annotations, the front camera image
with the trajectories projected onto it beside each BEV, waypoints behind the camera dropped and counted);
colliding steps come from ``evaluate_planning(per_sample=True)`` under --metric (default uniad). ``navitrace`` writes one
``<sample_id>_<embodiment>.png`` per row, with each prediction's score (--metric, default navitrace) in the
title; --penalty-mask shades the penalty mask of GT #1. A method keeps its colour in every image of a command.
Lists (--tokens, --samples) take comma-separated values, as every list option of rbencore-nav does.
``study`` redraws every figure of ``rbencore-nav ablate`` from its ``ablation.json`` (into the study folder or
--out). ``refined`` draws the refined primitive distributions of one or several runs side by side into
``refined_distribution.png`` (a run is a folder with ``refine/`` or a refine folder itself; its sibling
``warmstart/`` gives the realised keep rates).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Any

HELP = "plot 'bev' / 'navitrace' overlays, an ablation 'study', or 'refined' primitive distributions"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``bev``, ``navitrace``, ``study`` and ``refined`` subcommands of ``rbencore-nav plot``."""
    sub = parser.add_subparsers(dest="plot_kind", metavar="KIND", required=True)
    bev = sub.add_parser("bev", help="BEV plot of GT, predictions and colliding steps per token")
    bev.add_argument("--gt", type=Path, required=True, help="planning GT bundle or reference folder")
    bev.add_argument("--metric", default="uniad", help="planning preset for the collision test (default: uniad)")
    bev.add_argument("--allow-pickle", action="store_true", help="allow pickle inputs (they can run code)")
    bev.add_argument("--grid", action="store_true", help="one grid figure instead of one PNG per token")
    sel = bev.add_mutually_exclusive_group()
    sel.add_argument("--tokens", default=None, metavar="IDS_OR_FILE",
                     help="tokens to plot: comma-separated, or a file with one token per line")
    sel.add_argument("--first", type=int, default=None, help="plot the first N GT tokens (default: 4)")
    bev.add_argument("--annotations", type=Path, default=None, metavar="FILE",
                     help="an Agent-Driver data_samples JSON whose records carry the front camera's calibration "
                          "(field calibrated_sensor): each token's front image with the projected trajectories is "
                          "drawn beside its BEV (not with --grid)")
    bev.add_argument("--images-dir", type=Path, default=None, metavar="DIR",
                     help="front images <token>.jpg for --annotations (default: images/ beside the file)")
    nav = sub.add_parser("navitrace", help="NaviTrace image overlays with scores")
    nav.add_argument("--gt", type=Path, required=True, help="NaviTrace parquet folder or file")
    nav.add_argument("--metric", default="navitrace", help="NaviTrace preset for the scores (default: navitrace)")
    nav.add_argument("--split", default="validation", help="split (default: validation)")
    nav.add_argument("--penalty-mask", action="store_true", help="shade the penalty mask of GT #1")
    nsel = nav.add_mutually_exclusive_group()
    nsel.add_argument("--sample-ids", default=None, metavar="IDS_OR_FILE",
                      help="sample ids to plot, as `eval --sample-ids`: comma-separated, a file with one id per line, "
                           "or a split.json (its test side; SPLIT.json:train for the other)")
    nsel.add_argument("--first", type=int, default=None, help="plot the first N samples (default: 4)")
    for p in (bev, nav):
        p.add_argument("--pred", action="append", default=[], metavar="NAME=FILE", help="predictions (repeatable)")
        p.add_argument("--out", type=Path, required=True, help="output folder")
    st = sub.add_parser("study", help="the figures of an ablation study folder (ablation.json)")
    st.add_argument("study_dir", type=Path, metavar="DIR", help="folder written by `rbencore-nav ablate`")
    st.add_argument("--out", type=Path, default=None, help="output folder (default: DIR)")
    rf = sub.add_parser("refined", help="refined primitive distributions of runs, side by side")
    rf.add_argument("--run", action="append", default=[], required=True, metavar="LABEL=DIR",
                    help="a run folder (with refine/) or a refine folder (repeatable)")
    rf.add_argument("--out", type=Path, required=True, help="output folder (refined_distribution.png / .pdf)")


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _save(fig: Any, path: Path) -> list[Path]:
    from rbencore_nav.viz.style import save_figure

    return save_figure(fig, path)


def _check_out(out: Path | None) -> None:
    """``--out`` is a folder: refuse an existing file (or a path with an image suffix) before any work."""
    from rbencore_nav.core.staging import check_output_dir

    if out is None:
        return
    if out.suffix.lower() in (".png", ".pdf", ".svg", ".jpg"):
        raise ValueError(f"--out {out}: is a folder (every figure is written as .png and .pdf into it); "
                         f"e.g. --out {out.with_suffix('')}")
    check_output_dir(out, "--out")


def run(args: argparse.Namespace) -> int:
    """Draw the chosen plots and print each written file; bad input exits 2."""
    from rbencore_nav.cli.eval_cmd import named_paths

    try:
        _check_out(args.out)
        if args.plot_kind in ("study", "refined"):
            written = _run_study(args) if args.plot_kind == "study" else _run_refined(args)
        else:
            preds = named_paths(args.pred)
            written = (_run_bev if args.plot_kind == "bev" else _run_navitrace)(args, preds)
    except (ValueError, KeyError, FileNotFoundError, PermissionError) as exc:
        print(f"rbencore-nav plot: error: {exc}", file=sys.stderr)
        return 2
    for p in written:
        print(f"wrote {p}")
    return 0


# --------------------------------------------------------------------------------------------- bev


def _select_tokens(gt_tokens: tuple[str, ...], tokens: str | None, first: int | None) -> list[int]:
    from rbencore_nav.datasets.navitrace.split import parse_id_list

    if tokens is None:
        return list(range(min(first if first is not None else 4, len(gt_tokens))))
    tokens = parse_id_list(tokens)
    index = {t: i for i, t in enumerate(gt_tokens)}
    unknown = [t for t in tokens if t not in index]
    if unknown:
        raise ValueError(f"tokens not in the GT: {unknown[:5]}")
    return [index[t] for t in tokens]


def bev_inputs(args: argparse.Namespace, preds: list[tuple[str, Path]]) -> list[dict[str, Any]]:
    """Per selected token: GT trajectory, occupancy, and per prediction its (6, 2) waypoints and collisions."""
    import numpy as np

    from rbencore_nav.evaluation.planning import planning_occupancy
    from rbencore_nav.evaluation.predictions import load_planning_predictions
    from rbencore_nav.evaluation.reference_files import load_planning_gt
    from rbencore_nav.metrics.planning.scoring import PLANNING, evaluate_planning
    from rbencore_nav.metrics.registry import get_metric_of

    spec = get_metric_of(args.metric, PLANNING)
    gt = load_planning_gt(args.gt, allow_pickle=args.allow_pickle)
    occ, _ = planning_occupancy(spec, gt)
    idx = _select_tokens(gt.tokens, args.tokens, args.first)
    items = [{"token": gt.tokens[i], "title": f"sample {i + 1} of {len(gt.tokens)}, token {gt.tokens[i][:12]}",
              "gt": gt.traj[i], "mask": gt.mask[i], "occ": occ[i], "preds": {}, "collisions": {}} for i in idx]
    for name, path in preds:
        loaded = load_planning_predictions(path, allow_pickle=args.allow_pickle)
        have = [j for j, i in enumerate(idx) if gt.tokens[i] in loaded.trajectories]
        if not have:
            continue
        sel = [idx[j] for j in have]
        pred = np.stack([loaded.trajectories[gt.tokens[i]] for i in sel])
        res = evaluate_planning(pred, gt.traj[sel], gt.mask[sel], occ[sel], convention=spec.preset, per_sample=True)
        for k, j in enumerate(have):
            items[j]["preds"][name] = pred[k]
            items[j]["collisions"][name] = res.per_sample.collision[k]
    return items


def _run_bev(args: argparse.Namespace, preds: list[tuple[str, Path]]) -> list[Path]:
    from rbencore_nav.metrics.planning.scoring import PLANNING
    from rbencore_nav.metrics.registry import get_metric_of
    from rbencore_nav.viz.bev import plot_bev, plot_bev_grid
    from rbencore_nav.viz.style import method_colors

    preset = get_metric_of(args.metric, PLANNING).preset
    if args.annotations is not None and args.grid:
        raise ValueError("--annotations draws one figure per token (camera beside BEV); leave out --grid")
    if args.images_dir is not None and args.annotations is None:
        raise ValueError("--images-dir needs --annotations (the file with the camera calibration)")
    items = bev_inputs(args, preds)
    colors = method_colors([n for n, _ in preds])
    if args.annotations is not None:
        return _run_bev_camera(args, items, preset, colors)
    if args.grid:
        names = [n for n, _ in preds]
        fig, _ = plot_bev_grid([it["token"] for it in items], {it["token"]: it["occ"] for it in items},
                               {it["token"]: it["gt"] for it in items},
                               {n: {it["token"]: it["preds"][n] for it in items if n in it["preds"]} for n in names},
                               collisions={n: {it["token"]: it["collisions"][n] for it in items if n in it["preds"]}
                                           for n in names}, convention=preset, colors=colors,
                               titles={it["token"]: it["title"] for it in items})
        return _save(fig, args.out / "bev_grid.png")
    out = []
    for it in items:
        fig, _ = plot_bev(it["occ"], it["gt"], it["preds"], collisions=it["collisions"], title=it["title"],
                          convention=preset, colors=colors)
        out += _save(fig, args.out / f"{_safe(it['token'])}.png")
    return out


def _run_bev_camera(args: argparse.Namespace, items: list[dict[str, Any]], preset: Any, colors: dict[str, str]
                    ) -> list[Path]:
    """One figure per token: the front image with the projected trajectories beside the BEV; a token without a
    camera (no record, calibration or image) gets the BEV alone, and is counted."""
    import numpy as np
    from PIL import Image

    from rbencore_nav.datasets.nuscenes.camera import load_front_views
    from rbencore_nav.viz.bev import plot_bev, plot_bev_camera

    images = args.images_dir if args.images_dir is not None else args.annotations.parent / "images"
    front = load_front_views(args.annotations, images, [it["token"] for it in items])
    out, dropped, n_points = [], 0, 0
    for it in items:
        view = front.views.get(it["token"])
        if view is None:
            fig, _ = plot_bev(it["occ"], it["gt"], it["preds"], collisions=it["collisions"], title=it["title"],
                              convention=preset, colors=colors)
        else:
            with Image.open(view[0]) as im:
                image = np.asarray(im.convert("RGB"))
            fig, _, proj = plot_bev_camera(it["occ"], it["gt"], it["preds"], image, view[1],
                                           collisions=it["collisions"], title=it["title"], convention=preset,
                                           colors=colors)
            dropped += sum(p.n_dropped for p in proj.values())
            n_points += sum(len(p.in_front) for p in proj.values())
        out += _save(fig, args.out / f"{_safe(it['token'])}.png")
    print(f"front camera: {len(front.views)} of {len(items)} tokens; {dropped} of {n_points} projected waypoints "
          "behind the camera (not drawn)", file=sys.stderr)
    if front.missing:
        reasons = ", ".join(f"{t[:12]} ({why})" for t, why in list(front.missing.items())[:5])
        print(f"front camera: {len(front.missing)} tokens drawn as BEV only: {reasons}", file=sys.stderr)
    return out


# --------------------------------------------------------------------------------------------- navitrace


def _nav_pixels(pred: Any, sample: Any, spec: Any) -> Any:
    """Pixel trace of one prediction row (parsing ``text`` with the preset's parser), or None when invalid."""
    from rbencore_nav.metrics.navitrace.parse import parse_trace, parse_trace_strict, to_pixels

    trace = pred.trace
    if trace is None and pred.error is None and pred.text is not None:
        trace = (parse_trace_strict if spec.preset.strict_parse else parse_trace)(pred.text)
    if trace is None or len(trace) == 0:
        return None
    try:
        return to_pixels(trace, sample.width, sample.height)
    except ValueError:
        return None


def _run_navitrace(args: argparse.Namespace, preds: list[tuple[str, Path]]) -> list[Path]:
    from rbencore_nav.evaluation.navitrace_parquet import iter_navitrace
    from rbencore_nav.evaluation.predictions import load_navitrace_predictions
    from rbencore_nav.metrics.navitrace.geometry import penalty_mask
    from rbencore_nav.metrics.navitrace.scoring import NAVITRACE_FAMILY, score_trace
    from rbencore_nav.metrics.registry import get_metric_of
    from rbencore_nav.viz.navitrace_overlay import plot_trace_overlay
    from rbencore_nav.viz.style import method_colors

    spec = get_metric_of(args.metric, NAVITRACE_FAMILY)
    colors = method_colors([n for n, _ in preds])
    loaded = {n: load_navitrace_predictions(p) for n, p in preds}
    from rbencore_nav.datasets.navitrace.split import parse_id_list

    wanted = set(parse_id_list(args.sample_ids)) if args.sample_ids else None
    limit = None if wanted else (args.first if args.first is not None else 4)
    out: list[Path] = []
    seen: set[str] = set()
    for sample in iter_navitrace(args.gt, split=args.split):
        if (wanted is not None and sample.sample_id not in wanted) or (limit is not None and len(seen) >= limit):
            continue
        seen.add(sample.sample_id)
        image = sample.load_image()
        for emb in sample.embodiments:
            gts = sample.gt_traces(emb)
            px, scores = {}, {}
            for name, table in loaded.items():
                row = table.get((sample.sample_id, emb))
                pts = None if row is None else _nav_pixels(row, sample, spec)
                scores[name] = float("nan") if pts is None else score_trace(
                    pts, gts, sample.segmentation_mask, emb, spec.preset).score
                if pts is not None:
                    px[name] = pts
            mask = penalty_mask(sample.segmentation_mask, gts[0], emb) if args.penalty_mask else None
            fig, _ = plot_trace_overlay(image, gts, px, penalty_mask=mask, score=scores or None,
                                        title=f"{sample.sample_id} / {emb}", instruction=sample.task or None,
                                        colors=colors, score_name=f"{spec.name} score (0-100, higher is better)")
            out += _save(fig, args.out / f"{_safe(sample.sample_id)}_{_safe(emb)}.png")
    if wanted is not None and wanted - seen:
        raise ValueError(f"samples not found in {args.gt}: {sorted(wanted - seen)[:5]}")
    return out


# --------------------------------------------------------------------------------------------- studies


def _run_study(args: argparse.Namespace) -> list[Path]:
    from rbencore_nav.core.strict_json import load_json
    from rbencore_nav.viz.study import write_study_figures

    path = args.study_dir / "ablation.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; pass a folder written by `rbencore-nav ablate`")
    study = load_json(path)
    if not study.get("cells"):
        raise ValueError(f"{path}: the study has no cells")
    return write_study_figures(study, args.out or args.study_dir)


def refined_run(label: str, folder: Path) -> Any:
    """A :class:`~rbencore_nav.viz.study.RefinedRun` from a run folder (``refine/``, ``warmstart/``) or a refine
    folder: frequencies and n from ``primitive_stats``, K and d from the refine ``stage.json``, the realised keep
    rates from the sibling warm start when there is one."""
    from rbencore_nav.core.strict_json import load_json
    from rbencore_nav.viz.study import RefinedRun

    ref = folder / "refine" if (folder / "refine" / "stage.json").is_file() else folder
    stage_file = ref / "stage.json"
    if not stage_file.is_file():
        raise FileNotFoundError(f"{folder}: no refine stage.json (expected {stage_file} or {folder}/refine/)")
    stage = load_json(stage_file)
    if "primitive_stats" not in stage:
        raise ValueError(f"{stage_file}: not a finished refine stage (no primitive_stats)")
    stats = stage["primitive_stats"]
    warm_file = ref.parent / "warmstart" / "stage.json"
    warm = load_json(warm_file) if warm_file.is_file() else _study_warm(ref.parent)
    d = stage["config"]["recipe"].get("warmstart", {}).get("d") if "recipe" in stage.get("config", {}) else None
    if d is None and stage.get("warmstart_rate") is not None:
        d = round(1.0 - float(stage["warmstart_rate"]), 6)
    prims = stats["primitives"]
    return RefinedRun(label, {p["name"]: p["freq_refined"] for p in prims}, int(stats["n_demos"]), d,
                      stage.get("k"), warm.get("keep_rate") or None, int(warm.get("n_traces", 0)),
                      {p["name"]: p["freq_candidates"] for p in prims}, int(stats["n_candidates"]))


def _study_warm(cell: Path) -> dict[str, Any]:
    """The warm-start facts of a study cell (``<study>/cells/<cell>``) from the study's ``ablation.json``."""
    from rbencore_nav.core.strict_json import load_json

    study = cell.parent.parent / "ablation.json"
    if cell.parent.name != "cells" or not study.is_file():
        return {}
    for c in load_json(study).get("cells", []):
        if Path(c.get("dir", "")).name == cell.name:
            return {"keep_rate": c.get("warm_keep_rate"), "n_traces": c.get("n_warm_traces", 0)}
    return {}


def _run_refined(args: argparse.Namespace) -> list[Path]:
    from rbencore_nav.cli.eval_cmd import named_paths
    from rbencore_nav.viz.study import plot_refined_distributions

    runs = [refined_run(label, folder) for label, folder in named_paths(args.run)]
    fig, _ = plot_refined_distributions(runs)
    return _save(fig, args.out / "refined_distribution.png")
