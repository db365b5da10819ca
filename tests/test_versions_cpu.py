"""Every trial records its CPU and the commit of drivefx it ran, and a study whose trials ran on
different CPUs says so.

Another CPU trains the same trial (same code, same fingerprint) to other numbers
(docs/reproducing-the-paper.md, "Same settings, another CPU").
"""

from __future__ import annotations

from pathlib import Path

from drivefx_core.provenance import cpu_description, versions
from drivefx_core.report.data import ArmData, StudyData, TrialData


def test_versions_name_the_cpu():
    cpu = versions()["cpu"]
    assert cpu == cpu_description() and cpu != "unknown"
    model, capability, *flags = cpu.split("; ")
    assert model and capability  # e.g. "AMD EPYC; AVX512; avx512_bf16"


def _study(cpus: list[str | None]) -> StudyData:
    trials = [TrialData(label="a", extractor="a", seed=i, folder=Path("."), rel_folder=f"a/seed_{i}",
                        state="done", versions=None if cpu is None else {"torch": "2.14.1", "cpu": cpu})
              for i, cpu in enumerate(cpus)]
    return StudyData(path=Path("."), record={}, arms=[ArmData(label="a", extractor="a", pretrained=False, folder="a",
                                                              trials=trials)])


def test_the_report_lists_every_cpu_the_trials_ran_on():
    mixed = _study(["AMD EPYC; AVX512; avx512_bf16", "Intel(R) Xeon(R) Processor; AVX512", None])
    assert mixed.versions()["cpu"] == ["AMD EPYC; AVX512; avx512_bf16", "Intel(R) Xeon(R) Processor; AVX512"]
    assert _study(["AMD EPYC; AVX512", "AMD EPYC; AVX512"]).versions()["cpu"] == ["AMD EPYC; AVX512"]
    assert "cpu" not in _study([None, None]).versions()  # trials from before drivefx recorded it


def _git(repo: Path, *args: str) -> str:
    import subprocess

    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True,
                          text=True).stdout.strip()


def _repo(root: Path, package: str) -> Path:
    """A git repository at ``root`` with one committed file in ``package`` (a relative folder)."""
    pkg = root / package
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("x = 1\n")
    _git(root, "init", "-q")
    _git(root, "add", ".")
    _git(root, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "one")
    return pkg


def test_a_checkout_of_drivefx_records_its_commit_and_whether_it_was_edited(tmp_path):
    from drivefx_core.provenance import checkout_commit

    pkg = _repo(tmp_path / "drivefx", "drivefx_core")
    sha = _git(tmp_path / "drivefx", "rev-parse", "HEAD")
    assert checkout_commit(pkg) == sha and len(sha) == 40
    (pkg / "__init__.py").write_text("x = 2\n")  # an edit not committed: not this commit's code
    assert checkout_commit(pkg) == f"{sha}-dirty"
    (pkg / "__init__.py").write_text("x = 1\n")
    (pkg / "notes.txt").write_text("untracked files do not change the code that runs\n")
    assert checkout_commit(pkg) == sha


def test_drivefx_installed_inside_another_repository_records_no_commit(tmp_path):
    from drivefx_core.provenance import checkout_commit

    # a virtual environment inside a user's project repository: its commit is not drivefx's
    pkg = _repo(tmp_path / "project", ".venv/lib/python3.11/site-packages/drivefx_core")
    assert checkout_commit(pkg) is None
    plain = tmp_path / "wheel" / "drivefx_core"  # an installed wheel, no repository at all
    plain.mkdir(parents=True)
    assert checkout_commit(plain) is None


def test_versions_record_the_running_codes_commit():
    from drivefx_core.provenance import source_commit

    assert versions()["drivefx_commit"] == source_commit()
