"""No trial file name is spelled outside drivefx_core/trialfolder (issue 26).

A string literal equal to a trial file name, or a path ending in one
(``"*/seed_*/status.json"``), anywhere in drivefx_core but the trialfolder
package fails this test: the names live in ``trialfolder/names.py`` and every
read and write goes through it. Prose (messages, docstrings) may mention them.
"""

from __future__ import annotations

import ast

from drivefx_core.trialfolder import TRIAL_FILE_NAMES
from tests.conftest import REPO

CORE = REPO / "drivefx_core"
OWNER = CORE / "trialfolder"


def _literals(path):
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    docstrings = {
        id(node.body[0].value) for node in ast.walk(tree)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
        and node.body and isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant)
    }
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            yield node.lineno, node.value


def offending(root=CORE) -> list[str]:
    found = []
    for path in sorted(root.rglob("*.py")):
        if OWNER in path.parents:
            continue
        for line, value in _literals(path):
            if any(value == n or value.endswith("/" + n) for n in TRIAL_FILE_NAMES):
                found.append(f"{path.relative_to(root)}:{line}: {value!r}")
    return found


def test_no_trial_file_name_literal_outside_the_trialfolder_package():
    assert offending() == [], "use the names of drivefx_core.trialfolder instead"


def test_the_check_sees_a_literal(tmp_path):
    (tmp_path / "m.py").write_text('"""doc mentions status.json"""\nX = "model.zip"\nY = f"{1} status.json"\n'
                                   'Z = "*/seed_*/evaluation.json"\n')
    assert [f.split(": ", 1)[1] for f in offending(tmp_path)] == ["'model.zip'", "'*/seed_*/evaluation.json'"]
