"""Records merged from recordings that each fitted their own ``workspace: auto`` box name the union (issue 16).

``dynarend run`` resolves ``auto`` once per recording (one task each); scenes in different places fit different
boxes, and one model grid needs one box, so the merged records and dataset name the union of the boxes, inside
which every part's points lie. Boxes set explicitly that differ stay an error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fixtures.workspace_scenes import ingested, moved, translation

from dynarend_data.errors import RecordsError
from dynarend_data.formats.records import RecordsIndex
from dynarend_data.records.build import build_records
from dynarend_data.records.config import RecordsConfig
from dynarend_data.records.merge import merge_records
from dynarend_data.records.reader import RecordsDataset

CFG = dict(resolution=24, max_points=600, generated_views=0, frames="keyframes", shard_size=400_000)


@pytest.fixture(scope="module")
def parts(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path]]:
    root = tmp_path_factory.mktemp("merge_ws")
    ds, _ = ingested(root / "scene")
    out = []
    for i, dx in enumerate((0.8, 1.1)):  # two recordings in two places, both outside PerAct's box
        moved_ds = moved(ds, root / f"ds{i}", translation(x=dx))
        build_records(RecordsConfig(**CFG), moved_ds, root / f"rec{i}")
        out.append(root / f"rec{i}")
    return root, out


def test_auto_boxes_merge_into_their_union(parts: tuple[Path, list[Path]]) -> None:
    root, recs = parts
    boxes = [RecordsIndex.load(r / RecordsIndex.FILENAME).workspace for r in recs]
    assert all(b is not None and b.setting == "auto" and b.resolved == "fitted" for b in boxes)
    assert boxes[0].lower != boxes[1].lower  # type: ignore[union-attr]
    report = merge_records(recs, root / "merged", dataset_hash="x")
    index = RecordsIndex.load(root / "merged" / RecordsIndex.FILENAME)
    lo = np.minimum(*(np.array(b.lower) for b in boxes))  # type: ignore[union-attr]
    hi = np.maximum(*(np.array(b.upper) for b in boxes))  # type: ignore[union-attr]
    assert index.workspace is not None and np.allclose(index.workspace.lower, lo) and np.allclose(
        index.workspace.upper, hi)
    assert index.config["workspace_min"] == list(index.workspace.lower)
    assert len(report.notes) == 1 and "union" in report.notes[0]
    n = 0
    for s in RecordsDataset(root / "merged", decode="numpy"):
        p = s["points"].astype(np.float64)
        assert (p >= lo - 1e-3).all() and (p <= hi + 1e-3).all()
        n += 1
    assert n == index.total_samples == sum(RecordsIndex.load(r / RecordsIndex.FILENAME).total_samples for r in recs)


def test_an_explicit_box_does_not_merge_with_fitted_ones(parts: tuple[Path, list[Path]], tmp_path: Path) -> None:
    root, recs = parts
    ds = root / "ds0"
    build_records(RecordsConfig(**CFG, workspace=((0.0, -1.0, 0.0), (1.9, 1.0, 1.9))), ds, tmp_path / "explicit")
    with pytest.raises(RecordsError, match="records of different configs do not merge"):
        merge_records([tmp_path / "explicit", recs[1]], tmp_path / "merged", dataset_hash="x")
