"""Adapter and base-weight files follow the process umask; a full disk at adapter save leaves nothing partial
(a small tmpfs, mounted when the tests run as root; skipped with the reason elsewhere)."""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.importorskip("torch")

from rbencore_nav.core.records import NAVIGATION_PRIMITIVES  # noqa: E402
from rbencore_nav.core.staging import staged_folder  # noqa: E402
from rbencore_nav.models.reasoner import Qwen3VLReasoner  # noqa: E402


@pytest.fixture(scope="module")
def reasoner(tiny_ckpt):
    return Qwen3VLReasoner.create(tiny_ckpt, primitive_types=NAVIGATION_PRIMITIVES, domain="navigation")


@contextlib.contextmanager
def umask(mask: int) -> Iterator[None]:
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def _modes(folder: Path) -> dict[str, int]:
    return {p.name: stat.S_IMODE(p.stat().st_mode) for p in folder.iterdir()}


@pytest.mark.parametrize(("mask", "file_mode", "dir_mode"), [(0o022, 0o644, 0o755), (0o027, 0o640, 0o750)])
def test_adapter_files_follow_the_umask(reasoner, tmp_path, mask, file_mode, dir_mode):
    with umask(mask):
        out = reasoner.save(tmp_path / "adapter")
    modes = _modes(out)
    assert "adapter_model.safetensors" in modes and "reasoner.json" in modes
    assert set(modes.values()) == {file_mode}
    assert stat.S_IMODE(out.stat().st_mode) == dir_mode
    assert [p.name for p in tmp_path.iterdir()] == ["adapter"]  # no staging folder left behind


def test_tiny_checkpoint_weights_follow_the_umask(tmp_path):
    from rbencore_nav.models.tiny import build_tiny_checkpoint, default_corpus

    with umask(0o022):
        out = build_tiny_checkpoint(tmp_path / "tiny", corpus_texts=default_corpus(0, 8), hidden=16, layers=1,
                                    heads=2, vocab_size=300, image_edge=32)
    assert _modes(out)["model.safetensors"] == 0o644 and set(_modes(out).values()) == {0o644}


def test_staged_folder_keeps_the_old_folder_on_failure(tmp_path):
    dest = tmp_path / "adapter"
    dest.mkdir()
    (dest / "old.txt").write_text("old")
    with pytest.raises(RuntimeError, match="boom"):
        with staged_folder(dest) as tmp:
            (tmp / "new.txt").write_text("partial")
            raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adapter"] and _modes(dest).keys() == {"old.txt"}
    with pytest.raises(OSError, match=rf"could not write {dest}: .*nothing was left"):
        with staged_folder(dest):
            raise RuntimeError("Error while serializing: I/O error: No space left on device (os error 28)")
    with staged_folder(dest) as tmp:
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adapter"] and _modes(dest).keys() == {"new.txt"}


@contextlib.contextmanager
def small_tmpfs(where: Path, size: int) -> Iterator[Path]:
    where.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True,
                         text=True, check=False) if shutil.which("mount") and os.geteuid() == 0 else None
    if res is None or res.returncode != 0:
        pytest.skip("needs to mount a small tmpfs (root with mount permission): "
                    + (res.stderr.strip() if res is not None else "not root or no mount command"))
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=False)


def test_full_disk_at_adapter_save_leaves_nothing_partial(reasoner, tmp_path):
    probe = reasoner.save(tmp_path / "probe")
    pages = sum(-(-f.stat().st_size // 4096) for f in probe.iterdir())
    with small_tmpfs(tmp_path / "fs", int(pages * 1.5) * 4096) as fs:
        first = reasoner.save(fs / "adapter")  # fits once
        before = {p.name: p.read_bytes() for p in first.iterdir()}
        with pytest.raises(OSError, match=rf"could not write {fs / 'adapter'}: .*nothing was left") as exc:
            reasoner.save(fs / "adapter")  # a second copy does not fit next to the first
        assert exc.value.errno == 28
        assert [p.name for p in fs.iterdir()] == ["adapter"]  # no staging folder, no partial files
        assert {p.name: p.read_bytes() for p in (fs / "adapter").iterdir()} == before
        with pytest.raises(OSError, match=rf"could not write {fs / 'other'}"):
            big = fs / "filler"
            big.write_bytes(b"\0" * (int(pages * 0.4) * 4096))
            reasoner.save(fs / "other")
        assert sorted(p.name for p in fs.iterdir()) == ["adapter", "filler"]
