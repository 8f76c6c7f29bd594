"""The result of ``dynarend validate``: findings (error / warning / info), summary figures, readable and JSON forms.

A target is *sound* when the report holds no error. Warnings point at data that is usable but suspicious (a sync
offset beyond half a frame period, few keyframes); info findings carry figures worth reading (the cross-camera
depth agreement of each camera pair, the fraction of frames whose end effector a camera sees).
"""

from __future__ import annotations

import json
import statistics
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = ["SEVERITIES", "Finding", "Severity", "ValidationReport", "load_manifest", "summary_stats"]

Severity = Literal["error", "warning", "info"]
SEVERITIES: tuple[Severity, ...] = ("error", "warning", "info")

#: At most this many findings of one check and severity per path; the rest are counted in one closing finding.
MAX_PER_PATH = 10


@dataclass(frozen=True)
class Finding:
    """One thing validation found.

    Attributes:
        severity: ``"error"`` (the target is not sound), ``"warning"`` (suspicious) or ``"info"`` (a figure).
        check: the check that found it (``"shards"``, ``"cross_camera"``, ...).
        path: the file, folder or array it is about, relative to the validated folder where possible.
        message: what was expected and what was found.
    """

    severity: Severity
    check: str
    path: str
    message: str

    def to_dict(self) -> dict[str, str]:
        """Return the finding as a JSON-ready mapping."""
        return {"severity": self.severity, "check": self.check, "path": self.path, "message": self.message}


@dataclass
class ValidationReport:
    """Everything ``validate`` found in one dataset or records folder.

    Attributes:
        target: the validated folder.
        kind: ``"dataset"`` (a ``dataset.json`` folder), ``"records"`` (an ``index.json`` folder) or ``"unknown"``.
        findings: in the order found.
        summary: counts and figures (episodes, frames, shards, samples, per-pair cross-camera agreement, ...).
        checks: names of the checks that ran.
        plots: plot files written (with ``plots=DIR``).
        series: raw values behind the plots (keyframes per episode, mask coverage per view); not in the JSON.
    """

    target: Path
    kind: Literal["dataset", "records", "unknown"] = "unknown"
    findings: list[Finding] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    checks: list[str] = field(default_factory=list)
    plots: list[Path] = field(default_factory=list)
    series: dict[str, list[float]] = field(default_factory=dict)
    _per_path: Counter[tuple[Severity, str, str]] = field(default_factory=Counter, repr=False)

    # ------------------------------------------------------------------------------------------------ adding

    def rel(self, path: Path | str) -> str:
        """Return ``path`` relative to the target when it lies inside it (``"."`` for the target itself)."""
        p = Path(path)
        try:
            r = p.relative_to(self.target)
        except ValueError:
            return str(p)
        return str(r) if str(r) != "." else "."

    def add(self, severity: Severity, check: str, path: Path | str, message: str) -> None:
        """Record a finding (at most :data:`MAX_PER_PATH` per check, severity and path; the rest are counted)."""
        if severity not in SEVERITIES:
            raise ValueError(f"severity: expected one of {SEVERITIES}, found {severity!r}")
        if check not in self.checks:
            self.checks.append(check)
        where = self.rel(path)
        key = (severity, check, where)
        self._per_path[key] += 1
        if self._per_path[key] <= MAX_PER_PATH:
            self.findings.append(Finding(severity, check, where, message))

    def error(self, check: str, path: Path | str, message: str) -> None:
        """Record an error: the target is not sound."""
        self.add("error", check, path, message)

    def warning(self, check: str, path: Path | str, message: str) -> None:
        """Record a warning: usable but suspicious."""
        self.add("warning", check, path, message)

    def info(self, check: str, path: Path | str, message: str) -> None:
        """Record an informational figure."""
        self.add("info", check, path, message)

    def ran(self, check: str) -> None:
        """Note that ``check`` ran (whether or not it found anything)."""
        if check not in self.checks:
            self.checks.append(check)

    def finish(self) -> None:
        """Add one closing finding per (severity, check, path) whose findings were capped."""
        for (severity, check, where), n in sorted(self._per_path.items()):
            if n > MAX_PER_PATH:
                self.findings.append(
                    Finding(severity, check, where, f"and {n - MAX_PER_PATH} more {severity}(s) of this check here")
                )
                self._per_path[(severity, check, where)] = MAX_PER_PATH

    # ---------------------------------------------------------------------------------------------- reading

    @property
    def counts(self) -> dict[str, int]:
        """Findings per severity, the capped ones included."""
        out: dict[str, int] = dict.fromkeys(SEVERITIES, 0)
        for (severity, _, _), n in self._per_path.items():
            out[severity] += n
        return out

    @property
    def ok(self) -> bool:
        """Whether the target is sound (no error)."""
        return self.counts["error"] == 0

    @property
    def errors(self) -> list[Finding]:
        """The error findings."""
        return [f for f in self.findings if f.severity == "error"]

    @property
    def warnings(self) -> list[Finding]:
        """The warning findings."""
        return [f for f in self.findings if f.severity == "warning"]

    def of(self, check: str, severity: Severity | None = None) -> list[Finding]:
        """Return the findings of one check (and severity)."""
        return [f for f in self.findings if f.check == check and (severity is None or f.severity == severity)]

    def to_dict(self) -> dict[str, Any]:
        """Return the report as a JSON-ready mapping."""
        return {
            "target": str(self.target),
            "kind": self.kind,
            "sound": self.ok,
            "counts": self.counts,
            "checks": list(self.checks),
            "summary": self.summary,
            "findings": [f.to_dict() for f in self.findings],
            "plots": [str(p) for p in self.plots],
        }

    def to_json(self) -> str:
        """Return the report as indented JSON (keys: target, kind, sound, counts, checks, summary, findings, plots)."""
        return json.dumps(self.to_dict(), indent=2, default=_json_default) + "\n"

    def to_text(self, *, infos: bool = True) -> str:
        """Return the report as a readable table: a verdict line, the findings, then the summary.

        Args:
            infos: include the info findings (the figures); errors and warnings are always listed.
        """
        c = self.counts
        verdict = "sound" if self.ok else "NOT SOUND"
        lines = [
            f"validate {self.target} ({self.kind}): {verdict}: {c['error']} error(s), {c['warning']} warning(s), "
            f"{c['info']} info"
        ]
        order = {s: i for i, s in enumerate(SEVERITIES)}
        rows = sorted(
            (f for f in self.findings if infos or f.severity != "info"), key=lambda f: order[f.severity]
        )
        if rows:
            w_check = max(len("CHECK"), *(len(f.check) for f in rows))
            w_path = min(48, max(len("PATH"), *(len(f.path) for f in rows)))
            lines.append("")
            lines.append(f"{'SEVERITY':<8}  {'CHECK':<{w_check}}  {'PATH':<{w_path}}  MESSAGE")
            for f in rows:
                lines.append(f"{f.severity:<8}  {f.check:<{w_check}}  {f.path:<{w_path}}  {f.message}")
        if self.summary:
            lines.append("")
            lines.append("summary:")
            width = max(len(k) for k in self.summary)
            for k, v in self.summary.items():
                lines.append(f"  {k:<{width}}  {_short(v)}")
        if self.plots:
            lines.append("")
            lines.append("plots: " + ", ".join(str(p) for p in self.plots))
        return "\n".join(lines) + "\n"


def _json_default(obj: Any) -> Any:
    """Serialise numpy scalars and paths in the summary."""
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item"):
        return obj.item()
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _short(value: Any) -> str:
    """Return a summary value on one line (dicts as ``k=v`` pairs, floats with 4 significant digits)."""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict):
        return ", ".join(
            f"{k}: {{{_short(v)}}}" if isinstance(v, dict) else f"{k}={_short(v)}" for k, v in value.items()
        )
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_short(v) for v in value) + "]"
    return str(value)


def load_manifest(cls: type[Any], path: Path, report: ValidationReport, *, required: bool = True) -> Any:
    """Load a manifest; record an error (``manifest``, or ``files`` when missing) and return None on failure."""
    from dynarend_data.errors import DynarendError

    if not path.is_file():
        if required:
            report.error("files", path, f"expected a {cls.FORMAT} manifest, found no such file")
        return None
    try:
        return cls.load(path)
    except DynarendError as err:
        report.error("manifest", path, str(err).removeprefix(f"{path}: "))
        return None


def summary_stats(values: Sequence[float]) -> dict[str, float]:
    """Return ``{"min", "median", "max"}`` of a non-empty sequence (a summary figure)."""
    return {"min": float(min(values)), "median": float(statistics.median(values)), "max": float(max(values))}
