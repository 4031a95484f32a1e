"""``--config NAME`` finds a shipped config from any folder; configs/ ships in the wheel (pyproject data-files)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from rbencore_nav.recipe.config import ConfigError, find_config, load_config, shipped_config_dirs, shipped_config_names

REPO = Path(__file__).resolve().parents[2]


def test_names_resolve_to_the_shipped_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # outside the clone
    shipped = REPO / "configs" / "nuscenes_av.yaml"
    assert REPO / "configs" in shipped_config_dirs()
    for value in ("nuscenes_av", "nuscenes_av.yaml", "configs/nuscenes_av.yaml"):
        assert find_config(value) == shipped
    assert load_config("tiny_driving").data.source == load_config(REPO / "configs" / "tiny_driving.yaml").data.source
    assert {"nuscenes_av", "navitrace", "tiny_driving"} <= set(shipped_config_names())


def test_a_local_file_wins_and_unknown_names_fail_naming_the_choices(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "nuscenes_av.yaml").write_text("train:\n  max_steps: 3\n")
    assert find_config("nuscenes_av.yaml") == Path("nuscenes_av.yaml")  # an existing path is used as given
    assert find_config("elsewhere/nuscenes_av") == Path("elsewhere/nuscenes_av")  # a path, not a name
    with pytest.raises(ConfigError, match=r"nope: cannot read the config: .*shipped configs by name: .*nuscenes_av"):
        load_config("nope")


def test_the_wheel_installs_configs_where_find_config_looks() -> None:
    import tomllib

    data = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    files = data["tool"]["setuptools"]["data-files"]
    assert files == {"share/rbencore-nav/configs": ["configs/*.yaml"]}
    assert "viz/*.mplstyle" in data["tool"]["setuptools"]["package-data"]["rbencore_nav"]
    assert Path(sys.prefix, "share", "rbencore-nav", "configs").parts[-3:] == ("share", "rbencore-nav", "configs")
