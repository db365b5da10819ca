"""Every trial records its CPU, and a study whose trials ran on different CPUs says so.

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
