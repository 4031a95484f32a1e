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


@pytest.mark.parametrize("name", ["tiny_highway.yaml", "miniature_highway.yaml", "tiny_driving.yaml", "tiny_navitrace.yaml"])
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


def test_no_coercion_and_yaml12_exponents(tmp_path: Path) -> None:
    from rbencore_nav.recipe.config import ConfigError

    cfg = load_config(None, ["train.lr=1e-4", "train.epochs=3", "pretrain.lr=2.5E-3"])
    assert cfg.train.lr == 1e-4 and isinstance(cfg.train.epochs, float) and cfg.train.epochs == 3.0
    assert cfg.pretrain.lr == 2.5e-3
    for override, problem in [("predict.action_forcing=ture", "expected true or false, got the string 'ture'"),
                              ("refine.k=2.7", "expected an integer, got the number 2.7"),
                              ("refine.k=true", "expected an integer, got the boolean true"),
                              ("data.primitives=Plan", "expected a list, got the string 'Plan'"),
                              ("train.lr='1e-4'", "expected a number, got the string '1e-4' (numbers are written without quotes)"),
                              ("refine.k=0", "must be >= 1, got 0"),
                              ("warmstart.d=1.01", "must be in [0.0, 1.0], got 1.01"),
                              ("refine.temperature=0", "must be > 0.0, got 0.0")]:
        with pytest.raises(ConfigError) as exc:
            load_config(None, [override])
        key = override.split("=")[0]
        assert str(exc.value) == f"--set {override}: {key}: {problem}"


def test_file_errors_name_file_line_and_key(tmp_path: Path) -> None:
    from rbencore_nav.recipe.config import ConfigError

    cfg = tmp_path / "c.yaml"
    cfg.write_text("name: x\nrefine:\n  k: 3\n  temperature: 0.7\n  k: 4\n")
    with pytest.raises(ConfigError, match=rf"^{cfg}:5: refine.k: duplicate key \(first at line 3\)$"):
        load_config(cfg)
    cfg.write_text("name: x\nwarmstart:\n  d: 0.5\n  m: 2.0\n")
    with pytest.raises(ConfigError, match=rf"^{cfg}:4: warmstart.m: expected an integer, got the number 2.0$"):
        load_config(cfg)
    cfg.write_text("refine: {k: 3\n")
    with pytest.raises(ConfigError, match=rf"^{cfg}:2:1: YAML syntax error"):
        load_config(cfg)


def test_sources_follow_defaults_file_and_set(tmp_path: Path) -> None:
    from rbencore_nav.recipe.config import resolve_config

    cfg = tmp_path / "c.yaml"
    cfg.write_text("name: x\nrefine:\n  k: 3\n")
    res = resolve_config(cfg, ["refine.k=5", "seed=2"])
    assert (res.config.refine.k, res.config.seed, res.config.name) == (5, 2, "x")
    assert res.sources["refine.k"] == "--set refine.k=5" and res.sources["seed"] == "--set seed=2"
    assert res.sources["name"] == f"{cfg}:1" and res.sources["refine.temperature"] == "default"
    text = describe_config(res)
    assert 'name = "x"  # [' + f"{cfg}:1] (str) run name" in text.splitlines()


def test_valid_configs_resolve_to_the_same_values_as_before() -> None:
    """The strict loader changes no value of a shipped config (stage hashes stay valid)."""
    import yaml

    for path in sorted((REPO / "configs").glob("*.yaml")):
        if path.name.startswith("accelerate"):
            continue
        raw = yaml.safe_load(path.read_text())
        cfg = load_config(path).to_dict()
        for section, values in raw.items():
            if isinstance(values, dict):
                for key, value in values.items():
                    assert cfg[section][key] == value, (path.name, section, key)
            else:
                assert cfg[section] == values, (path.name, section)
