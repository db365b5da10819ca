"""Reports of a study: learning curves, survival time, aggregate statistics with
bootstrap confidence intervals, cost, attention maps and episode animations,
in one self-contained HTML page (``drivefx report STUDY``; docs/reports.md).

>>> from drivefx_core.report import build_report
>>> rep = build_report("studies/paper")        # writes studies/paper/report/
>>> rep.html, rep.warnings

Submodules import matplotlib, torch and rliable only when a report is built.
"""

from __future__ import annotations

from drivefx_core.report.build import (
    REPORT_DIR,
    Report,
    build_report,
    default_report_dir,
    report_after_compare,
)

__all__ = ["REPORT_DIR", "Report", "build_report", "default_report_dir", "report_after_compare"]
