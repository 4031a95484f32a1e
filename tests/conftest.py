"""Test-wide settings: offline hub, Agg backend, quiet progress bars, deterministic threads, Hypothesis profiles.

Hypothesis runs under the ``ci`` profile unless ``HYPOTHESIS_PROFILE`` names another one: derandomized (the
examples are a function of the test, the same on every run and machine), no example database, no deadline
(shared CI runners are slow), 100 examples unless a test sets its own ``max_examples``. ``HYPOTHESIS_PROFILE=
explore`` draws fresh random examples (and more of them) to hunt for new failures locally; a failure it finds is
printed with a ``@reproduce_failure`` blob and should become an explicit ``@example``. See docs/testing.md.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("TQDM_DISABLE", "1")

HYPOTHESIS_PROFILES = {
    "ci": {"derandomize": True, "database": None, "deadline": None, "max_examples": 100, "print_blob": True},
    "explore": {"derandomize": False, "deadline": None, "max_examples": 1000, "print_blob": True},
}

try:
    from hypothesis import settings
except ImportError:  # hypothesis is a dev dependency; only the property tests need it
    settings = None
if settings is not None:
    for _name, _kw in HYPOTHESIS_PROFILES.items():
        settings.register_profile(_name, **_kw)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
