"""Keyframe discovery on robot-state arrays: PerAct's rule, a dwell-aware rule, manual markers, next-keyframe targets.

Everything here is a pure function of arrays (no disk). :func:`detect_keyframes` is the entry point: it takes the
state arrays of one episode (as :meth:`dynarend_data.dataset.episodes.EpisodeReader.state` returns them) and a
:class:`KeyframeConfig`, and returns a :class:`KeyframeResult` with the keyframes, why each was chosen, every
frame's next keyframe and the signals behind them (for the timeline plot).

PerAct's reference (``peract: helpers/demo_loading_utils.py``, ``keypoint_discovery`` and ``_is_stopped``) as
implemented by ``rule="peract"``. Frame ``i`` of ``T`` is *stopped* when all of:

* the stop buffer has run out (it is set to ``stop_buffer`` = 4 after a stop and counts down by one every frame);
* every joint velocity is within ``velocity_threshold`` = 0.1 rad/s of zero (``np.allclose(qd, 0, atol=0.1)``:
  ``|qd_j| <= 0.1``, inclusive; a NaN velocity is never within);
* ``i < T - 2`` (not the second-to-last frame, and frame ``i + 1`` exists for the gripper test);
* the gripper state is the same over frames ``i - 2 .. i + 1``.

Frame ``i`` is a keyframe when ``i != 0`` and (the gripper state differs from frame ``i - 1``, or ``i`` is the
last frame, or ``i`` is stopped). Finally, if the last two keyframes are adjacent frames the earlier one is dropped.

The only deviation of ``rule="peract"`` from that reference: at ``i = 0`` and ``i = 1`` PerAct reads frames
``i - 1`` and ``i - 2`` with Python's negative indexing, i.e. the *end* of the episode (a known bug); here those
indices are clamped to 0. With the default config the result equals the reference frame for frame otherwise
(``tests/keyframes/test_peract_equivalence.py`` checks it against an independent re-statement).

``rule="dwell"`` (the default) is designed for real recordings at 30-100 Hz. PerAct's rule re-triggers every
``stop_buffer + 1`` frames while the robot rests (RLBench at 20 Hz rarely rests long; a real robot that pauses
1 s at 30 Hz gets 6 keyframes). The dwell rule differs from PerAct's reference in exactly these points:

1. *One stop per stationary interval.* A stationary interval is a maximal run of frames whose speed is within the
   threshold (and, with ``min_dwell_s``, lasting at least that long). Its stop keyframe is the first frame of the
   interval that satisfies PerAct's stop conditions (buffer run out, ``i < T - 2``, gripper unchanged over
   ``i - 2 .. i + 1``); usually the interval's first frame. The stop is not re-triggered inside the interval.
2. *No stop for the initial rest.* The interval that contains frame 0 (the robot at rest before it starts) gives no
   stop keyframe: the robot did not come to rest there. (PerAct marks frame ``stop_buffer + 1`` there when the
   robot waits at the start.)
3. *A gripper change stands for a stop next to it.* When a gripper-change keyframe lies between one frame before
   the interval's start and its stop frame (the robot stops and at once opens or closes the gripper), the stop is
   dropped: PerAct would mark the gripper change and, two frames later, the stop.

Unchanged from PerAct in both rules: the thresholds, the stop buffer (stops at least ``stop_buffer + 1`` frames
apart), the gripper window, gripper-change keyframes, the last-frame keyframe, frame 0 never a keyframe (except as
a manual marker), and the adjacent-last-two rule.

Options beyond PerAct (all off by default, so ``rule="peract"`` with defaults is PerAct's reference):

* ``filter_window``: a centred moving average of the velocities over that many **frames** (odd; 0 or 1 = off),
  shrinking at the ends of the episode, ignoring NaNs. Frames, like the stop buffer; at 30 Hz, 5 frames = 0.17 s.
* ``min_dwell_s``: a stationary interval counts only when ``t[last] - t[first] >= min_dwell_s`` seconds; shorter
  ones (a slow pass through zero velocity) are treated as motion. Applies to both rules.
* ``criterion="ee"``: the speed is the end-effector's linear speed in m/s (central finite differences of the
  ``ee_pose`` positions over ``t_ns``, ``np.gradient``), compared with ``ee_speed_threshold`` (default 0.02 m/s),
  for recordings without joint velocities. It does not see a pure rotation of the wrist.

Manual markers (``keyframe_markers_ns``, ns on the frames' clock) map to the nearest frame. ``mode="markers"``:
the keyframes are the markers plus the last frame. ``mode="merge"``: the heuristic's keyframes plus the markers,
where a heuristic *stop* within ``marker_tolerance`` frames of a marker gives way to the marker (gripper-change and
last-frame keyframes are always kept). Markers are never dropped by the adjacent-last-two rule.

Next keyframe (the training target): for frame ``t``, the first keyframe ``k > t``, strictly, as PerAct's replay
filling does (it drops keypoints ``<= i`` before sampling frame ``i``) and RVT follows: a keyframe's own target is
the next keyframe. The last keyframe (and any frame after it) targets the last keyframe itself.

Bad input and fallbacks (each fallback adds a line to ``KeyframeResult.warnings``):

* no frame, state arrays of mismatched lengths, times not strictly increasing: :class:`KeyframeError`.
* *a one-frame recording*: its one frame is its only keyframe (reason ``last``) and its own next keyframe, so the
  records stage makes one sample of it (views at t and at k(t) are the same frame).
* ``criterion="joint"``: NaN joint-velocity rows are filled by finite differences of the joint positions where
  those are known; an episode without joints falls back to the end-effector speed. ``criterion="ee"`` without an
  end-effector pose: :class:`KeyframeError` (it was asked for explicitly).
* *no robot state at all* (a camera-only recording: no joint velocities, joint positions or end-effector pose;
  criterion ``joint``, the default): there is no stop to detect, so the keyframes are **time-based**: the first
  frame at or after every ``time_interval_s`` seconds (default 1 s) from the first frame, plus the last frame
  (criterion ``time``, reasons ``time`` and ``last``; the adjacent-last-two rule applies). Gripper-change keyframes
  and markers (``merge``) are added as usual. Every frame's next keyframe is then the next such frame, so a sample's
  future views lie about ``time_interval_s`` ahead, the horizon the DynaRend future-prediction branch is trained on.
* frames whose speed is still unknown (NaN) are treated as moving (never stationary), as ``np.allclose`` does.
* gripper state unknown (255) in every frame: gripper rules off (no gripper-change keyframes, the gripper window
  always satisfied). Unknown in some frames: each takes the last known state (the first known one before it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from dynarend_data.dataset.layout import GRIPPER_UNKNOWN
from dynarend_data.errors import KeyframeError
from dynarend_data.formats.base import Frozen

__all__ = [
    "KeyframeConfig",
    "KeyframeResult",
    "detect_keyframes",
    "dwell_stops",
    "ee_speed",
    "finite_difference",
    "gripper_change_frames",
    "gripper_window_ok",
    "joint_speed",
    "marker_frames",
    "moving_average",
    "next_keyframes",
    "peract_stops",
    "stationary_intervals",
    "time_keyframes",
]

NS = 1_000_000_000

Rule = Literal["dwell", "peract"]
Mode = Literal["heuristic", "markers", "merge"]
Criterion = Literal["joint", "ee"]


class KeyframeConfig(Frozen):
    """Options of keyframe discovery (frozen, keyword-only, touches no disk); defaults are PerAct's values.

    Attributes:
        rule: ``dwell`` (default: one stop per stationary interval, for real recordings) or ``peract`` (PerAct's
            reference, with the i = 0, 1 wrap-around clamped). See the module docstring for the differences.
        mode: ``heuristic`` (the rule only), ``markers`` (manual markers plus the last frame) or ``merge`` (both).
        criterion: ``joint`` (max |joint velocity|, rad/s) or ``ee`` (end-effector linear speed, m/s).
        velocity_threshold: a frame is stationary when every |joint velocity| <= this (rad/s; PerAct 0.1).
        ee_speed_threshold: with ``criterion="ee"``: stationary when the end-effector speed <= this (m/s).
        stop_buffer: frames after a stop during which no new stop is detected (PerAct 4: stops >= 5 frames apart).
        gripper_window_before: the gripper must not have changed over this many frames before a stop (PerAct 2).
        gripper_window_after: ... and this many frames after it (PerAct 1): unchanged over ``i - 2 .. i + 1``.
        gripper_change: frames where the gripper state changes are keyframes (PerAct: yes).
        drop_adjacent_last: when the last two keyframes are adjacent frames, drop the earlier (PerAct: yes).
        filter_window: centred moving average of the velocities over this many frames (odd); 0 or 1 = off.
        min_dwell_s: a stationary interval must last this many seconds to count; 0 = off.
        marker_tolerance: ``merge``: heuristic stops within this many frames of a marker give way to the marker.
        time_interval_s: a recording without any robot state (no joints, no end-effector pose) gets a keyframe
            every this many seconds (and the last frame); see the module docstring.
    """

    rule: Rule = "dwell"
    mode: Mode = "heuristic"
    criterion: Criterion = "joint"
    velocity_threshold: float = Field(0.1, gt=0.0, description="rad/s, applied to |qd| of every joint")
    ee_speed_threshold: float = Field(0.02, gt=0.0, description="m/s, end-effector linear speed")
    stop_buffer: int = Field(4, ge=0, description="frames")
    gripper_window_before: int = Field(2, ge=0, description="frames")
    gripper_window_after: int = Field(1, ge=0, description="frames")
    gripper_change: bool = True
    drop_adjacent_last: bool = True
    filter_window: int = Field(0, ge=0, description="frames, odd; 0 or 1 = off")
    min_dwell_s: float = Field(0.0, ge=0.0, description="seconds; 0 = off")
    marker_tolerance: int = Field(1, ge=0, description="frames")
    time_interval_s: float = Field(1.0, gt=0.0, description="seconds between keyframes without robot state")

    @model_validator(mode="after")
    def _check(self) -> KeyframeConfig:
        if self.filter_window > 1 and self.filter_window % 2 == 0:
            raise ValueError(f"filter_window: expected an odd number of frames (centred window), found "
                             f"{self.filter_window}")
        return self

    @property
    def method(self) -> str:
        """The name written as ``method`` in ``keyframes.json``: the rule, ``markers`` or ``<rule>+markers``."""
        return {"heuristic": self.rule, "markers": "markers", "merge": f"{self.rule}+markers"}[self.mode]

    @property
    def threshold(self) -> float:
        """The threshold of the configured criterion (rad/s or m/s)."""
        return self.velocity_threshold if self.criterion == "joint" else self.ee_speed_threshold


@dataclass
class KeyframeResult:
    """The keyframes of one episode and the signals behind them.

    Attributes:
        episode: the episode's name (used in messages).
        keyframes: (K,) int64 keyframe indices, strictly increasing, ending with the last frame.
        reasons: K strings, each ``stop``, ``gripper``, ``time``, ``last`` or ``marker`` (several joined by
            ``+``).
        next_keyframe: (T,) int64, for frame t the first keyframe > t (the last keyframe: itself).
        t_ns: (T,) int64 frame times.
        criterion: the criterion used (``joint``, ``ee``, or ``time`` without robot state; differs from the
            config after a fallback).
        threshold: the threshold compared with ``speed`` (rad/s or m/s).
        speed: (T,) float64 the speed compared with the threshold (after filtering; NaN = unknown).
        joint_speed: (T,) max |joint velocity| (filtered) or None without joints; for the plot.
        ee_speed: (T,) end-effector speed (filtered), or None without an end-effector pose or when not computed
            (criterion ``joint`` without ``all_signals``).
        stationary: (T,) bool, frames inside a counted stationary interval.
        intervals: the counted stationary intervals as (first, last) frame indices, inclusive.
        gripper: (T,) uint8 1 open / 0 closed after filling unknowns, or None when unknown everywhere.
        joint_threshold: the configured joint-velocity threshold (rad/s), for the plot.
        ee_threshold: the configured end-effector speed threshold (m/s), for the plot.
        markers: marker frames (sorted, unique).
        warnings: fallbacks taken and oddities seen.
        method: the config's method name.
    """

    episode: str
    keyframes: np.ndarray
    reasons: list[str]
    next_keyframe: np.ndarray
    t_ns: np.ndarray
    criterion: str
    threshold: float
    speed: np.ndarray
    joint_speed: np.ndarray | None
    ee_speed: np.ndarray | None
    stationary: np.ndarray
    intervals: list[tuple[int, int]]
    gripper: np.ndarray | None
    joint_threshold: float = 0.1
    ee_threshold: float = 0.02
    markers: list[int] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    method: str = ""

    @property
    def frame_count(self) -> int:
        """Number of frames T."""
        return len(self.t_ns)

    def count(self, reason: str) -> int:
        """Number of keyframes chosen (also) for ``reason``."""
        return sum(reason in r.split("+") for r in self.reasons)


# ------------------------------------------------------------------------------------------------- signals


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Return the centred moving average of ``x`` along axis 0 over ``window`` frames, ignoring NaNs.

    The window shrinks at both ends (no padding); a frame whose window holds no finite value is NaN.

    Args:
        x: (T,) or (T, D) values.
        window: odd number of frames; 0 or 1 returns a float64 copy.

    Returns:
        An array of ``x``'s shape, float64.
    """
    x = np.asarray(x, dtype=np.float64)
    if window <= 1 or len(x) == 0:
        return x.copy()
    T = len(x)
    flat = x.reshape(T, -1)
    finite = np.isfinite(flat)
    sums = np.zeros((T + 1, flat.shape[1]))
    counts = np.zeros((T + 1, flat.shape[1]))
    np.cumsum(np.where(finite, flat, 0.0), axis=0, out=sums[1:])
    np.cumsum(finite, axis=0, out=counts[1:])
    half = window // 2
    idx = np.arange(T)
    lo, hi = np.clip(idx - half, 0, T), np.clip(idx + half + 1, 0, T)
    n = counts[hi] - counts[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(n > 0, (sums[hi] - sums[lo]) / np.maximum(n, 1), np.nan)
    return out.reshape(x.shape)


def finite_difference(values: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Return d(values)/dt in units per second by central differences (one-sided at the ends), ``np.gradient``.

    Args:
        values: (T, D) samples (NaN rows spread to their neighbours).
        t_ns: (T,) strictly increasing times in nanoseconds; with T < 2 there is no rate: all NaN.
    """
    if len(t_ns) < 2:
        return np.full(np.shape(values), np.nan)
    t = (np.asarray(t_ns, dtype=np.int64) - int(t_ns[0])).astype(np.float64) / NS
    return np.asarray(np.gradient(np.asarray(values, dtype=np.float64), t, axis=0))


def joint_speed(joint_vel: np.ndarray, filter_window: int = 0) -> np.ndarray:
    """Return max_j |qd_j| per frame (T,), after the optional moving average; NaN when any joint is unknown.

    Args:
        joint_vel: (T, J) joint velocities in rad/s.
        filter_window: moving-average window in frames (odd; 0 or 1 = off).
    """
    v = moving_average(joint_vel, filter_window)
    if v.shape[1] == 0:
        return np.full(len(v), np.nan)
    return np.asarray(np.abs(v).max(axis=1))


def ee_speed(ee_pose: np.ndarray, t_ns: np.ndarray, filter_window: int = 0) -> np.ndarray:
    """Return the end-effector linear speed (T,) in m/s from finite differences of the ``ee_pose`` positions.

    Args:
        ee_pose: (T, 7) xyz + quat xyzw (only xyz is used; NaN rows give NaN speeds around them).
        t_ns: (T,) strictly increasing frame times in nanoseconds.
        filter_window: moving-average window of the velocity vectors in frames (odd; 0 or 1 = off).
    """
    vel = moving_average(finite_difference(np.asarray(ee_pose)[:, :3], t_ns), filter_window)
    return np.asarray(np.linalg.norm(vel, axis=1))


def stationary_intervals(
    speed: np.ndarray, threshold: float, t_ns: np.ndarray, min_dwell_s: float = 0.0
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Return the frames within the threshold and their maximal runs, dropping runs shorter than ``min_dwell_s``.

    Args:
        speed: (T,) speeds; NaN counts as moving.
        threshold: stationary when ``speed <= threshold`` (inclusive, as ``np.allclose``).
        t_ns: (T,) frame times in nanoseconds (for ``min_dwell_s``).
        min_dwell_s: a run counts when ``t[last] - t[first] >= min_dwell_s`` seconds (0 = every run counts).

    Returns:
        The (T,) bool mask of frames in counted runs, and the runs as inclusive (first, last) index pairs.
    """
    with np.errstate(invalid="ignore"):
        still = np.asarray(speed) <= threshold  # NaN -> False
    edges = np.diff(np.concatenate([[0], still.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    if min_dwell_s > 0 and len(starts):
        t = np.asarray(t_ns, dtype=np.int64)
        keep = (t[ends] - t[starts]) >= round(min_dwell_s * NS)
        for a, b in zip(starts[~keep], ends[~keep]):
            still[a : b + 1] = False
        starts, ends = starts[keep], ends[keep]
    return still, [(int(a), int(b)) for a, b in zip(starts, ends)]


def gripper_change_frames(gripper: np.ndarray) -> np.ndarray:
    """Return the frames i >= 1 whose gripper state differs from frame i - 1 (int64 indices)."""
    g = np.asarray(gripper)
    return np.flatnonzero(g[1:] != g[:-1]) + 1


def gripper_window_ok(gripper: np.ndarray, before: int = 2, after: int = 1) -> np.ndarray:
    """Return (T,) bool: the gripper state is constant over frames ``i - before .. i + after`` (clamped to the episode).

    With the defaults this is PerAct's ``gripper_state_no_change`` (frames i-2, i-1, i, i+1), with the indices
    below 0 clamped to 0 instead of wrapping around to the end of the episode.
    """
    g = np.asarray(gripper)
    T = len(g)
    change = np.zeros(T, dtype=np.int64)
    change[1:] = g[1:] != g[:-1]  # change[k]: frame k differs from frame k - 1
    cs = np.concatenate([[0], np.cumsum(change)])
    idx = np.arange(T)
    # the window's pairs (k-1, k) are k = i - before + 1 .. i + after
    lo, hi = np.clip(idx - before + 1, 0, T), np.clip(idx + after + 1, 0, T)
    return np.asarray(cs[np.maximum(hi, lo)] - cs[lo] == 0)


def _stop_candidates(still: np.ndarray, gripper: np.ndarray, cfg: KeyframeConfig) -> np.ndarray:
    """PerAct's stop conditions except the buffer: stationary, ``i < T - 2`` and the gripper window unchanged."""
    T = len(still)
    cand = still & gripper_window_ok(gripper, cfg.gripper_window_before, cfg.gripper_window_after)
    cand[max(T - 2, 0) :] = False
    return np.asarray(cand)


def peract_stops(still: np.ndarray, gripper: np.ndarray, cfg: KeyframeConfig) -> np.ndarray:
    """Return the stopped frames of PerAct's ``_is_stopped`` loop (frame 0 included when it is stopped).

    The buffer makes the loop sequential: a candidate is stopped when at least ``stop_buffer + 1`` frames have
    passed since the previous stop. It is computed greedily per run of consecutive candidates (a Python loop over
    runs, ``np.arange`` inside a run), which gives the per-frame loop's result.

    Args:
        still: (T,) bool, frames whose velocities are within the threshold.
        gripper: (T,) gripper states (any comparable values; constant = gripper rules off).
        cfg: the config (stop buffer and gripper window).
    """
    idx = np.flatnonzero(_stop_candidates(still, gripper, cfg))
    gap = cfg.stop_buffer + 1
    if gap <= 1 or len(idx) == 0:
        return idx
    breaks = np.flatnonzero(np.diff(idx) != 1) + 1
    starts = idx[np.concatenate([[0], breaks])]
    ends = idx[np.concatenate([breaks - 1, [len(idx) - 1]])]
    out: list[np.ndarray] = []
    allowed = -gap
    for a, b in zip(starts.tolist(), ends.tolist()):
        s = max(a, allowed)
        if s > b:
            continue
        sel = np.arange(s, b + 1, gap)
        out.append(sel)
        allowed = int(sel[-1]) + gap
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


def dwell_stops(
    still: np.ndarray,
    intervals: Sequence[tuple[int, int]],
    gripper: np.ndarray,
    gripper_keyframes: np.ndarray,
    cfg: KeyframeConfig,
) -> np.ndarray:
    """Return one stop per stationary interval (the dwell rule; see the module docstring).

    Args:
        still: (T,) bool, frames in counted stationary intervals.
        intervals: those intervals as inclusive (first, last) pairs, in order.
        gripper: (T,) gripper states.
        gripper_keyframes: the gripper-change keyframes (sorted), which stand for a stop next to them.
        cfg: the config (stop buffer and gripper window).
    """
    cand = _stop_candidates(still, gripper, cfg)
    stops: list[int] = []
    last = -(cfg.stop_buffer + 1)
    for a, b in intervals:
        if a == 0:  # the initial rest: the robot did not come to rest here
            continue
        lo = max(a, last + cfg.stop_buffer + 1)
        if lo > b:
            continue
        hits = np.flatnonzero(cand[lo : b + 1])
        if len(hits) == 0:
            continue
        s = lo + int(hits[0])
        k = np.searchsorted(gripper_keyframes, a - 1)
        if k < len(gripper_keyframes) and gripper_keyframes[k] < s:
            continue  # a gripper change at the start of the interval stands for the stop
        stops.append(s)
        last = s
    return np.asarray(stops, dtype=np.int64)


def marker_frames(markers_ns: Sequence[int], t_ns: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Map marker times to their nearest frames (sorted, unique) and warn about markers far outside the episode.

    Args:
        markers_ns: marker times in nanoseconds on the frames' clock.
        t_ns: (T,) strictly increasing frame times.

    Returns:
        The frame indices and warning lines for markers more than one frame period before the first frame or after
        the last (they are still mapped, to the first or last frame).
    """
    t = np.asarray(t_ns, dtype=np.int64)
    m = np.asarray(list(markers_ns), dtype=np.int64)
    if len(m) == 0:
        return np.zeros(0, dtype=np.int64), []
    j = np.clip(np.searchsorted(t, m), 1, len(t) - 1)
    nearest = np.where(np.abs(m - t[j - 1]) <= np.abs(t[j] - m), j - 1, j)
    period = int(np.median(np.diff(t)))
    far = m[(m < t[0] - period) | (m > t[-1] + period)]
    warnings = []
    if len(far):
        warnings.append(f"{len(far)} keyframe marker(s) outside the episode's time span "
                        f"({(t[0]) / NS:.3f}..{t[-1] / NS:.3f} s), e.g. at {far[0] / NS:.3f} s: mapped to the "
                        f"nearest frame")
    return np.unique(nearest), warnings


def next_keyframes(keyframes: np.ndarray, frame_count: int) -> np.ndarray:
    """Return (T,) int64: for frame t the first keyframe > t, and the last keyframe for itself and any frame after.

    Args:
        keyframes: (K,) sorted keyframe indices, K >= 1.
        frame_count: T.
    """
    kf = np.asarray(keyframes, dtype=np.int64)
    pos = np.searchsorted(kf, np.arange(frame_count), side="right")
    return np.asarray(kf[np.minimum(pos, len(kf) - 1)])


def time_keyframes(t_ns: np.ndarray, interval_s: float) -> np.ndarray:
    """Return the time-based keyframes of a recording without robot state (int64 indices, sorted, unique).

    For ``n = 1, 2, ...`` the first frame whose time is at or after ``t_ns[0] + n * interval_s``; frame 0 is never
    one (as in PerAct). The last frame is not added here (:func:`detect_keyframes` adds it with reason ``last``).

    Args:
        t_ns: (T,) strictly increasing frame times in ns.
        interval_s: seconds between keyframes, > 0.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    if len(t) < 2:
        return np.zeros(0, dtype=np.int64)
    step = max(1, round(interval_s * NS))
    n = int((t[-1] - t[0]) // step)
    targets = t[0] + step * np.arange(1, n + 1, dtype=np.int64)
    idx = np.unique(np.searchsorted(t, targets, side="left"))
    return np.asarray(idx[(idx > 0) & (idx < len(t))], dtype=np.int64)


# ------------------------------------------------------------------------------------------------- inputs


def _gripper_states(raw: np.ndarray | None, T: int, warnings: list[str]) -> np.ndarray | None:
    """Return the gripper states (T,) uint8 with unknowns filled, or None when unknown in every frame."""
    if raw is None:
        warnings.append("no gripper state: gripper rules off (no gripper-change keyframes, no gripper window)")
        return None
    g = np.asarray(raw)
    if g.shape != (T,):
        raise ValueError(f"gripper_open: expected shape ({T},), found {g.shape}")
    if np.issubdtype(g.dtype, np.floating):
        known = np.isfinite(g)
        vals = (np.where(known, g, 0.0) > 0.5).astype(np.uint8)
    else:
        known = g != GRIPPER_UNKNOWN
        vals = (g != 0).astype(np.uint8)
    if not known.any():
        warnings.append("gripper state unknown in every frame: gripper rules off (no gripper-change keyframes, "
                        "no gripper window)")
        return None
    if not known.all():
        n = int((~known).sum())
        idx = np.where(known, np.arange(T), 0)
        np.maximum.accumulate(idx, out=idx)
        first = int(np.argmax(known))
        idx[:first] = first
        vals = vals[idx]
        warnings.append(f"gripper state unknown in {n} of {T} frames: each takes the last known state")
    return vals


def _joint_signal(
    state: Mapping[str, np.ndarray], t_ns: np.ndarray, window: int, warnings: list[str], *, quiet: bool = False
) -> np.ndarray | None:
    """Return the joint speed (T,), filling NaN velocity rows from joint positions; None without joints."""
    T = len(t_ns)
    vel = state.get("joint_vel")
    pos = state.get("joint_pos")
    vel = None if vel is None else np.asarray(vel, dtype=np.float64)
    pos = None if pos is None else np.asarray(pos, dtype=np.float64)
    for name, a in (("joint_vel", vel), ("joint_pos", pos)):
        if a is not None and (a.ndim != 2 or a.shape[0] != T):
            raise ValueError(f"{name}: expected shape ({T}, J), found {a.shape}")
    if vel is not None and vel.shape[1] == 0:
        vel = None
    if pos is not None and pos.shape[1] == 0:
        pos = None
    if vel is None and pos is None:
        return None
    if vel is None:
        assert pos is not None
        vel = np.full(pos.shape, np.nan)
    bad = np.isnan(vel).any(axis=1)
    if bad.any():
        if pos is not None and pos.shape == vel.shape:
            fd = finite_difference(pos, t_ns)
            vel = np.where(np.isnan(vel), fd, vel)
            fixed = bad & ~np.isnan(vel).any(axis=1)
            if fixed.any() and not quiet:
                warnings.append(f"joint velocities unknown in {int(bad.sum())} of {T} frames: {int(fixed.sum())} "
                                f"filled by finite differences of the joint positions")
        if np.isnan(vel).all():
            return None
    return joint_speed(vel, window)


def _ee_signal(
    state: Mapping[str, np.ndarray], t_ns: np.ndarray, window: int
) -> np.ndarray | None:
    """Return the end-effector speed (T,), or None without any known end-effector position."""
    ee = state.get("ee_pose")
    if ee is None:
        return None
    ee = np.asarray(ee, dtype=np.float64)
    T = len(t_ns)
    if ee.ndim != 2 or ee.shape[0] != T or ee.shape[1] < 3:
        raise ValueError(f"ee_pose: expected shape ({T}, 7), found {ee.shape}")
    if np.isnan(ee[:, :3]).any(axis=1).all():
        return None
    return ee_speed(ee, t_ns, window)


# ------------------------------------------------------------------------------------------------- detection


def detect_keyframes(
    state: Mapping[str, np.ndarray],
    cfg: KeyframeConfig | None = None,
    *,
    markers_ns: Sequence[int] = (),
    episode: str = "episode",
    all_signals: bool = False,
) -> KeyframeResult:
    """Find the keyframes of one episode from its robot-state arrays.

    Args:
        state: ``t_ns`` (T,) int64 (required), and any of ``joint_vel`` / ``joint_pos`` (T, J) float64,
            ``ee_pose`` (T, 7) xyz + quat xyzw, ``gripper_open`` (T,) uint8 1/0/255 (unknown), bool or float
            (> 0.5 open, NaN unknown); NaN rows mean unknown. :meth:`EpisodeReader.state` returns these.
        cfg: the options (default :class:`KeyframeConfig()`).
        markers_ns: manual keyframe markers, ns on the frames' clock (``EpisodeManifest.keyframe_markers_ns``).
        episode: the episode's name for messages.
        all_signals: also compute the speed the criterion does not use (end-effector speed under ``joint``), for
            the timeline plot; otherwise it is computed only when needed and left None.

    Returns:
        The keyframes, their reasons, every frame's next keyframe and the signals behind them.

    Raises:
        KeyframeError: naming the episode and what is missing or wrong (no frame, no time stamps, times not
            increasing, mismatched shapes, criterion ``ee`` without an end-effector pose).
    """
    cfg = cfg or KeyframeConfig()
    if "t_ns" not in state:
        raise KeyframeError(f"episode {episode!r}: state has no 't_ns' (frame times); found {sorted(state)}")
    t_ns = np.asarray(state["t_ns"], dtype=np.int64)
    T = len(t_ns)
    if t_ns.ndim != 1 or T < 1:
        raise KeyframeError(f"episode {episode!r}: state 't_ns': expected at least one frame time, found shape "
                            f"{t_ns.shape}")
    if np.any(np.diff(t_ns) <= 0):
        k = int(np.flatnonzero(np.diff(t_ns) <= 0)[0])
        raise KeyframeError(f"episode {episode!r}: state 't_ns': expected strictly increasing frame times, found "
                            f"{t_ns[k]} then {t_ns[k + 1]} at frame {k}")
    warnings: list[str] = []
    need_signal = cfg.mode != "markers"
    try:
        js = _joint_signal(state, t_ns, cfg.filter_window, warnings, quiet=cfg.criterion == "ee")
        es = _ee_signal(state, t_ns, cfg.filter_window) if all_signals or cfg.criterion == "ee" or js is None else None
        gripper = _gripper_states(state.get("gripper_open"), T, warnings)
    except ValueError as err:
        raise KeyframeError(f"episode {episode!r}: state {err}") from err
    criterion: str = cfg.criterion
    if criterion == "joint" and js is None:
        if es is None:
            if need_signal:
                criterion = "time"
                warnings.append(f"no robot state (no joint velocities, joint positions or end-effector pose): a "
                                f"keyframe every {cfg.time_interval_s:g} s and the last frame (criterion 'time')")
        else:
            criterion = "ee"
            warnings.append(f"no joint velocities or positions: using the end-effector speed with threshold "
                            f"{cfg.ee_speed_threshold:g} m/s instead (criterion 'ee')")
    if criterion == "ee" and es is None and need_signal:
        raise KeyframeError(f"episode {episode!r}: criterion 'ee' needs an end-effector pose, found none (state "
                            f"'ee_pose' is missing or NaN in every frame); use criterion 'joint'")
    threshold = cfg.velocity_threshold if criterion == "joint" else cfg.ee_speed_threshold
    speed = js if criterion == "joint" else es if criterion == "ee" else None
    if speed is None:  # markers mode without any signal, or time-based keyframes
        speed = np.full(T, np.nan)
    elif need_signal:
        n_unknown = int(np.isnan(speed).sum())
        if n_unknown:
            warnings.append(f"speed unknown in {n_unknown} of {T} frames: treated as moving")
    still, intervals = stationary_intervals(speed, threshold, t_ns, cfg.min_dwell_s)
    g = gripper if gripper is not None else np.zeros(T, dtype=np.uint8)

    reasons: dict[int, list[str]] = {}

    def add(frames: np.ndarray | Sequence[int], why: str) -> None:
        for f in np.asarray(frames, dtype=np.int64).tolist():
            reasons.setdefault(int(f), []).append(why)

    if T == 1:
        warnings.append("one frame: it is the only keyframe and its own next keyframe")
    if cfg.mode != "markers":
        grip = gripper_change_frames(g) if cfg.gripper_change else np.zeros(0, dtype=np.int64)
        if criterion == "time":
            add(time_keyframes(t_ns, cfg.time_interval_s), "time")
        else:
            peract = cfg.rule == "peract"
            stops = peract_stops(still, g, cfg) if peract else dwell_stops(still, intervals, g, grip, cfg)
            add(stops[stops != 0], "stop")
        add(grip, "gripper")
        add([T - 1], "last")
        kf = sorted(reasons)
        if cfg.drop_adjacent_last and len(kf) > 1 and kf[-1] - 1 == kf[-2]:
            del reasons[kf[-2]]
    else:
        add([T - 1], "last")
    mk: list[int] = []
    if cfg.mode != "heuristic":
        frames, mwarn = marker_frames(markers_ns, t_ns)
        warnings.extend(mwarn)
        mk = frames.tolist()
        if not mk:
            warnings.append("no keyframe markers in the episode" + (": only the last frame is a keyframe"
                                                                     if cfg.mode == "markers" else ""))
        if cfg.mode == "merge" and mk:
            marr = np.asarray(mk)
            for f in [f for f, why in reasons.items() if why == ["stop"]]:
                if np.abs(marr - f).min() <= cfg.marker_tolerance:
                    del reasons[f]
        add(mk, "marker")
    keyframes = np.asarray(sorted(reasons), dtype=np.int64)
    return KeyframeResult(
        episode=episode,
        keyframes=keyframes,
        reasons=["+".join(reasons[int(k)]) for k in keyframes],
        next_keyframe=next_keyframes(keyframes, T),
        t_ns=t_ns,
        criterion=criterion,
        threshold=threshold,
        speed=speed,
        joint_speed=js,
        ee_speed=es,
        stationary=still,
        intervals=intervals,
        gripper=gripper,
        joint_threshold=cfg.velocity_threshold,
        ee_threshold=cfg.ee_speed_threshold,
        markers=mk,
        warnings=warnings,
        method=cfg.method,
    )
