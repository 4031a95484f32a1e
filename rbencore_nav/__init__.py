"""rbencore-nav: R&B-EnCoRe for driving and navigation research.

Sub-packages, bottom layer first (each imports only packages listed above it; docs/architecture.md):
    core        the data model (records, primitive sets), provenance and atomic writes, registries, strict input
                checks, staged output folders.
    metrics     pure array metrics: UniAD / ST-P3 planning, the NaviTrace score, the K-scaling fit; presets.
    evaluation  files in, results out: GT bundles, prediction loading, reports, result files and tables.
    encore      reasoning dropout (Alg. 1), sequence formats, refinement (Alg. 2) and statistics.
    models      the Qwen3-VL + LoRA reasoner (needs the ``engine`` extra).
    vqa         reasoning primitives by visual question answering (prompt, parser, backends, cached runs).
    datasets    one adapter per dataset: nuScenes language annotations, NaviTrace.
    sim, viz    highway-env demonstrations and the closed-loop harness (``sim`` extra); plots and overlays.
    recipe      the 3-stage recipe pipeline: config, data, stages, prediction, demo, ablations.
    cli         the ``rbencore-nav`` command.
"""

from __future__ import annotations

__version__ = "0.1.0"
