"""Exact ray casting of the synthetic scene (open3d's Embree-backed ``RaycastingScene``).

Rays go through every pixel centre of a (possibly distorted) camera with camera-frame direction z = 1, so the
ray parameter of a hit is the z-depth itself. Colour comes from the hit object's procedural texture at the hit
point in the object's frame, shaded with a fixed light (view-independent), so a point looks the same from every
camera.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dynarend_data.synthetic.scene import Primitive, make_mesh, shade, texture_color


@dataclass(frozen=True)
class PosedPrimitive:
    """A primitive at a pose: what one frame of the scene is made of."""

    prim: Primitive
    T_base_obj: np.ndarray


@dataclass(frozen=True)
class RenderResult:
    """One rendered view: (H, W, 3) uint8 RGB, (H, W) float32 z-depth (0 = no hit), (H, W) int32 object id."""

    rgb: np.ndarray
    depth_m: np.ndarray
    object_id: np.ndarray


class Raycaster:
    """Renders lists of posed primitives; caches each primitive's mesh."""

    def __init__(self) -> None:
        """Create an empty mesh cache."""
        self._meshes: dict[tuple[object, ...], tuple[np.ndarray, np.ndarray]] = {}

    def _mesh(self, prim: Primitive) -> tuple[np.ndarray, np.ndarray]:
        key = (prim.kind, prim.size)
        if key not in self._meshes:
            self._meshes[key] = make_mesh(prim)
        return self._meshes[key]

    def render(
        self,
        objects: Sequence[PosedPrimitive],
        rays_cam: np.ndarray,
        T_base_cam: np.ndarray,
        far: float = np.inf,
    ) -> RenderResult:
        """Cast one ray per pixel and shade the hits.

        Args:
            objects: the scene at one instant.
            rays_cam: (H, W, 3) camera-frame ray directions with z = 1 (``CameraIntrinsics.pixel_rays()``).
            T_base_cam: (4, 4) camera pose in the base frame.
            far: hits farther than this (z-depth) are recorded as no measurement.

        Returns:
            The rendered RGB, depth and object ids.
        """
        import open3d as o3d

        H, W, _ = rays_cam.shape
        scene = o3d.t.geometry.RaycastingScene()
        geometry_to_index: dict[int, int] = {}
        for i, obj in enumerate(objects):
            verts, tris = self._mesh(obj.prim)
            v_base = (verts.astype(np.float64) @ obj.T_base_obj[:3, :3].T + obj.T_base_obj[:3, 3]).astype(np.float32)
            gid = scene.add_triangles(o3d.core.Tensor.from_numpy(v_base), o3d.core.Tensor.from_numpy(tris))
            geometry_to_index[int(gid)] = i
        R, t = T_base_cam[:3, :3], T_base_cam[:3, 3]
        dirs = rays_cam.reshape(-1, 3) @ R.T
        rays = np.empty((H * W, 6), dtype=np.float32)
        rays[:, :3] = t
        rays[:, 3:] = dirs
        hit = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t_hit = hit["t_hit"].numpy()
        gids = hit["geometry_ids"].numpy().astype(np.int64)
        normals = hit["primitive_normals"].numpy()
        valid = np.isfinite(t_hit) & (t_hit <= far) & (t_hit > 0)
        depth = np.where(valid, t_hit, 0.0).astype(np.float32)
        rgb = np.zeros((H * W, 3), dtype=np.uint8)
        oid = np.zeros(H * W, dtype=np.int32)
        idx = np.flatnonzero(valid)
        order = np.argsort(gids[idx], kind="stable")
        idx = idx[order]
        present, starts = np.unique(gids[idx], return_index=True)
        for gid, sel in zip(present, np.split(idx, starts[1:])):
            obj = objects[geometry_to_index[int(gid)]]
            p_base = t + dirs[sel] * t_hit[sel, None].astype(np.float64)
            p_obj = (p_base - obj.T_base_obj[:3, 3]) @ obj.T_base_obj[:3, :3]
            rgb[sel] = shade(texture_color(obj.prim, p_obj), normals[sel])
            oid[sel] = obj.prim.object_id
        return RenderResult(rgb.reshape(H, W, 3), depth.reshape(H, W), oid.reshape(H, W))
