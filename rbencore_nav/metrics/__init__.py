"""Pure array metrics: open-loop planning (:mod:`~rbencore_nav.metrics.planning`: UniAD / ST-P3 L2 and
collision), the NaviTrace score (:mod:`~rbencore_nav.metrics.navitrace`), the K-scaling fit
(:mod:`~rbencore_nav.metrics.scaling`) and the ``--metric`` registry (:mod:`~rbencore_nav.metrics.registry`).
Conventions: docs/metrics.md."""
