"""metrics.registry: every spec carries its family (domain, result type, quantities) and its bound evaluation."""

from __future__ import annotations

import pytest

from rbencore_nav.metrics.navitrace.scoring import NAVITRACE_FAMILY
from rbencore_nav.metrics.navitrace.summary import NaviTraceSummary
from rbencore_nav.metrics.planning.conventions import UNIAD
from rbencore_nav.metrics.planning.scoring import PLANNING, PlanningResult, planning_quantities
from rbencore_nav.metrics.registry import (
    MetricSpec,
    as_list,
    as_specs,
    family_for_domain,
    get_metric,
    get_metric_of,
    metrics_for_domain,
    register_metric,
)


def test_specs_carry_their_family() -> None:
    assert get_metric("uniad").family is PLANNING and get_metric("navitrace-strict").family is NAVITRACE_FAMILY
    assert PLANNING.result_type is PlanningResult and NAVITRACE_FAMILY.result_type is NaviTraceSummary
    assert [s.name for s in metrics_for_domain("driving")] == ["uniad", "stp3", "any_within_horizon"]
    assert [s.name for s in metrics_for_domain("navigation")] == ["navitrace", "navitrace-strict"]
    assert family_for_domain("navigation").fallback_metric == "navitrace"
    assert family_for_domain("driving").fallback_metric is None
    assert PLANNING.headline == ("collision", "avg") and NAVITRACE_FAMILY.headline == ("score", "overall")
    with pytest.raises(ValueError, match="expected one metric family, found none"):
        family_for_domain("flying")


def test_family_checks_and_duplicates() -> None:
    assert get_metric_of("stp3", PLANNING).name == "stp3"
    with pytest.raises(ValueError, match="'navitrace' is a 'navitrace' metric, not 'planning'"):
        get_metric_of("navitrace", PLANNING)
    with pytest.raises(ValueError, match="already registered"):
        register_metric(MetricSpec("uniad", PLANNING, UNIAD, "again"))
    with pytest.raises(TypeError, match="family must be a MetricFamily"):
        register_metric(MetricSpec("x", "planning", UNIAD, "a string family"))  # type: ignore[arg-type]


def test_lists_refuse_a_bare_string() -> None:
    assert as_list(("a", "b"), "ids") == ["a", "b"]
    with pytest.raises(TypeError, match="ids: expected a list, got the string 'ab'"):
        as_list("ab", "ids")
    with pytest.raises(TypeError, match="ids: expected items of type str, got int"):
        as_list([1], "ids")
    assert [s.name for s in as_specs(["uniad", get_metric("stp3")])] == ["uniad", "stp3"]
    with pytest.raises(TypeError, match="metrics: expected a list, got the string 'uniad'"):
        as_specs("uniad")


def test_planning_quantities_without_a_result_are_undefined_not_zero() -> None:
    qs = planning_quantities(None, UNIAD)
    assert [(q.quantity, q.group, q.unit) for q in qs] == [
        ("l2", "1s", "m"), ("l2", "2s", "m"), ("l2", "3s", "m"), ("l2", "avg", "m"),
        ("collision", "1s", "percent"), ("collision", "2s", "percent"), ("collision", "3s", "percent"),
        ("collision", "avg", "percent")]
    assert all(q.value is None for q in qs)
