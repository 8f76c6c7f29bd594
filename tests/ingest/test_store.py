"""Episode store: round trip from the synthetic generator, atomicity, validation, bounded memory, the reader."""

from __future__ import annotations

import dataclasses
import json
import tempfile
import tracemalloc
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

from dynarend_data.dataset.episodes import EpisodeReader, list_episodes
from dynarend_data.dataset.layout import GRIPPER_UNKNOWN, STORE_FORMAT
from dynarend_data.errors import FormatError, IngestError
from dynarend_data.formats.episode import EpisodeManifest
from dynarend_data.ingest.store_writer import _Batch, _Writer, write_episode
from dynarend_data.ingest.types import CameraInfo, SourceEpisode, StreamReport, SyncedFrame
from dynarend_data.io import OWNER_MARKER
from dynarend_data.synthetic.config import SynthConfig
from dynarend_data.synthetic.episode import SyntheticEpisode, generate_episode
from dynarend_data.synthetic.robot import JOINT_NAMES

SCHEMAS = Path(__file__).resolve().parents[2] / "schemas"
NS_PER_FRAME = 100_000_000  # 10 Hz
SCALE = 0.001


@lru_cache(maxsize=4)
def _episode(width: int, height: int) -> SyntheticEpisode:
    """A 3 s synthetic episode with 2 fixed cameras and a wrist camera, recorded at 10 Hz."""
    return generate_episode(
        SynthConfig(duration_s=3, width=width, height=height, camera_rate_hz=10, robot_rate_hz=10, wrist_camera=True)
    )


def _cameras(width: int, height: int) -> list[CameraInfo]:
    return [CameraInfo(c.name, c.intrinsics, c.T_base_cam) for c in _episode(width, height).cameras]


@lru_cache(maxsize=4)
def _rendered(width: int, height: int, n: int = 31) -> tuple[SyncedFrame, ...]:
    """The first ``n`` frames (10 Hz) of :func:`_episode` as the synchroniser would hand them over, rendered once."""
    ep = _episode(width, height)
    moving = [c.name for c in _cameras(width, height) if c.moving]
    frames = []
    for k in range(n):
        t = k * NS_PER_FRAME
        views = ep.frames_at(t)
        s = ep.robot_state_at(t)
        frames.append(
            SyncedFrame(
                t_ns=t,
                rgb={c: v.rgb for c, v in views.items()},
                depth_m={c: v.depth_m for c, v in views.items()},
                T_base_cam={c: views[c].T_base_cam for c in moving},
                joint_pos=s["joint_pos"],
                joint_vel=s["joint_vel"],
                ee_pose=s["ee_pose"],
                gripper_open=bool(s["gripper_open"]),
            )
        )
    return tuple(frames)


def synthetic_source(
    frames: list[SyncedFrame] | Iterator[SyncedFrame] | None = None,
    *,
    frame_count: int | None = None,
    episode_id: str = "ep0",
    width: int = 64,
    height: int = 48,
) -> SourceEpisode:
    """A real SourceEpisode from the synthetic generator; ``frames`` replaces the rendered frames when given."""
    cams = _cameras(width, height)
    if frames is None:
        frames = list(_rendered(width, height))
    if frame_count is None:
        assert isinstance(frames, list)
        frame_count = len(frames)
    return SourceEpisode(
        episode_id=episode_id,
        source_path="/recordings/synth.bag",
        source_kind="synthetic",
        cameras=cams,
        joint_names=list(JOINT_NAMES),
        frame_count=frame_count,
        frame_rate_hz=10.0,
        frames=iter(frames),
        instruction="put the cube on the plate",
        sync={c.name: StreamReport(31, 31, 0, 1.5, 0.5, 2.0) for c in cams},
    )


def _frames() -> list[SyncedFrame]:
    return list(_rendered(64, 48))


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SourceEpisode, EpisodeManifest]:
    episodes = tmp_path_factory.mktemp("dataset") / "episodes"
    src = synthetic_source()
    manifest = write_episode(src, episodes, source_sha256="ab" * 32, batch_frames=4)
    return episodes, src, manifest


# ------------------------------------------------------------------------------------------------------ round trip


def test_round_trip(written: tuple[Path, SourceEpisode, EpisodeManifest]) -> None:
    import zarr

    episodes, src, manifest = written
    frames = _frames()
    ep_dir = episodes / "ep0"
    assert sorted(p.name for p in episodes.iterdir()) == ["ep0"]  # no partial folder left
    assert sorted(p.name for p in ep_dir.iterdir()) == [OWNER_MARKER, "episode.json", "episode.zarr"]
    r = EpisodeReader(ep_dir)
    assert r.id == "ep0" and r.frame_count == 31 == len(r)
    assert r.cameras == ["front", "left_shoulder", "wrist"]

    for ci, cam in enumerate(src.cameras):
        rgb_all = r.rgb(cam.name, slice(None))
        assert rgb_all.shape == (31, 48, 64, 3) and rgb_all.dtype == np.uint8
        for i, f in enumerate(frames):
            assert np.array_equal(rgb_all[i], f.rgb[cam.name])
            d = r.depth_m(cam.name, i)
            assert d.dtype == np.float32 and d.shape == (48, 64)
            orig = f.depth_m[cam.name]
            assert np.max(np.abs(d - orig)) <= SCALE / 2 + 1e-6
            assert np.array_equal(d == 0, orig == 0)  # zeros preserved, no measurement lost
            if cam.moving:
                assert np.array_equal(r.T_base_cam(cam.name, i), f.T_base_cam[cam.name])
            else:
                assert cam.T_base_cam is not None
                assert np.array_equal(r.T_base_cam(cam.name, i), cam.T_base_cam)
        if ci == 0:
            assert (frames[0].depth_m[cam.name] == 0).sum() > 0  # the scene has far pixels: zeros are tested
        k = r.intrinsics(cam.name)
        assert k == cam.intrinsics and np.array_equal(k.K, cam.intrinsics.K)

    st = r.state()
    assert sorted(st) == ["ee_pose", "gripper_open", "joint_pos", "joint_vel", "t_ns"]
    assert st["t_ns"].dtype == np.int64 and np.array_equal(st["t_ns"], np.arange(31) * NS_PER_FRAME)
    assert np.array_equal(st["ee_pose"], np.stack([f.ee_pose for f in frames]))  # type: ignore[misc]
    assert np.array_equal(st["joint_pos"], np.stack([f.joint_pos for f in frames]))  # type: ignore[misc]
    assert np.array_equal(st["joint_vel"], np.stack([f.joint_vel for f in frames]))  # type: ignore[misc]
    assert st["gripper_open"].dtype == np.uint8
    assert st["gripper_open"].tolist() == [1 if f.gripper_open else 0 for f in frames]
    assert 0 < st["gripper_open"].sum() < 31  # the script closes the gripper at some point: both values tested

    # The manifest: loads, validates against the JSON Schema, says what was written.
    loaded = EpisodeManifest.load(ep_dir / "episode.json")
    assert loaded == manifest
    schema = json.loads((SCHEMAS / "episode.schema.json").read_text())
    jsonschema.validate(json.loads((ep_dir / "episode.json").read_text()), schema)
    assert loaded.frame_count == 31 and loaded.frame_rate_hz == 10.0
    assert loaded.source.sha256 == "ab" * 32 and loaded.source.kind == "synthetic"
    assert loaded.robot.joint_names == list(JOINT_NAMES)
    assert loaded.cameras["wrist"].poses_key == "poses/wrist" and loaded.cameras["wrist"].T_base_cam is None
    assert loaded.cameras["front"].poses_key is None and loaded.cameras["front"].depth_key == "depth/front"
    assert loaded.sync["front"].kept == 31 and loaded.sync["front"].clock_offset_ms == 2.0

    # The Zarr store: one frame per chunk, all frames of an image array in one shard file, zstd 3 + crc32c per chunk.
    g: Any = zarr.open_group(str(ep_dir / "episode.zarr"), mode="r")
    assert g.attrs["format"] == STORE_FORMAT and g.attrs["format_version"] == 2 and g.attrs["depth_scale"] == SCALE
    assert g["rgb/front"].chunks == (1, 48, 64, 3) and g["depth/wrist"].chunks == (1, 48, 64)
    assert g["rgb/front"].shards == (31, 48, 64, 3) and g["depth/wrist"].shards == (31, 48, 64)
    assert g["depth/front"].dtype == np.uint16 and g["poses/wrist"].shape == (31, 4, 4)
    assert "poses/front" not in g
    (shard,) = g["rgb/front"].metadata.codecs
    assert [type(c).__name__ for c in shard.codecs] == ["BytesCodec", "ZstdCodec", "Crc32cCodec"]
    assert shard.codecs[1].level == 3
    assert [type(c).__name__ for c in shard.index_codecs] == ["BytesCodec", "Crc32cCodec"]
    assert g["state/joint_pos"].chunks == (31, 7) and g["state/t_ns"].chunks == (31,)
    for cam in ("front", "left_shoulder", "wrist"):  # zarr.json + one shard per image array
        for kind in ("rgb", "depth"):
            files = sorted(str(p.relative_to(ep_dir / "episode.zarr" / kind / cam))
                           for p in (ep_dir / "episode.zarr" / kind / cam).rglob("*") if p.is_file())
            assert files == (["c/0/0/0/0", "zarr.json"] if kind == "rgb" else ["c/0/0/0", "zarr.json"]), files


def test_reader_frames_equal_what_was_written(written: tuple[Path, SourceEpisode, EpisodeManifest]) -> None:
    episodes, _, _ = written
    r = EpisodeReader(episodes / "ep0")
    frames = _frames()
    for i in (0, 7, 30, -1):
        got, want = r.frame(i), frames[i]
        assert got.t_ns == want.t_ns
        assert got.rgb.keys() == want.rgb.keys() and all(np.array_equal(got.rgb[c], want.rgb[c]) for c in got.rgb)
        assert all(np.max(np.abs(got.depth_m[c] - want.depth_m[c])) <= SCALE / 2 + 1e-6 for c in got.depth_m)
        assert list(got.T_base_cam) == ["wrist"] and np.array_equal(got.T_base_cam["wrist"], want.T_base_cam["wrist"])
        assert np.array_equal(got.joint_pos, want.joint_pos)  # type: ignore[arg-type]
        assert np.array_equal(got.joint_vel, want.joint_vel)  # type: ignore[arg-type]
        assert np.array_equal(got.ee_pose, want.ee_pose)  # type: ignore[arg-type]
        assert got.gripper_open is want.gripper_open
    assert [f.t_ns for f in r] == [f.t_ns for f in frames]
    with pytest.raises(IndexError, match="frame 31"):
        r.frame(31)
    with pytest.raises(KeyError, match="no camera 'side'"):
        r.rgb("side", 0)


def test_unknown_state_round_trips_as_none(tmp_path: Path) -> None:
    frames = [dataclasses.replace(f, ee_pose=None, gripper_open=None, joint_vel=None) for f in _frames()[:3]]
    write_episode(synthetic_source(frames), tmp_path)
    r = EpisodeReader(tmp_path / "ep0")
    st = r.state()
    assert np.isnan(st["ee_pose"]).all() and np.isnan(st["joint_vel"]).all()
    assert st["gripper_open"].tolist() == [GRIPPER_UNKNOWN] * 3
    f = r.frame(1)
    assert f.ee_pose is None and f.gripper_open is None and f.joint_vel is None
    assert np.array_equal(f.joint_pos, frames[1].joint_pos)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------------- atomicity


def test_iterator_failing_half_way_leaves_nothing(tmp_path: Path) -> None:
    frames = _frames()

    def failing() -> Iterator[SyncedFrame]:
        for i, f in enumerate(frames):
            if i == 5:
                raise RuntimeError("decoder crashed at frame 5")
            yield f

    episodes = tmp_path / "episodes"
    with pytest.raises(RuntimeError, match="frame 5"):
        write_episode(synthetic_source(failing(), frame_count=len(frames)), episodes, batch_frames=2)
    assert list(episodes.iterdir()) == []  # neither episodes/ep0 nor a partial folder
    assert list_episodes(tmp_path) == []


def test_overwrite_refused_then_replaced(tmp_path: Path) -> None:
    episodes = tmp_path / "episodes"
    write_episode(synthetic_source(_frames()[:4]), episodes)
    with pytest.raises(IngestError, match=str(episodes / "ep0")) as exc:
        write_episode(synthetic_source(_frames()[:6]), episodes)
    assert "overwrite" in str(exc.value)
    assert EpisodeReader(episodes / "ep0").frame_count == 4  # untouched
    m = write_episode(synthetic_source(_frames()[:6]), episodes, overwrite=True)
    assert m.frame_count == 6 and EpisodeReader(episodes / "ep0").rgb("front", slice(None)).shape[0] == 6
    assert [p.name for p in episodes.iterdir()] == ["ep0"]


def test_overwrite_failing_keeps_the_old_episode(tmp_path: Path) -> None:
    write_episode(synthetic_source(_frames()[:4]), tmp_path)
    with pytest.raises(IngestError, match="found 3"):
        write_episode(synthetic_source(_frames()[:3], frame_count=4), tmp_path, overwrite=True)
    assert EpisodeReader(tmp_path / "ep0").frame_count == 4
    assert [p.name for p in tmp_path.iterdir()] == ["ep0"]


# ---------------------------------------------------------------------------------------------------- validation


def _with(i: int, **changes: object) -> list[SyncedFrame]:
    frames = _frames()[:6]
    frames[i] = dataclasses.replace(frames[i], **changes)  # type: ignore[arg-type]
    return frames


def _expect_error(tmp_path: Path, frames: list[SyncedFrame], *parts: str, frame_count: int | None = None) -> str:
    with pytest.raises(IngestError) as exc:
        write_episode(synthetic_source(frames, frame_count=frame_count), tmp_path, batch_frames=2)
    msg = str(exc.value)
    for part in parts:
        assert part in msg, msg
    assert list(tmp_path.iterdir()) == []
    return msg


def test_wrong_image_shape(tmp_path: Path) -> None:
    rgb = dict(_frames()[3].rgb, left_shoulder=np.zeros((47, 64, 3), np.uint8))
    _expect_error(tmp_path, _with(3, rgb=rgb), "frame 3", "'left_shoulder'", "(48, 64, 3)", "(47, 64, 3)")
    depth = dict(_frames()[2].depth_m, front=np.zeros((48, 63), np.float32))
    _expect_error(tmp_path, _with(2, depth_m=depth), "frame 2", "'front'", "(48, 64)", "(48, 63)")


def test_non_uint8_rgb(tmp_path: Path) -> None:
    rgb = dict(_frames()[1].rgb, front=_frames()[1].rgb["front"].astype(np.float32))
    _expect_error(tmp_path, _with(1, rgb=rgb), "frame 1", "'front'", "uint8", "float32")


def test_missing_camera(tmp_path: Path) -> None:
    rgb = {k: v for k, v in _frames()[4].rgb.items() if k != "wrist"}
    _expect_error(tmp_path, _with(4, rgb=rgb), "frame 4", "'wrist'", "rgb", "found none")
    depth = {k: v for k, v in _frames()[2].depth_m.items() if k != "front"}
    _expect_error(tmp_path, _with(2, depth_m=depth), "frame 2", "'front'", "depth", "found none")
    _expect_error(tmp_path, _with(5, T_base_cam={}), "frame 5", "'wrist'", "T_base_cam", "found none")


def test_non_increasing_time(tmp_path: Path) -> None:
    t3 = _frames()[3].t_ns
    _expect_error(tmp_path, _with(4, t_ns=t3), "frame 4", "increasing", f"found {t3} after {t3}")


def test_frame_count_mismatch(tmp_path: Path) -> None:
    _expect_error(tmp_path, _frames()[:5], "expected 8 frames", "found 5", frame_count=8)
    _expect_error(tmp_path, _frames()[:6], "frame 4", "expected 4 frames", "found more", frame_count=4)


def test_writer_thread_error_reaches_the_caller(tmp_path: Path) -> None:
    class Broken:
        def __setitem__(self, key: object, value: object) -> None:
            raise OSError("disk full")

    w = _Writer({"rgb/front": Broken()}, tmp_path / "episode.zarr")
    with pytest.raises(IngestError, match=r"writing array 'rgb/front': OSError: disk full"):
        for i in range(10):  # the writer fails on the first; the caller must not block on the full queue
            w.put(_Batch(i, 1, {"rgb/front": np.zeros((1, 2, 2, 3), np.uint8)}))
        w.finish()
    w.abort()


# ---------------------------------------------------------------------------------------------------------- depth


def test_uint16_overflow_is_counted(tmp_path: Path) -> None:
    frames = _frames()[:4]
    far = frames[2].depth_m["front"].copy()
    far[:3, :5] = 70.0  # beyond 65.535 m at depth_scale 0.001: 15 pixels
    far[10, 10] = np.nan  # not a measurement: 0, not counted
    frames[2] = dataclasses.replace(frames[2], depth_m=dict(frames[2].depth_m, front=far))
    src = synthetic_source(frames)
    write_episode(src, tmp_path)
    assert len(src.warnings) == 1 and "'front': 15 depth pixels" in src.warnings[0]
    r = EpisodeReader(tmp_path / "ep0")
    d = r.depth_m("front", 2)
    assert (d[:3, :5] == 0).all() and d[10, 10] == 0
    assert r.root.attrs["depth_overflow_px"] == {"front": 15, "left_shoulder": 0, "wrist": 0}


# ----------------------------------------------------------------------------------------------- reader, listing


def test_reader_refuses_missing_or_invalid_manifest(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="no such file"):
        EpisodeReader(tmp_path)
    (tmp_path / "episode.json").write_text("{not json")
    with pytest.raises(FormatError, match="not valid JSON"):
        EpisodeReader(tmp_path)


def test_list_episodes_ignores_partial_ones(tmp_path: Path) -> None:
    episodes = tmp_path / "episodes"
    write_episode(synthetic_source(_frames()[:2]), episodes)
    (episodes / ".ep1.abcd.partial" / "ep1").mkdir(parents=True)
    (episodes / ".ep1.abcd.partial" / "episode.json").write_text("{}")
    (episodes / "ep2").mkdir()  # no manifest yet
    assert list_episodes(episodes.parent) == [episodes / "ep0"]
    assert list_episodes(episodes.parent / "missing") == []


# ------------------------------------------------------------------------------------------------- bounded memory


def _long_frames(n: int) -> Iterator[SyncedFrame]:
    """``n`` frames at 128x96 cycling through 4 rendered ones (new times), so a long episode is cheap to make."""
    base = _rendered(128, 96, 4)
    for i in range(n):
        yield dataclasses.replace(base[i % len(base)], t_ns=i * NS_PER_FRAME)


def _peak_bytes(n: int) -> int:
    with tempfile.TemporaryDirectory() as d:
        src = synthetic_source(_long_frames(n), frame_count=n, width=128, height=96, episode_id=f"long{n}")
        tracemalloc.start()
        try:
            write_episode(src, Path(d), batch_frames=4)
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()


def test_memory_is_bounded_by_a_few_batches() -> None:
    # Measured here (3 cameras at 128x96, batch_frames=4, i.e. ~0.74 MB of images per batch): peak traced memory
    # 3.5 MB writing 20 frames, 3.7-4.0 MB writing 200 with the unsharded store; 3.4 MB and 3.5 MB with the sharded
    # one (format 2: one shard per array, streamed frame by frame, so never a shard in memory): the pipeline holds
    # one batch being filled, two queued and one being written, whatever the length. 20 frames = 5 batches, enough
    # to fill the pipeline, so the short run is at steady state too.
    _peak_bytes(4)  # warm up: imports and Zarr's first-use allocations are not the episode's
    short, long = _peak_bytes(20), _peak_bytes(200)
    assert long < 1.3 * short, (short, long)
    assert long < 8e6, long  # a few batches, not 200 frames (200 frames are ~37 MB of images)


def test_state_only_and_joint_less_episodes(tmp_path: Path) -> None:
    frames = [SyncedFrame(t_ns=i * 1000, joint_pos=np.full(2, i / 10), joint_vel=np.zeros(2)) for i in range(50)]
    src = SourceEpisode("arm", "kuka.bag", "ros1", [], ["a1", "a2"], 50, 100.0, iter(frames))
    m = write_episode(src, tmp_path, batch_frames=8)
    r = EpisodeReader(tmp_path / "arm")
    assert m.cameras == {} and r.cameras == [] and r.frame_count == 50
    st = r.state()
    assert st["joint_pos"].shape == (50, 2) and st["joint_pos"][49].tolist() == [4.9, 4.9]
    assert np.isnan(st["ee_pose"]).all() and (st["gripper_open"] == GRIPPER_UNKNOWN).all()

    src = SourceEpisode("nojoints", "x", "ros2", [], [], 3, 10.0, iter([SyncedFrame(t_ns=t) for t in (1, 2, 3)]))
    write_episode(src, tmp_path)
    st = EpisodeReader(tmp_path / "nojoints").state()
    assert sorted(st) == ["ee_pose", "gripper_open", "t_ns"] and st["t_ns"].tolist() == [1, 2, 3]
    assert EpisodeReader(tmp_path / "nojoints").frame(0).joint_pos is None


# ------------------------------------------------------------------------------------------------ shards, old stores


def _chunk_bytes(shard: Path, n_chunks: int, j: int) -> tuple[int, int]:
    """(offset, nbytes) of chunk ``j`` of a shard file, from its index (the last 16 * n + 4 bytes)."""
    raw = shard.read_bytes()[-(16 * n_chunks + 4):-4]
    off, nbytes = np.frombuffer(raw, dtype="<u8").reshape(n_chunks, 2)[j].tolist()
    return int(off), int(nbytes)


def _blank_index_entry(shard: Path, n_chunks: int, j: int) -> None:
    """Mark chunk ``j`` of a shard absent in its index and re-sign the index: a whole index missing one chunk."""
    import google_crc32c

    data = bytearray(shard.read_bytes())
    start = len(data) - (16 * n_chunks + 4)
    index = np.frombuffer(bytes(data[start:-4]), dtype="<u8").reshape(n_chunks, 2).copy()
    index[j] = 2**64 - 1
    raw = index.tobytes()
    data[start:] = raw + np.uint32(google_crc32c.value(raw)).tobytes()
    shard.write_bytes(bytes(data))


def test_shards_are_capped_and_read_frame_by_frame(tmp_path: Path) -> None:
    import zarr

    write_episode(synthetic_source(), tmp_path, batch_frames=3, shard_frames=8)  # batches straddle shards
    r = EpisodeReader(tmp_path / "ep0")
    g: Any = zarr.open_group(str(tmp_path / "ep0" / "episode.zarr"), mode="r")
    assert g["rgb/front"].shards == (8, 48, 64, 3)
    shards = sorted(p.name for p in (tmp_path / "ep0/episode.zarr/rgb/front/c").iterdir())
    assert shards == ["0", "1", "2", "3"]  # 31 frames = 8 + 8 + 8 + 7
    per_camera = [p for k in ("rgb", "depth") for p in (tmp_path / "ep0/episode.zarr" / k / "front").rglob("*")
                  if p.is_file()]
    assert len(per_camera) == 10  # 2 arrays x (zarr.json + 4 shards)
    # 6 image arrays x 4 shards, 17 zarr.json (5 groups, 12 arrays), 6 pose/state chunks, episode.json, the marker
    assert len([p for p in (tmp_path / "ep0").rglob("*") if p.is_file()]) == 24 + 17 + 6 + 2
    frames = _frames()
    for i in (0, 7, 8, 23, 24, 30):
        assert np.array_equal(r.rgb("wrist", i), frames[i].rgb["wrist"])
        assert np.max(np.abs(r.depth_m("front", i) - frames[i].depth_m["front"])) <= SCALE / 2 + 1e-6
    assert np.array_equal(r.rgb("front", slice(5, 27)), np.stack([f.rgb["front"] for f in frames[5:27]]))
    r.verify_chunks()
    # the last shard holds 7 frames: its index has 8 entries, the 8th marked absent (a frame beyond the array)
    last = tmp_path / "ep0/episode.zarr/rgb/front/c/3/0/0/0"
    assert _chunk_bytes(last, 8, 7) == (2**64 - 1, 2**64 - 1)
    with pytest.raises(IngestError, match="shard_frames: expected a positive integer, found 0"):
        write_episode(synthetic_source(), tmp_path / "x", shard_frames=0)


def test_damage_inside_a_shard_names_the_array_and_the_frame(tmp_path: Path) -> None:
    write_episode(synthetic_source(), tmp_path, shard_frames=16)
    store = tmp_path / "ep0" / "episode.zarr"
    shard = store / "rgb/front/c/0/0/0/0"
    off, _ = _chunk_bytes(shard, 16, 5)
    data = bytearray(shard.read_bytes())
    data[off + 10: off + 42] = b"\xa5" * 32  # inside frame 5's chunk
    shard.write_bytes(bytes(data))
    r = EpisodeReader(tmp_path / "ep0")
    assert r.rgb("front", 4).shape == (48, 64, 3)  # the other frames of the shard still read
    msg = r"array 'rgb/front', frame 5: cannot be decoded: its chunk in shard c/0/0/0/0 fails its crc32c"
    with pytest.raises(FormatError, match=msg):
        r.rgb("front", 5)
    with pytest.raises(FormatError, match=msg):
        r.rgb("front", slice(0, 10))
    with pytest.raises(FormatError, match=msg):
        EpisodeReader(tmp_path / "ep0").verify_chunks()

    _blank_index_entry(store / "depth/wrist/c/1/0/0", 16, 3)  # frame 19: zarr alone would read zeros
    with pytest.raises(FormatError, match=r"array 'depth/wrist', frame 19: its chunk in shard c/1/0/0 is missing"):
        r.depth_m("wrist", 19)
    assert r.depth_m("wrist", 18).max() > 0

    (store / "rgb/left_shoulder/c/1/0/0/0").unlink()
    with pytest.raises(FormatError, match=r"array 'rgb/left_shoulder', frames 16-30: shard c/1/0/0/0 is missing"):
        r.rgb("left_shoulder", 20)
    assert r.rgb("left_shoulder", 15).shape == (48, 64, 3)

    depth = store / "depth/front/c/0/0/0"
    depth.write_bytes(depth.read_bytes()[: depth.stat().st_size // 2])
    with pytest.raises(FormatError, match=r"array 'depth/front', frames 0-15: shard c/0/0/0 has a damaged index"):
        r.depth_units("front", 2)


def test_old_unsharded_lz4_stores_still_read(tmp_path: Path) -> None:
    """Stores of format_version 1: one file per frame chunk, blosc lz4 + bitshuffle, with or without crc32c."""
    import zarr
    from zarr.codecs import BloscCodec, Crc32cCodec

    write_episode(synthetic_source(), tmp_path)
    frames = _frames()
    root: Any = zarr.open_group(str(tmp_path / "ep0" / "episode.zarr"), mode="r+")
    for key, crc in (("rgb/front", True), ("depth/front", True), ("rgb/wrist", False)):
        data = np.asarray(root[key][...])
        group, name = key.split("/")
        del root[key]
        codecs: list[Any] = [BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle")] + ([Crc32cCodec()] if crc else [])
        arr = root[group].create_array(name, shape=data.shape, chunks=(1, *data.shape[1:]), dtype=data.dtype,
                                       compressors=codecs, fill_value=0, config={"write_empty_chunks": True})
        arr[...] = data
    root.attrs["format_version"] = 1
    r = EpisodeReader(tmp_path / "ep0")
    assert r.root["rgb/front"].shards is None
    for i in (0, 13, 30):
        assert np.array_equal(r.rgb("front", i), frames[i].rgb["front"])
        assert np.array_equal(r.rgb("wrist", i), frames[i].rgb["wrist"])
        assert np.max(np.abs(r.depth_m("front", i) - frames[i].depth_m["front"])) <= SCALE / 2 + 1e-6
    r.verify_chunks()
    (tmp_path / "ep0/episode.zarr/rgb/front/c/3/0/0/0").unlink()
    with pytest.raises(FormatError, match=r"array 'rgb/front', frame 3: chunk c/3/0/0/0 is missing"):
        EpisodeReader(tmp_path / "ep0").rgb("front", 3)
