"""Evaluation on held-out samples: rendering metrics on whole target views, action metrics.

Rendering: for each sample, target view 0 at t is rendered from ``V_now`` and view 0 at the next keyframe from
``V_future`` (deterministic samples, no masking, no augmentation), at the records' resolution. Metrics are pooled
over the pixels with valid depth whose point lies inside the workspace (the pixels the model is trained on): PSNR,
the PSNR of the best constant colour (each view's mean target colour: the constant-colour baseline) and depth
AbsRel. Actions: translation error (argmax of the summed 3D heatmap; mean and median over the samples), rotation
(``rot_acc``: all three argmax Euler bins right; ``rot_err_deg``: the geodesic error of the rotation decoded by each
axis's circular mean, :func:`~dynarend_data.model.action.decode_rotation_bins`; ``rot_err_argmax_deg``: that of the
argmax bins, PerAct's decoding) and gripper accuracy, with rotation and gripper decoded at the predicted position.

Diagnostics (what bounds the PSNR; rendering only), on the same pixels:

* ``psnr_voxel_oracle``: each pixel coloured with the mean colour of the sample's input points in the ``grid^3``
  voxel its measured surface point falls in: what a colour at the model's grid resolution scores with exact
  geometry (the input cloud and grid set it, not the model).
* ``psnr_voxel_oracle_weights``: those voxel colours composited with the model's own fine-pass weights: the figure
  its geometry leaves even with perfect voxel colours.
* ``psnr_head_surface``: the render head's colour at the measured surface point, without compositing: its colour.
* ``surface_weight``: the mean share of each ray's weight within 3 cm (camera z) of the measured depth.

``psnr`` well below ``psnr_voxel_oracle_weights`` means the colour is what is missing; ``psnr_voxel_oracle_weights``
well below ``psnr_voxel_oracle`` means the geometry (spread or misplaced density) is.

Action baselines (:func:`action_baselines`, reported beside the model's action metrics when ``evaluate`` is given
the training samples): ``nn_*``, the action of the training sample nearest by state (end-effector pose at t and
gripper state) as the prediction; ``mode_rot_err_deg`` / ``mode_gripper_acc``, the most common training bin of each
Euler axis and the most common gripper target for every sample; ``mean_trans_err_m``, the mean training target
position. Rotations of baselines go through the same bins as the model's (bin centres), so they compare like with
like.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from dynarend_data.model.action import ActionDecoder, decode_rotation_bins, rotation_error_deg
from dynarend_data.model.dynarend import DynaRend
from dynarend_data.records.reader import RecordsDataset
from dynarend_data.train.data import PrepConfig, _valid_pixels, collate, prepare_sample, view_rays

__all__ = ["EvalImage", "EvalResult", "action_baselines", "composite_voxel_colours", "evaluate", "render_view",
           "voxel_mean_colours"]

#: Metres of end-effector position that one radian of end-effector rotation counts as in the nearest-state baseline.
NN_ROTATION_M_PER_RAD = 0.1
#: Metres that a different gripper state at t counts as in the nearest-state baseline (it outweighs any pose).
NN_GRIPPER_M = 10.0

#: Distance (metres along camera z) from the measured depth within which ``surface_weight`` counts a ray's weight.
SURFACE_BAND = 0.03


@dataclass
class EvalImage:
    """One rendered view beside its target: ``(H, W, 3)`` float RGB in [0, 1], depth in metres, valid mask."""

    key: str
    which: str
    target_rgb: np.ndarray
    rgb: np.ndarray
    target_depth: np.ndarray
    depth: np.ndarray
    valid: np.ndarray


@dataclass
class EvalResult:
    """Metrics (name -> value) and the first rendered views."""

    metrics: dict[str, float]
    images: list[EvalImage] = field(default_factory=list)


@torch.no_grad()
def render_view(model: DynaRend, planes: Any, K: np.ndarray, T_base_cam: np.ndarray, H: int, W: int, *,
                chunk: int = 2048) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render a whole ``H x W`` view of one sample's planes: RGB ``(H, W, 3)``, depth ``(H, W)``, acc ``(H, W)``."""
    rgb, depth, acc, _, _ = _render_pixels(model, planes, K, T_base_cam, H, W, chunk=chunk)
    return rgb, depth, acc


def _render_pixels(model: DynaRend, planes: Any, K: np.ndarray, T_base_cam: np.ndarray, H: int, W: int, *,
                   chunk: int = 2048) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`render_view` plus the last pass's samples ``t (H*W, S)`` and weights ``(H*W, S)``."""
    v, u = np.mgrid[0:H, 0:W]
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    o, d = view_rays(K, T_base_cam, uv)
    dev = planes[0].device
    rgb, depth, acc, ts, ws = [], [], [], [], []
    for a in range(0, len(uv), chunk):
        oc = torch.from_numpy(o[a : a + chunk]).to(dev).unsqueeze(0)
        dc = torch.from_numpy(d[a : a + chunk]).to(dev).unsqueeze(0)
        c, f = model.render(planes, oc, dc, deterministic=True)
        out = f if f is not None else c
        rgb.append(out.rgb[0].float().cpu())
        depth.append(out.depth[0].float().cpu())
        acc.append(out.acc[0].float().cpu())
        ts.append(out.t[0].float().cpu())
        ws.append(out.weights[0].float().cpu())
    return (torch.cat(rgb).reshape(H, W, 3).numpy(), torch.cat(depth).reshape(H, W).numpy(),
            torch.cat(acc).reshape(H, W).numpy(), torch.cat(ts).numpy(), torch.cat(ws).numpy())


def voxel_mean_colours(points: np.ndarray, colors: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                       n: int) -> np.ndarray:
    """Mean colour ``(n^3, 3)`` of the points ``(N, 3)`` (colours ``(N, 3)`` in [0, 1]) in each voxel of the box.

    Voxel ``(i, j, k)`` is row ``(i n + j) n + k`` (the convention of :mod:`dynarend_data.model.triplane`); points
    outside the box are left out; an empty voxel gets the mean colour of all points inside (or grey without any).
    """
    cell, inside = _voxel_rows(points, lo, hi, n)
    cols = colors[inside].astype(np.float64)
    sums = np.zeros((n**3, 3))
    cnt = np.zeros(n**3)
    np.add.at(sums, cell[inside], cols)
    np.add.at(cnt, cell[inside], 1.0)
    fill = cols.mean(axis=0) if len(cols) else np.full(3, 0.5)
    return np.where(cnt[:, None] > 0, sums / np.maximum(cnt, 1.0)[:, None], fill)


def _voxel_rows(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Voxel row ``(i n + j) n + k`` of points ``(..., 3)`` and whether each is inside (the model's voxel_indices)."""
    from dynarend_data.model.triplane import voxel_indices

    def t64(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.asarray(a, np.float64))

    idx, inside = voxel_indices(t64(points), t64(lo), t64(hi), n)
    rows = (idx[..., 0] * n + idx[..., 1]) * n + idx[..., 2]
    return rows.numpy(), inside.numpy()


def composite_voxel_colours(vox: np.ndarray, origins: np.ndarray, dirs: np.ndarray, t: np.ndarray,
                            weights: np.ndarray, lo: np.ndarray, hi: np.ndarray, n: int,
                            background: float) -> np.ndarray:
    """Composite per-voxel colours ``vox (n^3, 3)`` along rays ``(R, 3)`` with samples ``t`` and ``weights (R, S)``.

    ``sum_i w_i vox[voxel(o + t_i d)] + (1 - sum_i w_i) background`` (samples outside the box add nothing).
    """
    pts = origins[:, None, :] + dirs[:, None, :] * t[..., None]
    cell, inside = _voxel_rows(pts, lo, hi, n)
    comp = (weights[..., None] * np.where(inside[..., None], vox[cell], 0.0)).sum(axis=1)
    return comp + (1.0 - weights.sum(axis=1))[:, None] * background


@torch.no_grad()
def _head_colour(model: DynaRend, planes: Any, points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """The render head's RGB ``(P, 3)`` at base-frame points ``(P, 3)`` seen along ``dirs (P, 3)``."""
    from dynarend_data.model.render import sample_triplane
    from dynarend_data.model.triplane import normalize_points

    dev = planes[0].device
    p = torch.from_numpy(points.astype(np.float32)).to(dev)
    d = torch.from_numpy(dirs.astype(np.float32)).to(dev)
    pl = tuple(x.float() for x in planes)
    feats = sample_triplane((pl[0], pl[1], pl[2]), normalize_points(p, model.lo, model.hi).unsqueeze(0))[0]
    _, rgb, _ = model.render_head(feats, d / d.norm(dim=-1, keepdim=True).clamp_min(1e-9))
    return rgb.float().cpu().numpy()


@torch.no_grad()
def evaluate(model: DynaRend, records: RecordsDataset, positions: Sequence[int] | np.ndarray, prep: PrepConfig,
             language: Callable[[list[str]], tuple[torch.Tensor, torch.Tensor]], device: torch.device, *,
             render: bool = True, actions: bool = True, keep_images: int = 0,
             baseline_positions: Sequence[int] | np.ndarray | None = None) -> EvalResult:
    """Evaluate ``model`` on the samples at records indices ``positions`` (see the module docstring).

    ``baseline_positions``: the training samples of the run (records indices); with them and ``actions``, the
    :func:`action_baselines` on the same samples are added to the metrics.
    """
    was_training = model.training
    model.eval()
    lo, hi = np.asarray(prep.lo), np.asarray(prep.hi)
    noaug = PrepConfig(**{**prep.__dict__, "augment": False, "phase": "finetune"})
    se: dict[str, float] = {"t": 0.0, "k": 0.0}
    se_base: dict[str, float] = {"t": 0.0, "k": 0.0}
    npx: dict[str, int] = {"t": 0, "k": 0}
    rel_sum, rel_n = 0.0, 0
    diag = {k: 0.0 for k in ("oracle", "oracle_w", "head", "band")}
    trans, rot_ok, rot_err, rot_err_argmax, grip_ok = [], [], [], [], []
    images: list[EvalImage] = []
    try:
        for s in records.iter_positions(np.asarray(positions, dtype=np.int64)):
            row = prepare_sample(s, noaug, 0)
            batch = collate([row])
            batch = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
            batch["lang"], batch["lang_valid"] = language(batch["instruction"])
            now, fut, _ = model.encode(batch, mask_ratio=0.0)
            if render:
                vox = voxel_mean_colours(s["points"], s["colors"].astype(np.float64) / 255.0, lo, hi, model.cfg.grid)
                for which, planes in (("t", now), ("k", fut)):
                    R = s[f"{which}.rgb"].shape[1]
                    K = s[f"{which}.intrinsics"][0].astype(np.float64)
                    T = s[f"{which}.t_base_cam"][0].astype(np.float64)
                    tgt_rgb = s[f"{which}.rgb"][0].astype(np.float32) / 255.0
                    tgt_d = s[f"{which}.depth"][0].astype(np.float32)
                    ok = _valid_pixels(tgt_d, s[f"{which}.mask"][0], K, T, lo, hi)
                    rgb, depth, _, ts, ws = _render_pixels(model, planes, K, T, R, R)
                    if ok.any():
                        tgt = tgt_rgb[ok]
                        se[which] += float(((rgb[ok] - tgt) ** 2).mean(axis=1).sum())
                        se_base[which] += float(((tgt - tgt.mean(axis=0)) ** 2).mean(axis=1).sum())
                        npx[which] += int(ok.sum())
                        rel_sum += float((np.abs(depth[ok] - tgt_d[ok]) / tgt_d[ok]).sum())
                        rel_n += int(ok.sum())
                        _diagnose(diag, model, planes, vox, K, T, ok, tgt, tgt_d[ok], ts[ok.ravel()],
                                  ws[ok.ravel()], lo, hi)
                    if len(images) < keep_images:
                        images.append(EvalImage(str(s["__key__"]), which, tgt_rgb, rgb, tgt_d, depth, ok))
            if actions and "action_pos" in row:  # camera-only samples have no action to compare with
                logits = model.action.heatmaps(fut)
                pos = ActionDecoder.decode_position(logits, model.lo, model.hi)
                rl, gl = model.action.query(fut, pos, model.lo, model.hi)
                trans.append(float((pos[0] - batch["action_pos"][0]).norm()))
                bins = decode_rotation_bins(rl)[0]
                rot_ok.append(float(np.all(bins == row["rot_bins"])))
                q_true = row["action_quat"].astype(np.float64)
                rot_err_argmax.append(float(rotation_error_deg(bins, q_true, prep.rotation_bin_deg)))
                rot_err.append(float(rotation_error_deg(decode_rotation_bins(rl, "mean")[0], q_true,
                                                        prep.rotation_bin_deg)))
                if bool(row.get("gripper_known", True)):  # an unknown gripper (-1 in the records) is not scored
                    grip_ok.append(float(int(gl.argmax(dim=-1)[0]) == int(row["gripper"])))
    finally:
        model.train(was_training)

    def _psnr(err: float, n: int) -> float:
        return 10.0 * math.log10(1.0 / max(err / n, 1e-10)) if n else float("nan")

    m: dict[str, float] = {"samples": float(len(positions))}
    if render:
        n_all = npx["t"] + npx["k"]
        m |= {"psnr": _psnr(se["t"] + se["k"], n_all), "psnr_t": _psnr(se["t"], npx["t"]),
              "psnr_k": _psnr(se["k"], npx["k"]), "psnr_constant": _psnr(se_base["t"] + se_base["k"], n_all),
              "depth_absrel": rel_sum / rel_n if rel_n else float("nan"),
              "psnr_voxel_oracle": _psnr(diag["oracle"], rel_n),
              "psnr_voxel_oracle_weights": _psnr(diag["oracle_w"], rel_n),
              "psnr_head_surface": _psnr(diag["head"], rel_n),
              "surface_weight": diag["band"] / rel_n if rel_n else float("nan")}
    if actions and trans:
        m |= {"trans_err_m": float(np.mean(trans)), "trans_err_median_m": float(np.median(trans)),
              "rot_acc": float(np.mean(rot_ok)),
              "rot_err_deg": float(np.mean(rot_err)), "rot_err_argmax_deg": float(np.mean(rot_err_argmax))}
        if grip_ok:
            m["gripper_acc"] = float(np.mean(grip_ok))
        if baseline_positions is not None and len(baseline_positions):
            m |= action_baselines(records, baseline_positions, positions, prep.rotation_bin_deg)
    return EvalResult(m, images)


def _action_labels(records: RecordsDataset, positions: Sequence[int] | np.ndarray) -> dict[str, np.ndarray]:
    """The action and state arrays of the samples at ``positions`` that have an action (un-augmented)."""
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("pos", "quat", "grip", "ee", "grip_t")}
    for s in records.iter_positions(np.asarray(positions, dtype=np.int64)):
        if "action.position" not in s:  # camera-only samples have no action
            continue
        rows["pos"].append(np.asarray(s["action.position"], np.float64).reshape(3))
        rows["quat"].append(np.asarray(s["action.quaternion"], np.float64).reshape(4))
        rows["grip"].append(np.asarray(s["action.gripper_open"], np.float64).reshape(-1)[:1])
        ee = s.get("state.ee_pose")
        rows["ee"].append(np.asarray(ee, np.float64).reshape(7) if ee is not None else np.full(7, np.nan))
        gt = s.get("state.gripper_open")
        rows["grip_t"].append(np.asarray(gt, np.float64).reshape(-1)[:1] if gt is not None else np.full(1, -1.0))
    return {k: np.asarray(v).reshape(len(v), -1) for k, v in rows.items()}


def action_baselines(records: RecordsDataset, train_positions: Sequence[int] | np.ndarray,
                     eval_positions: Sequence[int] | np.ndarray, bin_deg: float) -> dict[str, float]:
    """Action metrics of predictions that use no model, on the samples at ``eval_positions`` (module docstring).

    * ``nn_trans_err_m``, ``nn_rot_err_deg``, ``nn_gripper_acc``: the action of the training sample nearest by
      state, ``|p - p'| + NN_ROTATION_M_PER_RAD * angle(R, R') + NN_GRIPPER_M * [gripper at t differs]`` over the
      end effector at t (``state.ee_pose``, ``state.gripper_open``); left out when the samples have no end-effector
      state.
    * ``mode_rot_err_deg``: the most common training bin of each Euler axis; ``mode_gripper_acc``: the most common
      training gripper target; ``mean_trans_err_m``: the mean training target position.

    Gripper accuracy counts only samples whose gripper target is known (not -1), as the model's.
    """
    from dynarend_data.geometry.se3 import quat_xyzw_to_matrix, rotation_distance
    from dynarend_data.model.action import quat_to_bins

    tr, ev = _action_labels(records, train_positions), _action_labels(records, eval_positions)
    if not len(tr["pos"]) or not len(ev["pos"]):
        return {}
    known = ev["grip"][:, 0] >= 0.0
    ev_open = ev["grip"][:, 0] > 0.5
    tr_bins = quat_to_bins(tr["quat"], bin_deg)
    out: dict[str, float] = {"mean_trans_err_m": float(np.linalg.norm(ev["pos"] - tr["pos"].mean(axis=0),
                                                                      axis=1).mean())}
    mode = np.array([np.bincount(tr_bins[:, a]).argmax() for a in range(3)])
    out["mode_rot_err_deg"] = float(rotation_error_deg(np.broadcast_to(mode, (len(ev["quat"]), 3)), ev["quat"],
                                                       bin_deg).mean())
    tr_known = tr["grip"][:, 0] >= 0.0
    if known.any() and tr_known.any():
        mode_open = bool(np.mean(tr["grip"][tr_known, 0] > 0.5) >= 0.5)
        out["mode_gripper_acc"] = float(np.mean(ev_open[known] == mode_open))
    if np.isfinite(tr["ee"]).all() and np.isfinite(ev["ee"]).all():
        R_tr, R_ev = quat_xyzw_to_matrix(tr["ee"][:, 3:]), quat_xyzw_to_matrix(ev["ee"][:, 3:])
        d = (np.linalg.norm(ev["ee"][:, None, :3] - tr["ee"][None, :, :3], axis=-1)
             + NN_ROTATION_M_PER_RAD * rotation_distance(R_ev[:, None], R_tr[None, :])
             + NN_GRIPPER_M * (np.sign(ev["grip_t"][:, None, 0] - 0.5) != np.sign(tr["grip_t"][None, :, 0] - 0.5)))
        nn = d.argmin(axis=1)
        out["nn_trans_err_m"] = float(np.linalg.norm(ev["pos"] - tr["pos"][nn], axis=1).mean())
        out["nn_rot_err_deg"] = float(rotation_error_deg(tr_bins[nn], ev["quat"], bin_deg).mean())
        if known.any():
            out["nn_gripper_acc"] = float(np.mean((tr["grip"][nn, 0] > 0.5)[known] == ev_open[known]))
    return out


def _diagnose(acc: dict[str, float], model: DynaRend, planes: Any, vox: np.ndarray, K: np.ndarray, T: np.ndarray,
              ok: np.ndarray, tgt: np.ndarray, tgt_d: np.ndarray, ts: np.ndarray, ws: np.ndarray, lo: np.ndarray,
              hi: np.ndarray) -> None:
    """Add one view's squared errors of the diagnostics (module docstring) over its scored pixels ``ok``.

    ``vox``: the sample's :func:`voxel_mean_colours`; ``ts``, ``ws``: the scored pixels' samples and weights.
    """
    n = model.cfg.grid
    v, u = np.nonzero(ok)
    o, d = view_rays(K, T, np.stack([u, v], axis=1))
    surf = o + d * tgt_d[:, None]
    comp = composite_voxel_colours(vox, o, d, ts, ws, lo, hi, n, model.cfg.background)
    acc["oracle"] += float(((vox[_voxel_rows(surf, lo, hi, n)[0]] - tgt) ** 2).mean(axis=1).sum())
    acc["oracle_w"] += float(((comp - tgt) ** 2).mean(axis=1).sum())
    acc["head"] += float(((_head_colour(model, planes, surf, d) - tgt) ** 2).mean(axis=1).sum())
    acc["band"] += float((ws * (np.abs(ts - tgt_d[:, None]) < SURFACE_BAND)).sum())
