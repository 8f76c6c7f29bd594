"""``validate(path)``: detect a dataset (``dataset.json``) or a records folder (``index.json``) and check it.

Validation only reads: Zarr stores are opened read-only and nothing is written into ``path``. With ``plots=DIR``
the report (``report.json``, ``report.txt``) and two histograms (keyframes per episode, mask coverage) are written
into ``DIR``.
"""

from __future__ import annotations

from pathlib import Path

from dynarend_data.formats import DatasetManifest, RecordsIndex
from dynarend_data.progress import note
from dynarend_data.validate.config import ValidateConfig
from dynarend_data.validate.dataset_checks import check_dataset
from dynarend_data.validate.records_checks import check_records
from dynarend_data.validate.report import ValidationReport

__all__ = ["detect_kind", "validate", "write_plots"]


def detect_kind(path: Path) -> str:
    """Return ``"dataset"`` (``dataset.json`` inside), ``"records"`` (``index.json`` inside) or ``"unknown"``."""
    path = Path(path)
    if (path / DatasetManifest.FILENAME).is_file():
        return "dataset"
    if (path / RecordsIndex.FILENAME).is_file():
        return "records"
    if path.is_dir() and any(path.glob("shard-*.tar")):
        return "records"  # an index that is missing is itself a finding
    return "unknown"


def validate(path: Path, *, plots: Path | None = None, config: ValidateConfig | None = None) -> ValidationReport:
    """Check a dataset or a records folder and return the report (``report.ok``: no error).

    Args:
        path: a dataset folder (with ``dataset.json``) or a records folder (with ``index.json``).
        plots: a folder to write ``report.json``, ``report.txt``, ``keyframes_per_episode.png`` and
            ``mask_coverage.png`` into (created; needs matplotlib); None writes nothing.
        config: thresholds (:class:`~dynarend_data.validate.config.ValidateConfig` defaults when None).

    Returns:
        The report. A path that is neither kind gives a report with one error.
    """
    path = Path(path)
    cfg = config or ValidateConfig()
    kind = detect_kind(path)
    report = ValidationReport(target=path)
    if kind == "dataset":
        report.kind = "dataset"
        note(f"checking the dataset {path}: schemas, files, checksums, geometry and time")
        check_dataset(path, report, cfg)
    elif kind == "records":
        report.kind = "records"
        note(f"checking the records {path}: index, shard checksums and every sample")
        check_records(path, report, cfg)
    elif not path.exists():
        report.error("files", path, "no such file or folder (expected a dataset or a records folder)")
    else:
        report.error("files", path, f"not a dataset (no {DatasetManifest.FILENAME}) or a records folder (no "
                     f"{RecordsIndex.FILENAME} or shard-*.tar)")
    report.finish()
    if plots is not None:
        note(f"writing the report and plots to {plots}")
        write_plots(report, Path(plots))
    return report


def write_plots(report: ValidationReport, out: Path) -> list[Path]:
    """Write the report and its histograms into ``out``; the plot paths are added to ``report.plots``.

    Args:
        report: a finished report.
        out: the folder (created).

    Returns:
        The plot files written (a histogram with no data is skipped, with an info finding).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    specs = (
        ("keyframes_per_episode", "keyframes per episode", "episodes", 1.0),
        ("mask_coverage", "mask coverage (fraction of valid pixels per view)", "views", None),
    )
    for name, xlabel, ylabel, width in specs:
        values = report.series.get(name) or []
        if not values:
            report.info("plots", out, f"{name}.png not drawn: no values")
            continue
        fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
        if width is not None:
            lo, hi = int(min(values)), int(max(values))
            bins: list[float] | int = [b - 0.5 for b in range(lo, hi + 2)]
        else:
            bins = [i / 20 for i in range(21)]
        ax.hist(values, bins=bins, color="#4477aa", edgecolor="white")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{report.target.name}: {len(values)} {ylabel}")
        fig.tight_layout()
        path = out / f"{name}.png"
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    report.plots.extend(written)
    (out / "report.json").write_text(report.to_json(), encoding="utf-8")
    (out / "report.txt").write_text(report.to_text(), encoding="utf-8")
    return written
