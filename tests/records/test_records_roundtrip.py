"""Round trip: dataset -> build_records -> reader (ours, webdataset, wids): every array equals its source."""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import cv2
import jsonschema
import numpy as np
import pytest
import torch

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.formats.augment import AugmentTrajectory
from dynarend_data.formats.keyframes import KeyframesManifest
from dynarend_data.formats.records import RecordsIndex
from dynarend_data.geometry.cameras import CameraIntrinsics
from dynarend_data.records.build import build_records
from dynarend_data.records.config import RecordsConfig, resolve_records_workspace
from dynarend_data.records.layout import check_sample, describe_sample, member_prefix, sample_schema
from dynarend_data.records.reader import RecordsDataset
from dynarend_data.records.samples import _seed, plan_samples


def _episode(dataset: Path) -> EpisodeReader:
    return EpisodeReader(next((dataset / "episodes").iterdir()))


def _strict_next(kf: KeyframesManifest, t: int) -> int:
    later = [k for k in kf.keyframes if k > t]
    return later[0] if later else t


def _fuse_reference(reader: EpisodeReader, t: int, cfg: RecordsConfig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The input cloud of frame ``t`` from the reader's own depth in metres, fused as the records doc says."""
    from dynarend_data.geometry.pointcloud import View, Workspace, fuse_views

    views = [View(reader.depth_m(c, t), reader.rgb(c, t), reader.intrinsics(c), reader.T_base_cam(c, t), c)
             for c in reader.cameras]
    cloud = fuse_views(views, workspace=Workspace.from_bounds(*cfg.bounds), voxel_size=cfg.voxel_size or None,
                       drop_flying=cfg.drop_flying, max_points=cfg.max_points, seed=seed)
    return cloud.points.astype(np.float32), cloud.colors.astype(np.uint8)


def _resized(intr: CameraIntrinsics, R: int, rgb: np.ndarray, depth: np.ndarray):
    K, op = intr.resize_short_edge_center_crop(R)
    return K.K, op.apply(rgb, "area"), op.apply(depth, "nearest")


@pytest.fixture(scope="module")
def samples(built_records):
    _, out, _ = built_records
    return list(RecordsDataset(out, decode="numpy"))


def test_index_and_report(built_records, records_dataset):
    cfg, out, report = built_records
    index = RecordsIndex.load(out / "index.json")
    reader = _episode(records_dataset)
    assert index.total_samples == report.samples == reader.frame_count == 25
    assert len(index.shards) == report.shards >= 3
    for s in index.shards:
        data = (out / s.name).read_bytes()
        assert len(data) == s.bytes and hashlib.sha256(data).hexdigest() == s.sha256
    assert index.bytes_per_sample == pytest.approx(sum(s.bytes for s in index.shards) / 25)
    assert sorted(p.name for p in out.iterdir()) == sorted(["index.json", "records_config.json",
                                                            *(s.name for s in index.shards)])
    cfg_doc = json.loads((out / "records_config.json").read_text())
    resolved, _ = resolve_records_workspace(cfg, records_dataset)
    assert RecordsConfig(**cfg_doc["config"]) == resolved and cfg_doc["config_hash"] == index.config_hash
    assert report.skipped == []


def test_every_array_equals_its_source(samples, built_records, records_dataset):
    cfg, _, _ = built_records
    R = cfg.resolution
    reader = _episode(records_dataset)
    kf = KeyframesManifest.load(reader.path / "keyframes.json")
    state = reader.state()
    cams = reader.cameras
    assert [s["__key__"] for s in samples] == [f"{reader.id}/{t:06d}" for t in range(25)]
    schema = sample_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    for s in samples:
        meta = s["meta"]
        t = meta["frame"]
        k = _strict_next(kf, t)
        assert meta["next_keyframe"] == k and meta["cameras"] == cams
        assert meta["t_ns"] == int(state["t_ns"][t]) and meta["instruction"] == reader.manifest.instruction
        assert check_sample(s) == []
        jsonschema.validate(describe_sample(s), schema)
        for prefix, frame in (("t", t), ("k", k)):
            for c, cam in enumerate(cams):
                K, rgb, units = _resized(reader.intrinsics(cam), R, reader.rgb(cam, frame),
                                         reader.depth_units(cam, frame))
                _, _, depth_m = _resized(reader.intrinsics(cam), R, reader.rgb(cam, frame),
                                         reader.depth_m(cam, frame))
                assert np.array_equal(s[f"{prefix}.rgb"][c], rgb)
                assert np.array_equal(s[f"{prefix}.depth"][c], units)  # exact: same units, nearest neighbour
                got_m = s[f"{prefix}.depth"][c].astype(np.float64) * meta["depth_scale"]
                assert np.abs(got_m - depth_m).max() <= cfg.depth_scale / 2 + 1e-6
                assert np.array_equal(s[f"{prefix}.mask"][c], (units > 0).astype(np.uint8))
                assert np.allclose(s[f"{prefix}.intrinsics"][c], K, rtol=1e-6, atol=1e-5)
                assert np.abs(s[f"{prefix}.t_base_cam"][c] - reader.T_base_cam(cam, frame)).max() < 1e-6
        ee = state["ee_pose"][k]
        assert np.array_equal(s["action.position"], ee[:3].astype(np.float32))
        assert np.array_equal(s["action.quaternion"], ee[3:].astype(np.float32))
        assert s["action.gripper_open"].tolist() == [float(state["gripper_open"][k])]
        assert np.array_equal(s["state.ee_pose"], state["ee_pose"][t].astype(np.float32))


def test_points_float16_within_a_millimetre(samples, built_records, records_dataset):
    cfg, _, _ = built_records
    cfg, _ = resolve_records_workspace(cfg, records_dataset)  # the box build_records cropped to
    reader = _episode(records_dataset)
    lo, hi = np.array(cfg.workspace_min), np.array(cfg.workspace_max)
    for s in samples[::4]:
        t = s["meta"]["frame"]
        P, C = _fuse_reference(reader, t, cfg, _seed(cfg.seed, reader.id, t, "points"))
        assert len(P) == cfg.max_points == s["meta"]["num_points"]  # the fused cloud is larger: capped
        assert np.array_equal(s["points"], P.astype(np.float16)) and np.array_equal(s["colors"], C)
        err = np.linalg.norm(s["points"].astype(np.float64) - P, axis=1)
        assert err.max() < 1e-3  # float16 inside the workspace
        assert np.all(s["points"] >= lo - 1e-3) and np.all(s["points"] <= hi + 1e-3)
        # the points lie on the surfaces the front camera sees (z-depth agreement where it sees them)
        T = reader.T_base_cam("front", t)
        cam = (P - T[:3, 3]) @ T[:3, :3]
        uv = reader.intrinsics("front").project(cam)
        ok = np.all(np.isfinite(uv), axis=1)
        u, v = np.rint(uv[ok]).astype(int).T
        inside = (u >= 0) & (u < 64) & (v >= 0) & (v < 48)
        d = reader.depth_m("front", t)[v[inside], u[inside]]
        z = cam[ok][inside, 2]
        seen = d > 0
        assert np.mean(np.abs(z[seen] - d[seen]) < 0.02) > 0.6  # many points are hidden from the front camera


def test_generated_views_are_the_augment_pngs(samples, built_records, records_dataset):
    cfg, _, _ = built_records
    R, C = cfg.resolution, 3
    ep = _episode(records_dataset).id
    kf = KeyframesManifest.load(records_dataset / "episodes" / ep / "keyframes.json")
    picks: dict[int, set[tuple]] = {}
    for s in samples:
        meta = s["meta"]
        k = meta["next_keyframe"]
        has_aug = k != kf.keyframes[-1]
        n = 3 if has_aug else 0
        assert len(meta["k_views"]) == C + n == s["k.rgb"].shape[0]
        assert meta["generated"][:C] == [False] * C
        chosen = []
        for j, v in enumerate(meta["k_views"][C:], start=C):
            folder = records_dataset / "augment" / ep / f"{k:06d}" / f"{v['trajectory']:02d}"
            traj = AugmentTrajectory.load(folder / "poses.json")
            nn = f"{v['view']:02d}"
            assert v["view"] >= 1  # pose 0 is the base camera's real view
            if v["trajectory"] == 0:
                assert v["origin"] == "generated:fakegen" and v["generated"] and meta["generated"][j]
                assert v["depth_origin"] == "estimated:fakedepth"
                rgb_p = folder / "generated/fakegen/rgb" / f"{nn}.png"
                depth_p = folder / "depth/fakedepth" / f"{nn}.png"
            else:
                assert v["origin"] == "warp" and not v["generated"] and not meta["generated"][j]
                rgb_p, depth_p = folder / "warp/rgb" / f"{nn}.png", folder / "warp/depth" / f"{nn}.png"
            K, op = CameraIntrinsics.from_dict(traj.calibration.model_dump()).resize_short_edge_center_crop(R)
            rgb = cv2.imread(str(rgb_p), cv2.IMREAD_COLOR)[:, :, ::-1]
            assert np.array_equal(s["k.rgb"][j], op.apply(np.ascontiguousarray(rgb), "area"))
            assert np.array_equal(s["k.depth"][j], op.apply(cv2.imread(str(depth_p), cv2.IMREAD_UNCHANGED), "nearest"))
            mask = cv2.imread(str(folder / "warp/mask" / f"{nn}.png"), cv2.IMREAD_UNCHANGED)
            assert np.array_equal(s["k.mask"][j], (op.apply(mask, "nearest") > 127).astype(np.uint8))
            assert np.allclose(s["k.intrinsics"][j], K.K, atol=1e-5)
            assert np.allclose(s["k.t_base_cam"][j], np.array(traj.poses[v["view"]]), atol=1e-6)
            chosen.append((v["trajectory"], v["view"]))
        assert len(set(chosen)) == len(chosen)
        if has_aug:
            picks.setdefault(k, set()).add(tuple(chosen))
    # deterministic from the seed, but not the same views for every frame sharing a keyframe
    assert any(len(p) > 1 for p in picks.values())


def test_webdataset_and_wids_read_the_same_shards(samples, built_records):
    import webdataset as wds
    from wids import ShardListDataset
    from wids.wids_decode import default_decoder

    _, out, _ = built_records
    index = RecordsIndex.load(out / "index.json")
    urls = [str(out / s.name) for s in index.shards]
    ours = {member_prefix(s["meta"]["episode"], s["meta"]["frame"]): s for s in samples}
    from dynarend_data.records.codecs import webdataset_handler

    wd = list(wds.WebDataset(urls, shardshuffle=False).decode(webdataset_handler))
    assert [w["__key__"] for w in wd] == list(ours)
    shards = [{"url": u, "nsamples": s.samples} for u, s in zip(urls, index.shards)]
    wi = ShardListDataset(shards, localname=lambda u: u, transformations=[functools.partial(default_decoder,
                                                                                            format="numpy")])
    assert len(wi) == len(samples)
    for i, w in enumerate(wd):
        s = ours[w["__key__"]]
        x = wi[i]
        assert w["meta.json"] == s["meta"] == x[".meta.json"]
        fields = [f for f in s if not f.startswith("__") and f != "meta"]
        members = {k.rsplit(".", 1)[0]: k for k in w if not k.startswith("__") and k != "meta.json"}
        assert sorted(members) == sorted(fields)
        for f in fields:
            m = members[f]
            assert w[m].dtype == s[f].dtype and np.array_equal(w[m], s[f])
            if m.endswith(".npy"):
                assert np.array_equal(x[f".{m}"], s[f])
            elif m.endswith(".png"):  # wids decodes with PIL: the stacked image, views down the rows
                assert np.array_equal(x[f".{m}"], s[f].reshape(-1, *s[f].shape[2:]))


def test_torch_decoding_and_depth_in_metres(built_records, samples):
    _, out, _ = built_records
    ds = RecordsDataset(out, depth="metres")
    first = next(iter(ds))
    assert isinstance(first["t.rgb"], torch.Tensor) and first["t.rgb"].dtype == torch.uint8
    assert first["t.depth"].dtype == torch.float32
    raw = samples[0]["t.depth"].astype(np.float32) * np.float32(0.001)
    assert np.array_equal(first["t.depth"].numpy(), raw)
    assert first["__key__"] == samples[0]["__key__"]
    only = next(iter(RecordsDataset(out, decode="numpy", fields={"action.position"})))
    assert sorted(k for k in only if not k.startswith("__")) == ["action.position", "meta"]


def test_a_second_build_is_byte_identical(built_records, records_dataset, tmp_path):
    cfg, out, _ = built_records
    again = build_records(cfg, records_dataset, tmp_path / "again", workers=1)  # the first used 2 threads
    first = RecordsIndex.load(out / "index.json")
    assert again.index == first
    for s in first.shards:
        assert (out / s.name).read_bytes() == (tmp_path / "again" / s.name).read_bytes()
    assert (out / "records_config.json").read_bytes() == (tmp_path / "again" / "records_config.json").read_bytes()


def test_member_prefixes_of_dotted_episode_ids():
    from dynarend_data.records.layout import decode_prefix

    for ep in ("ep.1", "a%2Eb", "x__y", "plain"):
        p = member_prefix(ep, 12)
        assert "." not in p and decode_prefix(p) == (ep, 12)
    assert member_prefix("ep.1", 3) == "ep%2E1__000003"


def test_frame_selection_views_input_float16_depth_and_features(records_dataset, tmp_path):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(records_dataset, ds)
    reader = _episode(ds)
    kf = KeyframesManifest.load(reader.path / "keyframes.json")
    feat = np.arange(24, dtype=np.float16).reshape(2, 3, 4)
    fdir = ds / "augment" / reader.id / f"{kf.keyframes[0]:06d}" / "features"
    fdir.mkdir()
    np.save(fdir / "dino.npy", feat)
    cfg = RecordsConfig(frames="keyframes", input="views", resolution=24, generated_views=0,
                        depth_encoding="float16", cameras=("front", "wrist"))
    assert [s.frame for s in plan_samples(cfg, {reader.id: kf})] == kf.keyframes
    report = build_records(cfg, ds, tmp_path / "rec")
    got = list(RecordsDataset(tmp_path / "rec", decode="numpy"))
    assert [s["meta"]["frame"] for s in got] == kf.keyframes and report.samples == len(kf.keyframes)
    for s in got:
        assert "points" not in s and s["meta"]["input"] == "views" and s["meta"]["num_points"] == 0
        assert s["t.rgb"].shape == (2, 24, 24, 3) and s["k.rgb"].shape == (2, 24, 24, 3)
        assert s["t.depth"].dtype == np.float16 and s["meta"]["depth_scale"] == 1.0
        _, _, d = _resized(reader.intrinsics("wrist"), 24, reader.rgb("wrist", s["meta"]["frame"]),
                           reader.depth_m("wrist", s["meta"]["frame"]))
        assert np.abs(s["t.depth"][1].astype(np.float64) - d).max() <= 2.0**-11 * 2.0  # float16 spacing below 2 m
        assert check_sample(s) == []
        if s["meta"]["next_keyframe"] == kf.keyframes[0]:
            raise AssertionError("a keyframe's sample targets the following keyframe")
    # features: the sample whose next keyframe is kf.keyframes[0] (frames before it) carries them
    every = RecordsConfig(frames="every:5", resolution=16, generated_views=0, max_points=100)
    build_records(every, ds, tmp_path / "rec5")
    got5 = list(RecordsDataset(tmp_path / "rec5", decode="numpy"))
    assert [s["meta"]["frame"] for s in got5] == [0, 5, 10, 15, 20]
    assert got5[0]["meta"]["features"] == ["dino"] and np.array_equal(got5[0]["k.features.dino"], feat)
    assert all("k.features.dino" not in s for s in got5[1:])
    assert all(check_sample(s) == [] for s in got5)
