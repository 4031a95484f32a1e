"""Contained paths: ``../``, absolute and symlinked paths from data files are refused naming file, line and
field (unless allowed); ids map to file names one-to-one (``scene/a`` and ``scene_a`` differ)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

import pytest

from rbencore_nav.core.paths import ExternalPathError, FileNameRegistry, contained_path, safe_file_name
from rbencore_nav.datasets.navitrace.convert import image_filename
from rbencore_nav.recipe.data import load_demos_jsonl


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """``root/`` with ``in.jpg``, ``sub/x.jpg``, a symlink ``link.jpg`` -> ``../outside/secret.jpg``."""
    root, outside = tmp_path / "root", tmp_path / "outside"
    (root / "sub").mkdir(parents=True)
    outside.mkdir()
    for p in (root / "in.jpg", root / "sub" / "x.jpg", outside / "secret.jpg"):
        p.write_bytes(b"x")
    os.symlink(outside / "secret.jpg", root / "link.jpg")
    os.symlink(root / "in.jpg", root / "inner_link.jpg")
    return root


def test_contained_path_accepts_inside_and_refuses_escapes(tree):
    assert contained_path("in.jpg", tree, where="f") == (tree / "in.jpg").resolve()
    assert contained_path("sub/../in.jpg", tree, where="f") == (tree / "in.jpg").resolve()
    assert contained_path(tree / "sub" / "x.jpg", tree, where="f") == (tree / "sub" / "x.jpg").resolve()
    assert contained_path("inner_link.jpg", tree, where="f") == (tree / "in.jpg").resolve()
    for bad in ("../outside/secret.jpg", "/etc/passwd", "link.jpg", "sub/../../outside/secret.jpg"):
        with pytest.raises(ExternalPathError, match=rf"^demos.jsonl:3: field 'x': {bad} resolves to .*, outside "):
            contained_path(bad, tree, where="demos.jsonl:3: field 'x'")
    assert contained_path("link.jpg", tree, where="f", allow_external=True) == (
        tree.parent / "outside" / "secret.jpg").resolve()
    for unusable in ("", "a\x00b"):
        with pytest.raises(ExternalPathError, match="is not a usable path"):
            contained_path(unusable, tree, where="f")


def test_safe_file_name_is_injective_and_safe():
    a, b = safe_file_name("scene/a", ".png"), safe_file_name("scene_a", ".png")
    assert a != b and a.startswith("scene_a-") and b.startswith("scene_a-") and a.endswith(".png")
    assert "/" not in safe_file_name("../../etc/passwd") and not safe_file_name("..").startswith(".")
    assert safe_file_name("x") == safe_file_name("x")  # deterministic
    names = {safe_file_name(f"s/{i}") for i in range(2000)} | {safe_file_name(f"s_{i}") for i in range(2000)}
    assert len(names) == 4000
    reg = FileNameRegistry()
    assert reg.claim("n.png", "a") == "n.png" and reg.claim("n.png", "a") == "n.png"
    with pytest.raises(ValueError, match="ids 'a' and 'b' map to the same file name 'n.png'"):
        reg.claim("n.png", "b")


def test_navitrace_ids_get_distinct_image_files():
    s1 = SimpleNamespace(sample_id="scene/a", image_format="png")
    s2 = SimpleNamespace(sample_id="scene_a", image_format="png")
    assert image_filename(s1) != image_filename(s2)
    assert "/" not in image_filename(SimpleNamespace(sample_id="../x", image_format="../png"))


def _demos(path: Path, images: list[str]) -> Path:
    rows = [{"id": f"d{i}", "domain": "driving", "context": {"images": [im], "text": "t"},
             "action": [[0.0, 1.0]] * 6, "primitives": {}} for i, im in enumerate(images)]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_demonstration_images_must_stay_in_the_jsonl_folder(tree):
    ok = load_demos_jsonl(_demos(tree / "ok.jsonl", ["in.jpg", "sub/x.jpg", str(tree / "in.jpg")]))
    assert [d.context.images for d in ok] == [(str((tree / p).resolve()),) for p in ("in.jpg", "sub/x.jpg", "in.jpg")]
    for i, bad in enumerate(["../outside/secret.jpg", str(tree.parent / "outside" / "secret.jpg"), "link.jpg"]):
        path = _demos(tree / f"bad{i}.jsonl", ["in.jpg", bad])
        with pytest.raises(ExternalPathError, match=rf"{path}:2: field 'context.images\[0\]': "):
            load_demos_jsonl(path)
        assert len(load_demos_jsonl(path, allow_external_paths=True)) == 2


def test_demonstration_errors_name_the_file_line_after_blank_lines(tree):
    path = _demos(tree / "gap.jsonl", ["in.jpg", "../outside/secret.jpg"])
    first, second = path.read_text().splitlines()
    path.write_text(f"{first}\n\n{second}\n")  # the escaping row is on line 3 of the file, the 2nd row
    with pytest.raises(ExternalPathError, match=rf"{path}:3: field 'context.images\[0\]': "):
        load_demos_jsonl(path)
    path.write_text(f"\n{first}\n\n{second.replace('[[0.0, 1.0]', '[[0.0]')}\n")  # a bad action on line 4
    with pytest.raises(ValueError, match=rf"{path}:4: "):
        load_demos_jsonl(path)
