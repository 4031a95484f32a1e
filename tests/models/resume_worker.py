"""One training run of the resume test (``tests/models/test_resume.py``), in its own process.

Usage: ``python resume_worker.py CKPT IMAGES OUT KILL_AT``: trains the tiny reasoner 7 steps (3 steps per epoch, so
the run crosses two epoch boundaries) with a checkpoint every 2 steps into OUT; with ``KILL_AT > 0`` the process
SIGKILLs itself at the end of that optimizer step (a hard crash: no cleanup, no final save). Run again, it resumes
from the latest checkpoint in OUT.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
from pathlib import Path

import numpy as np
import torch
from transformers import TrainerCallback

TYPES_IDX = (0, 4)  # Mission Goal, Driving Plan


class KillAt(TrainerCallback):
    """SIGKILL this process at the end of optimizer step ``step``."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_step_end(self, args, state, control, **kwargs):  # noqa: D102
        if self.step and state.global_step == self.step:
            os.kill(os.getpid(), signal.SIGKILL)


def main(ckpt: str, images: str, out: str, kill_at: int) -> None:
    from rbencore_nav.core.records import DRIVING_PRIMITIVES, Context, Demonstration, ReasoningTrace
    from rbencore_nav.encore.sequences import render
    from rbencore_nav.models.reasoner import Qwen3VLReasoner
    from rbencore_nav.models.training import CheckpointPolicy

    logging.basicConfig(level=logging.INFO)
    torch.set_num_threads(1)
    types = tuple(DRIVING_PRIMITIVES[i] for i in TYPES_IDX)
    demos = [Demonstration(id=f"d{i}", domain="driving",
                           context=Context(images=("a.png",) if i != 2 else (), text=f"Speed {20 + i} m/s."),
                           action=np.round(np.random.default_rng(i).normal(size=(6, 2)), 2),
                           primitives={"Mission Goal": "KEEP LANE", "Driving Plan": "KEEP LANE, ACCELERATE"})
             for i in range(3)]
    full = ReasoningTrace.from_demo(demos[0], ["Mission Goal", "Driving Plan"])
    seqs = [render(d, full, k, types) for d in demos for k in ("prior", "posterior")]
    r = Qwen3VLReasoner.create(ckpt, primitive_types=types, domain="driving", image_root=images,
                               max_new_tokens=8, max_pixels=64 * 64, seed=0)
    r.train(seqs, output_dir=Path(out), max_steps=7, lr=1e-2, batch_size=2, seed=0, warmup_steps=2,
            logging_steps=1, checkpoints=CheckpointPolicy(save_steps=2, save_total_limit=0, identity="resume-test"),
            callbacks=[KillAt(kill_at)])


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]))
