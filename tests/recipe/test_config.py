"""Recipe config: YAML + dotted overrides, strict keys, the paper settings."""

from __future__ import annotations

from pathlib import Path

import pytest

from rbencore_nav.recipe.config import apply_overrides, describe_config, load_config

REPO = Path(__file__).resolve().parents[2]


def test_paper_settings_match_the_configuration_table() -> None:
    av = load_config(REPO / "configs" / "nuscenes_av.yaml")
    assert (av.warmstart.d, av.warmstart.m, av.refine.k, av.refine.temperature) == (0.5, 32, 16, 1.0)
    assert "Qwen3-VL-4B" in av.model.base_path and av.train.epochs == 30
    nav = load_config(REPO / "configs" / "navitrace.yaml")
    assert (nav.warmstart.d, nav.warmstart.m, nav.refine.k, nav.refine.temperature) == (0.5, 8, 4, 0.7)
    assert "30B-A3B" in nav.model.base_path and nav.data.domain == "navigation"
    seven = ["Terrain", "Obstacles", "Affordances", "Plan", "Move", "Social", "Counterfactuals"]
    assert nav.data.primitives == seven and nav.data.split.endswith("split.json") and not nav.data.val  # Q5
    q6 = load_config(REPO / "configs" / "navitrace_weather.yaml")
    assert q6.data.primitives == [*seven, "Weather"]  # Q6: the Weather distractor added
    assert {k: v for k, v in q6.to_dict().items() if k not in ("name", "data")} == \
        {k: v for k, v in nav.to_dict().items() if k not in ("name", "data")}


@pytest.mark.parametrize("name", ["tiny_highway.yaml", "tiny_highway_long.yaml", "tiny_driving.yaml", "tiny_navitrace.yaml"])
def test_tiny_configs_load(name: str) -> None:
    cfg = load_config(REPO / "configs" / name)
    assert cfg.model.base_path == "" and cfg.model.train_embeddings


def test_overrides_are_typed_and_nested() -> None:
    cfg = load_config(None, ["refine.k=8", "warmstart.d=0.25", "warmstart.shuffle=true", "name=x"])
    assert (cfg.refine.k, cfg.warmstart.d, cfg.warmstart.shuffle, cfg.name) == (8, 0.25, True, "x")
    assert apply_overrides({"a": {"b": 1}}, ["a.c=2"]) == {"a": {"b": 1, "c": 2}}


def test_unknown_keys_and_bad_values_are_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"--set refine.kk=3: refine.kk: unknown key \(did you mean 'refine.k'\?\)"):
        load_config(None, ["refine.kk=3"])
    with pytest.raises(ValueError, match="refine.k: expected an integer, got the string 'many'"):
        load_config(None, ["refine.k=many"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("- a list\n")
    with pytest.raises(ValueError, match="must be a YAML mapping"):
        load_config(bad)
    with pytest.raises(ValueError, match="must look like"):
        load_config(None, ["refine.k"])


def test_every_field_documented() -> None:
    lines = describe_config().splitlines()
    assert len(lines) > 30 and all("#" in line and not line.rstrip().endswith("#") for line in lines)
