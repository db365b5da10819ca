"""Shared fixtures: real entry-point plugins made on disk, and subprocess CLI runs."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

# Headless, real rendering (see docs/scenarios.md): never the blank "dummy" driver.
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]


def make_plugin_dist(root: Path, dist: str, module: str, source: str, ep_name: str | None = None) -> Path:
    """Write an installed-looking distribution (module + dist-info with a ``drivefx`` entry point).

    importlib.metadata discovers it like a pip-installed package once ``root``
    is on ``sys.path`` (or ``PYTHONPATH``): the real entry-point path, no mocks.
    """
    root.mkdir(parents=True, exist_ok=True)
    (root / f"{module}.py").write_text(textwrap.dedent(source))
    info = root / f"{dist.replace('-', '_')}-0.0.1.dist-info"
    info.mkdir(exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.0.1\n")
    (info / "entry_points.txt").write_text(f"[drivefx]\n{ep_name or module} = {module}\n")
    return root


@pytest.fixture
def plugin_path(tmp_path, monkeypatch):
    """A folder on sys.path where tests create plugin distributions."""
    root = tmp_path / "site"
    root.mkdir()
    monkeypatch.syspath_prepend(str(root))
    return root


def run_cli(*args: str, env: dict[str, str] | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    """Run the installed ``drivefx`` console script for real."""
    exe = Path(sys.executable).with_name("drivefx")
    full_env = {**os.environ, **(env or {})}
    return subprocess.run(
        [str(exe), *args], capture_output=True, text=True, env=full_env, timeout=timeout
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """The CLI refused with exit 2, one line on stderr, no traceback; return the line."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture(scope="session")
def tiny_robust_study(tmp_path_factory):
    """A tiny really trained study (tests/tiny_studies.py): its folder, report not built."""
    from drivefx_core.study import compare
    from tests.tiny_studies import EXTRACTORS, SEEDS, STEPS, overrides

    out = tmp_path_factory.mktemp("robust") / "study"
    compare(EXTRACTORS, steps=STEPS, seeds=SEEDS, scenario="paper", out=out, overrides=overrides())
    return out


@pytest.fixture(scope="session")
def tiny_robust_matrix(tiny_robust_study):
    """The full robustness matrix of ``tiny_robust_study``: (plan, record, seconds it took)."""
    import time

    from drivefx_core.robustness.matrix import plan_robustness, run_robustness
    from tests.tiny_studies import REPS

    plan = plan_robustness(tiny_robust_study)
    t0 = time.perf_counter()
    record = run_robustness(plan, reps=REPS)
    return plan, record, time.perf_counter() - t0
