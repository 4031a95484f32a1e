"""Regenerate the bundled samples in ``rbencore_nav/data/samples/`` (deterministic; same bytes every run).

Usage:
    python scripts/make_samples.py [--out rbencore_nav/data/samples]

Writes:
    nuscenes/   Agent-Driver-style ``data_samples_{train,val}.json``, ``split.json``, tiny front images,
                reference-layout metric pickles (``metrics/``), our ``eval_bundle/`` and example predictions.
    navitrace/  a Hugging Face-layout parquet (``data/validation-*.parquet``), ``preds/*.jsonl``,
                precomputed VQA ``responses.jsonl``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from rbencore_nav.core.provenance import atomic_write_json
from rbencore_nav.datasets.navitrace.samples import make_navitrace_samples
from rbencore_nav.datasets.nuscenes.samples import make_nuscenes_samples
from rbencore_nav.evaluation.reference_files import load_planning_gt

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "rbencore_nav" / "data" / "samples"


def planning_predictions(bundle: Path, out_dir: Path, seed: int = 0) -> None:
    """Two example planners on the val GT: constant velocity (from the first GT step) and GT + noise."""
    gt = load_planning_gt(bundle)
    rng = np.random.default_rng(seed)
    steps = np.arange(1, 7)[:, None]
    cv = {t: (steps * traj[0][None, :]).round(4).tolist() for t, traj in zip(gt.tokens, gt.traj, strict=True)}
    noisy = {t: (traj + rng.normal(0, 0.15, traj.shape) * steps / 2).round(4).tolist()
             for t, traj in zip(gt.tokens, gt.traj, strict=True)}
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, preds in (("constant_velocity", cv), ("noisy_gt", noisy)):
        atomic_write_json(out_dir / f"{name}.json", preds, indent=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    nus = make_nuscenes_samples(args.out / "nuscenes", n_train=24, n_val=8, seed=0)
    planning_predictions(args.out / "nuscenes" / "eval_bundle", args.out / "nuscenes" / "preds")
    make_navitrace_samples(args.out / "navitrace", n=8, seed=0)
    print(f"wrote samples to {args.out}: {len(nus.train_tokens)} train + {len(nus.val_tokens)} val driving records, "
          "8 NaviTrace tasks")


if __name__ == "__main__":
    main()
