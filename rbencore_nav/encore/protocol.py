"""The model interface refinement needs (paper Alg. 2), independent of any neural network."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

from rbencore_nav.encore.refine import Proposal


@runtime_checkable
class ReasoningModel(Protocol):
    """A jointly trained prior p(Z, A | C) and posterior q(Z | C, A).

    ``demo`` objects are opaque to refinement: it only reads ``demo.id``; of a candidate it reads the parsed
    trace's ``strategy`` and the ``well_formed`` flag.
    """

    def propose(self, demos: Sequence[Any], k: int, *, temperature: float, seeds: Sequence[int]) -> list[Proposal]:
        """For each demo: ``k`` candidates Z ~ q(. | C, A) at ``temperature`` and their exact scores.

        ``log_posterior`` must be log q of the sampled candidates at ``temperature`` (the distribution they were
        drawn from), ``log_joint`` log p(Z, A | C) of the same candidates, ``log_action`` its log p(A | C, Z)
        part. Deterministic given ``seeds`` (one per demo) and the demos.
        """
        ...
