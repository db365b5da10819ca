"""A module of drivefx_core over 500 lines says in its docstring why it is one job (issue #26).

The rule is docs/architecture.md's. The reason is a line of the module's docstring that
starts with :data:`MARKER` (``One job:``) and goes on with the reason on that line,
for example::

    One job: the measurements ``drivefx bench`` reports. Each section is one of them ...

A comment, a function's docstring or a bare ``One job:`` does not count. The test
parses every module with ``ast``; it imports nothing of drivefx_core.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "drivefx_core"
MAX_LINES = 500
MARKER = "One job:"

#: Modules over MAX_LINES, or about to be (uncommitted work), whose reason another engineer
#: is writing (issue #26). Remove an entry when its docstring has the marker: a test fails
#: on an entry whose module has its reason now, or is gone.
PENDING_REASON: frozenset[str] = frozenset()


def line_count(path: Path) -> int:
    return len(path.read_text(encoding="utf-8").splitlines())


def one_job_reason(path: Path) -> str | None:
    """The reason after ``One job:`` on a line of the module docstring, or None."""
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"), str(path))) or ""
    for line in doc.splitlines():
        line = line.strip()
        if line.startswith(MARKER) and line[len(MARKER):].strip():
            return line[len(MARKER):].strip()
    return None


def long_modules(root: Path = ROOT) -> dict[str, int]:
    """``{path relative to root: lines}`` of every module of the package over MAX_LINES."""
    out = {}
    for path in sorted((root / PACKAGE).rglob("*.py")):
        n = line_count(path)
        if n > MAX_LINES:
            out[path.relative_to(root).as_posix()] = n
    return out


def without_reason(root: Path = ROOT) -> list[str]:
    """The modules over MAX_LINES whose docstring gives no one-job reason, with their lengths."""
    return [f"{rel} ({n} lines)" for rel, n in long_modules(root).items()
            if one_job_reason(root / rel) is None]


def test_every_long_module_says_why_it_is_one_job():
    missing = [m for m in without_reason() if m.split(" (")[0] not in PENDING_REASON]
    assert missing == [], (
        f"split these modules, or start a line of the module docstring with {MARKER!r} and say "
        f"why each is one job (docs/architecture.md): {missing}"
    )


def test_pending_entries_are_still_needed():
    stale = [rel for rel in sorted(PENDING_REASON)
             if not (ROOT / rel).is_file() or one_job_reason(ROOT / rel) is not None]
    assert stale == [], f"remove these from PENDING_REASON in {__file__}: {stale}"


def _module(root: Path, name: str, doc: str, lines: int) -> Path:
    """A module of ``lines`` lines: the docstring ``doc``, then assignments."""
    path = root / PACKAGE / name
    path.parent.mkdir(parents=True, exist_ok=True)
    head = f'"""{doc}"""\n'
    body = "".join(f"x{i} = {i}\n" for i in range(lines - len(head.splitlines())))
    path.write_text(head + body, encoding="utf-8")
    assert line_count(path) == lines
    return path


def test_the_check_fails_on_a_long_module_without_a_reason(tmp_path):
    _module(tmp_path, "short.py", "Short.", MAX_LINES)  # exactly the limit: fine
    _module(tmp_path, "long.py", "Long, and says nothing.", MAX_LINES + 1)
    _module(tmp_path, "reasoned.py", "Long.\n\nOne job: the one thing it does, said here.\n", 800)
    _module(tmp_path, "sub/indented.py", "Long.\n\n    One job: indented in the docstring.\n", 600)
    _module(tmp_path, "bare.py", "Long.\n\nOne job:\n", 600)  # a marker without a reason
    _module(tmp_path, "inline.py", "Long. One job: not at the start of a line.", 600)
    commented = _module(tmp_path, "commented.py", "Long.", 600)
    commented.write_text("# One job: a comment is not the docstring\n" + commented.read_text())
    func = tmp_path / PACKAGE / "func.py"
    func.write_text('def f():\n    """One job: a function\'s docstring is not the module\'s."""\n'
                    + "x = 1\n" * 600)
    assert without_reason(tmp_path) == [
        "drivefx_core/bare.py (600 lines)",
        "drivefx_core/commented.py (601 lines)",
        "drivefx_core/func.py (602 lines)",
        "drivefx_core/inline.py (600 lines)",
        "drivefx_core/long.py (501 lines)",
    ]
    assert one_job_reason(tmp_path / PACKAGE / "reasoned.py") == "the one thing it does, said here."
