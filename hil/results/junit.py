"""A run's verdicts as JUnit XML (``hil run --junit FILE``), for the test report of a CI.

One ``<testsuite>`` named after the scenario and its variant, one ``<testcase>`` per verdict of
the report (``classname`` ``hil.<scenario>.<variant>``, ``name`` the verdict's target and what it
measured), a failed verdict with a ``<failure>`` that gives its value, its limit and, where the
report has one, its reason. A run whose outcome is not ``ok`` (a process died, an incident
stopped it) adds one more testcase, ``run_outcome``, with an ``<error>`` saying why: a CI shows it
even where every verdict passed. Written with :mod:`xml.etree.ElementTree`; any JUnit reader
(junitparser, Jenkins, GitLab, GitHub's test-report actions) reads it.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["OUTCOME_CASE", "junit_xml", "write_junit"]

#: the name of the testcase that a failed run adds (see the module's docstring)
OUTCOME_CASE = "run_outcome"


def _number(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, float) and math.isfinite(value):
        return f"{value:.6g}"
    return str(value)


def junit_xml(report: Mapping[str, Any], *, duration_s: float | None = None) -> ET.Element:
    """The JUnit document of a ``hil run`` report: its ``<testsuites>`` root element.

    Parameters
    ----------
    report : mapping
        ``report.json`` as :func:`hil.results.report.build_report` returns it: ``scenario``,
        ``variant``, ``verdicts`` (each ``target``, ``what``, ``limit``, ``value``, ``pass``,
        optionally ``reason``), ``outcome`` and ``error``.
    duration_s : float, optional
        Wall time of the whole run (s), the suite's ``time``.
    """
    scenario = str(report.get("scenario", "scenario"))
    variant = str(report.get("variant", "default"))
    classname = f"hil.{scenario}.{variant}"
    suite = ET.Element("testsuite", name=f"hil run {scenario} {variant}")
    failures = errors = 0
    cases = 0
    for v in report.get("verdicts") or []:
        cases += 1
        name = f"{v.get('target')}: {v.get('what')}" if v.get("what") else str(v.get("target"))
        case = ET.SubElement(suite, "testcase", classname=classname, name=name, time="0")
        if not v.get("pass"):
            failures += 1
            message = f"{_number(v.get('value'))} against a limit of {_number(v.get('limit'))}"
            if v.get("reason"):
                message += f": {v['reason']}"
            failure = ET.SubElement(case, "failure", message=message, type="verdict")
            failure.text = message
    if report.get("outcome") != "ok":
        cases += 1
        errors += 1
        case = ET.SubElement(suite, "testcase", classname=classname, name=OUTCOME_CASE, time="0")
        message = f"run {report.get('outcome')}: {report.get('error') or 'no reason given'}"
        error = ET.SubElement(case, "error", message=message, type="run")
        error.text = message
    suite.set("tests", str(cases))
    suite.set("failures", str(failures))
    suite.set("errors", str(errors))
    suite.set("skipped", "0")
    if duration_s is not None:
        suite.set("time", f"{duration_s:.3f}")
    root = ET.Element("testsuites")
    root.append(suite)
    ET.indent(root)
    return root


def write_junit(path: Path, report: Mapping[str, Any], *, duration_s: float | None = None) -> None:
    """Write :func:`junit_xml` of ``report`` to ``path`` (UTF-8, with the XML declaration)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    document = ET.ElementTree(junit_xml(report, duration_s=duration_s))
    document.write(path, encoding="utf-8", xml_declaration=True)
