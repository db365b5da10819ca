"""WEAK cases of the newcomer pass (issue #27; ../shared/notes/newcomer-pass-2026-12-20.md)."""

from __future__ import annotations

import pytest

from drivefx_core.errors import ConfigError


@pytest.fixture
def no_extractor_builds(monkeypatch):
    """Fail the test if planning builds an extractor (the slow part of planning)."""
    import drivefx_core.study.plan as plan

    def built(*_a, **_k):
        raise AssertionError("an extractor was built before --out was checked")

    monkeypatch.setattr(plan, "validate_extractor", built)


@pytest.mark.parametrize("kind", ["file", "under_a_file", "not_empty", "dev_null"])
def test_o02_a_wrong_out_is_refused_before_any_extractor_is_built(tmp_path, no_extractor_builds, kind):
    from drivefx_core.study import plan_study

    if kind == "file":
        out = tmp_path / "afile"
        out.write_text("x")
    elif kind == "under_a_file":
        (tmp_path / "afile").write_text("x")
        out = tmp_path / "afile" / "study"
    elif kind == "not_empty":
        out = tmp_path / "notes"
        out.mkdir()
        (out / "todo.txt").write_text("x")
    else:
        out = "/dev/null"
    with pytest.raises(ConfigError, match="is a file|not empty and holds no drivefx study"):
        plan_study(["nature_cnn"], steps=128, seeds=1, out=out)
    if kind == "under_a_file":
        assert not out.exists()
