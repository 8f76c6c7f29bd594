"""Feature teachers: ``none``, ``dinov2`` (``transformers``) and ``radio`` (a local torch.hub checkout of RADIO).

Both models see the whole view, resized to ``resolution`` x ``resolution`` (a multiple of the patch size; the views
are square crops already), so patch ``(i, j)`` of the output covers the same part of the view at any view size;
no centre crop (an image processor's default crop would cut the view's border off the feature map).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dynarend_data.errors import ConfigError
from dynarend_data.plugins import require

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class NoneTeacher:
    """No semantic targets: the stage writes nothing for it."""

    name = "none"
    device = "cpu"
    batch_size = 64

    def config(self) -> dict[str, Any]:
        """No settings."""
        return {}

    def features(self, images: np.ndarray) -> np.ndarray:
        """An empty ``(F, 0, 0, 0)`` array."""
        return np.zeros((images.shape[0], 0, 0, 0), np.float16)


def _to_tensor(images: np.ndarray, size: int, mean: Any, std: Any, device: str, dtype: Any) -> Any:
    """``(F, H, W, 3) uint8`` -> normalised ``(F, 3, size, size)`` (bicubic, antialiased resize)."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0
    if x.shape[-2:] != (size, size):
        x = torch.nn.functional.interpolate(x, size=(size, size), mode="bicubic", align_corners=False,
                                            antialias=True).clamp(0, 1)
    if mean is not None:
        x = (x - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)
    return x.to(device, dtype)


def _check_resolution(who: str, resolution: int, patch: int) -> int:
    if int(resolution) < patch or int(resolution) % patch:
        raise ConfigError(f"teacher {who!r}: resolution must be a positive multiple of the patch size {patch}, "
                          f"found {resolution}")
    return int(resolution)


class Dinov2Teacher:
    """DINOv2 patch features (``AutoModel``: ``Dinov2Model`` or ``Dinov2WithRegistersModel``).

    Args:
        model: local directory or hub id (e.g. ``facebook/dinov2-small``).
        resolution: input side in pixels (multiple of the patch size; default 224 -> 16x16 patches at patch 14).
        device: torch device.
        dtype: ``auto`` (float16 on CUDA), ``float32``, ``float16``, ``bfloat16``.
        batch_size: images per forward pass.
        normalize: L2-normalise every patch feature.
        local_files_only: never contact the hub.
    """

    name = "dinov2"

    def __init__(self, *, model: str, resolution: int = 224, device: str = "cpu", dtype: str = "auto",
                 batch_size: int = 16, normalize: bool = False, local_files_only: bool = False) -> None:
        from dynarend_data.augment.depth.depth_anything import torch_dtype

        tr = require("transformers", what="teacher 'dinov2'")
        self.device = str(device)
        self.dtype = torch_dtype(dtype, self.device)
        try:
            self.model: Any = tr.AutoModel.from_pretrained(str(model), local_files_only=local_files_only,
                                                           dtype=self.dtype)
        except (OSError, ValueError) as err:
            raise ConfigError(f"teacher 'dinov2': cannot load a DINOv2 model from {model!r} (a local directory or a "
                              f"hub id): {err}") from err
        self.model.eval().to(self.device)
        self.patch = int(self.model.config.patch_size)
        self.resolution = _check_resolution("dinov2", resolution, self.patch)
        self.batch_size = int(batch_size)
        self.normalize = bool(normalize)
        self.model_id = str(model)
        mean, std = IMAGENET_MEAN, IMAGENET_STD
        try:
            proc = tr.AutoImageProcessor.from_pretrained(str(model), local_files_only=True)
            mean, std = tuple(proc.image_mean), tuple(proc.image_std)
        except (OSError, ValueError, AttributeError, TypeError):
            pass  # no processor config saved: DINOv2 was trained with the ImageNet statistics
        self.mean, self.std = mean, std

    def config(self) -> dict[str, Any]:
        """Model, input size, precision, normalisation."""
        return {"model": self.model_id, "resolution": self.resolution, "dtype": str(self.dtype).removeprefix("torch."),
                "normalize": self.normalize, "mean": list(self.mean), "std": list(self.std)}

    def features(self, images: np.ndarray) -> np.ndarray:
        """``(F, r/p, r/p, C) float16`` patch features (CLS and register tokens dropped)."""
        import torch

        g = self.resolution // self.patch
        outs = []
        for s in range(0, images.shape[0], self.batch_size):
            x = _to_tensor(images[s:s + self.batch_size], self.resolution, self.mean, self.std, self.device,
                           self.dtype)
            with torch.inference_mode():
                tokens = self.model(pixel_values=x).last_hidden_state
            f = tokens[:, -g * g:].float().reshape(len(x), g, g, -1)
            if self.normalize:
                f = torch.nn.functional.normalize(f, dim=-1)
            outs.append(f.cpu().numpy().astype(np.float16))
        return np.concatenate(outs)


class RadioTeacher:
    """NVIDIA RADIO (RADIOv2.5 in the paper) from a local checkout of https://github.com/NVlabs/RADIO.

    Loaded with ``torch.hub.load(repo, "radio_model", source="local", version=version)``; the model takes RGB in
    [0, 1] (it normalises inside) and returns ``(summary, spatial)`` with ``spatial`` ``(B, N, C)`` patch tokens.

    Args:
        repo: the RADIO checkout (a folder with ``hubconf.py``).
        version: a checkpoint file path or a version name the checkout knows (e.g. ``radio_v2.5-b``).
        resolution: input side in pixels (a multiple of the model's patch size).
        device, dtype, batch_size, normalize: as for ``dinov2``.
        hub_kwargs: more keyword arguments of ``radio_model`` (e.g. ``{"adaptor_names": ...}``).
    """

    name = "radio"

    def __init__(self, *, repo: str | None = None, version: str | None = None, resolution: int = 256,
                 device: str = "cpu", dtype: str = "auto", batch_size: int = 16, normalize: bool = False,
                 hub_kwargs: dict[str, Any] | None = None) -> None:
        import torch

        from dynarend_data.augment.depth.depth_anything import torch_dtype

        need = ("teacher 'radio' needs repo=DIR, a local checkout of https://github.com/NVlabs/RADIO (the folder "
                "with hubconf.py), and version=CHECKPOINT, a RADIO checkpoint file (.pth.tar) or a version name the "
                "checkout resolves (e.g. radio_v2.5-b); e.g. --teacher radio --teacher-arg repo=/opt/RADIO "
                "--teacher-arg version=/weights/radio_v2.5-b.pth.tar")
        if repo is None or version is None:
            missing = [n for n, v in (("repo", repo), ("version", version)) if v is None]
            raise ConfigError(f"{need}; missing: {', '.join(missing)}")
        if not (Path(repo) / "hubconf.py").is_file():
            raise ConfigError(f"{need}; {repo!r} has no hubconf.py")
        if Path(str(version)).suffix in (".tar", ".pth", ".pt") and not Path(str(version)).is_file():
            raise ConfigError(f"{need}; checkpoint {version!r} does not exist")
        self.device = str(device)
        self.dtype = torch_dtype(dtype, self.device)
        try:
            self.model: Any = torch.hub.load(str(repo), "radio_model", source="local", version=str(version),
                                             progress=False, **(hub_kwargs or {}))
        except Exception as err:  # hubconf code is third-party: any failure is a load failure
            raise ConfigError(f"teacher 'radio': torch.hub.load({repo!r}, 'radio_model', version={version!r}) "
                              f"failed: {type(err).__name__}: {err}") from err
        self.model.eval().to(self.device, self.dtype)
        self.patch = int(getattr(self.model, "patch_size", 16))
        self.resolution = _check_resolution("radio", resolution, self.patch)
        self.batch_size = int(batch_size)
        self.normalize = bool(normalize)
        self.repo, self.version, self.hub_kwargs = str(repo), str(version), dict(hub_kwargs or {})

    def config(self) -> dict[str, Any]:
        """Checkout, checkpoint, input size, precision."""
        return {"repo": self.repo, "version": self.version, "resolution": self.resolution,
                "dtype": str(self.dtype).removeprefix("torch."), "normalize": self.normalize,
                "hub_kwargs": self.hub_kwargs}

    def features(self, images: np.ndarray) -> np.ndarray:
        """``(F, r/p, r/p, C) float16`` spatial features."""
        import torch

        g = self.resolution // self.patch
        outs = []
        for s in range(0, images.shape[0], self.batch_size):
            x = _to_tensor(images[s:s + self.batch_size], self.resolution, None, None, self.device, self.dtype)
            with torch.inference_mode():
                out = self.model(x)
            spatial = out[1] if isinstance(out, (tuple, list)) else out.features
            f = spatial.float()
            if f.ndim == 3:
                f = f.reshape(len(x), g, g, -1)
            elif f.ndim == 4 and f.shape[1] != g:  # (B, C, h, w)
                f = f.permute(0, 2, 3, 1)
            if self.normalize:
                f = torch.nn.functional.normalize(f, dim=-1)
            outs.append(f.cpu().numpy().astype(np.float16))
        return np.concatenate(outs)
