"""The layout rules of docs/architecture.md, checked on the source: core/ imports nothing above
it and opens no files; only cli.py imports click."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "bemtrack_cli"
CORE_FILES = sorted((PACKAGE / "core").glob("*.py"))


def _imports(path: Path) -> list[tuple[int, str]]:
    """(level, module) of every import: level 0 absolute, 1 = from ., 2 = from .., ..."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [(0, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            found.append((node.level, node.module or ""))
    return found


@pytest.mark.parametrize("path", CORE_FILES, ids=lambda p: p.name)
def test_core_imports_nothing_above_it(path):
    upward = [(level, module) for level, module in _imports(path)
              if level >= 2 or (level == 0 and module.startswith("bemtrack_cli")
                                and not module.startswith("bemtrack_cli.core"))]
    assert not upward, f"{path.name} imports above core: {upward}"
    assert not any(module.split(".")[0] in ("click", "yaml", "imageio", "pydicom")
                   for level, module in _imports(path) if level == 0)


@pytest.mark.parametrize("path", CORE_FILES, ids=lambda p: p.name)
def test_core_opens_no_files(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    calls = {node.func.id if isinstance(node.func, ast.Name) else node.func.attr
             for node in ast.walk(tree) if isinstance(node, ast.Call)
             and isinstance(node.func, (ast.Name, ast.Attribute))}
    assert not calls & {"open", "read_text", "write_text", "imread", "imwrite", "savez", "load"}


def test_only_the_cli_modules_import_click():
    users = {p.name for p in PACKAGE.rglob("*.py")
             if any(module.split(".")[0] == "click" for level, module in _imports(p) if level == 0)}
    assert users <= {"cli.py", "cardiac_cli.py"}, users
