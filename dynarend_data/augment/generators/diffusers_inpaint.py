"""``diffusers-inpaint``: a diffusers inpainting pipeline (e.g. Stable Diffusion inpainting) fills the holes.

The pipeline (``AutoPipelineForInpainting``) loads from a local directory or hub id; each view is inpainted with its
warped image as the image and its holes (dilated by ``dilate`` pixels) as the mask (white = repaint), in batches,
in float16 on CUDA. The known pixels are pasted back afterwards (the VAE round trip changes them slightly), the
usual composite of inpainting pipelines.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from dynarend_data.augment.generators.base import WarpedTrajectory
from dynarend_data.errors import ConfigError
from dynarend_data.plugins import require


class DiffusersInpaintGenerator:
    """Inpaint every warped view with a diffusers inpainting pipeline.

    Args:
        model: local directory or hub id (e.g. ``stable-diffusion-v1-5/stable-diffusion-inpainting``).
        prompt: text prompt (default empty: unconditional filling); ``negative_prompt`` likewise.
        steps: denoising steps.
        guidance_scale: classifier-free guidance (<= 1 turns it off).
        strength: how much of the masked content is re-noised (1: from pure noise, as inpainting checkpoints expect).
        size: side the pipeline runs at (views are resized to it and back; a multiple of 8; None: the views' size).
        dilate: grow the holes by this many pixels (the unreliable rim of every hole is repainted too).
        batch_size: views per pipeline call.
        seed: noise seed (each view gets ``seed + index``), for reproducible output.
        device: torch device; dtype ``auto`` is float16 on CUDA, float32 elsewhere.
        local_files_only: never contact the hub.
    """

    name = "diffusers-inpaint"

    def __init__(self, *, model: str, prompt: str = "", negative_prompt: str = "", steps: int = 25,
                 guidance_scale: float = 1.0, strength: float = 1.0, size: int | None = None, dilate: int = 2,
                 batch_size: int = 4, seed: int = 0, device: str = "cpu", dtype: str = "auto",
                 local_files_only: bool = False) -> None:
        from dynarend_data.augment.depth.depth_anything import torch_dtype

        dif = require("diffusers", what="generator 'diffusers-inpaint'")
        require("transformers", extra="diffusers", what="generator 'diffusers-inpaint'")
        if size is not None and (int(size) < 8 or int(size) % 8):
            raise ConfigError(f"generator 'diffusers-inpaint': size must be a multiple of 8, found {size}")
        self.device = str(device)
        self.dtype = torch_dtype(dtype, self.device)
        try:
            with warnings.catch_warnings():  # newer diffusers call it dtype; torch_dtype works in every version
                warnings.filterwarnings("ignore", message=".*torch_dtype.*", category=FutureWarning)
                self.pipe: Any = dif.AutoPipelineForInpainting.from_pretrained(
                    str(model), torch_dtype=self.dtype, local_files_only=local_files_only, safety_checker=None)
        except (OSError, ValueError, TypeError) as err:
            raise ConfigError(f"generator 'diffusers-inpaint': cannot load an inpainting pipeline from {model!r} "
                              f"(a local directory or a hub id): {err}") from err
        self.pipe.to(self.device)
        self.pipe.set_progress_bar_config(disable=True)
        self.model_id, self.prompt, self.negative_prompt = str(model), str(prompt), str(negative_prompt)
        self.steps, self.guidance_scale, self.strength = int(steps), float(guidance_scale), float(strength)
        self.size, self.dilate = (int(size) if size is not None else None), int(dilate)
        self.batch_size, self.seed = int(batch_size), int(seed)

    def config(self) -> dict[str, Any]:
        """Everything that changes the output."""
        return {"model": self.model_id, "prompt": self.prompt, "negative_prompt": self.negative_prompt,
                "steps": self.steps, "guidance_scale": self.guidance_scale, "strength": self.strength,
                "size": self.size, "dilate": self.dilate, "seed": self.seed,
                "dtype": str(self.dtype).removeprefix("torch.")}

    def generate(self, reference: np.ndarray, warped: WarpedTrajectory) -> np.ndarray:
        """Inpaint the holes of every view; known pixels (outside the dilated holes) kept exactly."""
        import cv2
        import torch
        from PIL import Image

        H, W = warped.size
        side = self.size or None
        ph, pw = (side, side) if side else (H - H % 8, W - W % 8)
        holes = ~warped.mask
        if self.dilate:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * self.dilate + 1, 2 * self.dilate + 1))
            holes = np.stack([cv2.dilate(h.astype(np.uint8), k) > 0 for h in holes])
        out = warped.rgb.copy()
        todo = [n for n in range(warped.frames) if holes[n].any()]
        for s in range(0, len(todo), self.batch_size):
            idx = todo[s:s + self.batch_size]
            images = [Image.fromarray(warped.rgb[n]).resize((pw, ph), Image.Resampling.BICUBIC) for n in idx]
            masks = [Image.fromarray(holes[n].astype(np.uint8) * 255).resize((pw, ph), Image.Resampling.NEAREST)
                     for n in idx]
            gens = [torch.Generator(device="cpu").manual_seed(self.seed + n) for n in idx]
            kwargs: dict[str, Any] = {}
            if self.guidance_scale > 1 and self.negative_prompt:
                kwargs["negative_prompt"] = [self.negative_prompt] * len(idx)
            res = self.pipe(prompt=[self.prompt] * len(idx), image=images, mask_image=masks, height=ph, width=pw,
                            num_inference_steps=self.steps, guidance_scale=self.guidance_scale,
                            strength=self.strength, generator=gens, output_type="np", **kwargs).images
            for n, img in zip(idx, res):
                rgb: np.ndarray = np.clip(np.round(np.asarray(img) * 255), 0, 255).astype(np.uint8)
                if rgb.shape[:2] != (H, W):
                    rgb = np.asarray(cv2.resize(rgb, (W, H), interpolation=cv2.INTER_CUBIC), np.uint8)
                out[n] = np.where(holes[n][..., None], rgb, warped.rgb[n])
        return out
