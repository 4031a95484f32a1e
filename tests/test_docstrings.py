"""Every public function, class and method of the covered packages has a docstring.

Public means: the name and every enclosing class name do not start with ``_``. Covered are the packages that
pass today; ``models``, ``encore``, ``sim``, ``recipe`` and ``cli`` join the list once theirs are written.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "rbencore_nav"
COVERED = ("core", "metrics", "evaluation", "datasets", "vqa", "viz")


def _undocumented(path: Path) -> list[str]:
    out: list[str] = []

    def walk(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) \
                    and not child.name.startswith("_"):
                if ast.get_docstring(child) is None:
                    out.append(f"{path.relative_to(PACKAGE.parent)}:{child.lineno} {prefix}{child.name}")
                if isinstance(child, ast.ClassDef):
                    walk(child, f"{prefix}{child.name}.")

    walk(ast.parse(path.read_text(encoding="utf-8")), "")
    return out


@pytest.mark.parametrize("package", COVERED)
def test_public_api_has_docstrings(package: str) -> None:
    files = sorted((PACKAGE / package).rglob("*.py"))
    assert files, f"no modules under {package}"
    missing = [m for f in files for m in _undocumented(f)]
    assert not missing, "public names without a docstring:\n" + "\n".join(missing)
