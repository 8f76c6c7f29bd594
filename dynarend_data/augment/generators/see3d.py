"""``see3d``: an adapter that runs See3D's warp-conditioned multi-view pipeline (https://github.com/baaivision/See3D).

See3D is not a package: its ``inference.py`` is run from a user's checkout, with the weights folder as
``--base_model_path``. The adapter writes each trajectory in the layout that script reads (a reference image in
``reference_images/``, ``warp_NN.png`` and ``mask_NN.png`` (white = valid) in ``warp_images/``), runs
``python inference.py --single_view --base_model_path W --source_imgs_dir R/ --warp_root_dir P --output_dir O``
in the checkout, and reads ``predict_warp_NN.png.jpg`` (or ``SR_predict_...`` with ``super_resolution``) back,
resized to the views' size, known pixels pasted back.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from dynarend_data.augment.generators.base import WarpedTrajectory, read_image, write_image
from dynarend_data.errors import AugmentError, ConfigError

_NEED = ("generator 'see3d' needs checkout=DIR, a clone of https://github.com/baaivision/See3D (the folder with "
         "inference.py, mv_diffusion.py; its requirements installed in the Python given as python=..., default this "
         "one), and weights=DIR, See3D's MVD_weights folder (with tokenizer/, unet/single/ema-checkpoint/ and "
         "unet/SR/ema-checkpoint/); e.g. --generator see3d --generator-arg checkout=/opt/See3D "
         "--generator-arg weights=/opt/See3D/checkpoint/MVD_weights")


class See3DGenerator:
    """Run See3D's ``inference.py`` on every trajectory.

    Args:
        checkout: See3D clone (with ``inference.py``).
        weights: the ``MVD_weights`` folder (``--base_model_path``).
        python: interpreter with See3D's requirements (default: this one).
        single_view: See3D's ``--single_view`` mode (one reference image: ours); False uses ``unet/sparse``.
        super_resolution: also run See3D's 2x super-resolution pass and read its outputs.
        keep_known: paste the warped pixels back over the output where the mask is valid.
        timeout_s: longest a run may take.
        device: CUDA device index the run sees (``cuda:1`` -> ``CUDA_VISIBLE_DEVICES=1``); ``cpu`` leaves it unset.
    """

    name = "see3d"
    batch_size = 25

    def __init__(self, *, checkout: str | None = None, weights: str | None = None, python: str | None = None,
                 single_view: bool = True, super_resolution: bool = False, keep_known: bool = True,
                 timeout_s: float = 3600.0, device: str = "cuda") -> None:
        missing = [n for n, v in (("checkout", checkout), ("weights", weights)) if not v]
        if missing:
            raise ConfigError(f"{_NEED}; missing: {', '.join(missing)}")
        assert checkout is not None and weights is not None
        co, w = Path(checkout), Path(weights)
        if not (co / "inference.py").is_file():
            raise ConfigError(f"{_NEED}; {str(co)!r} has no inference.py")
        mode = "single" if single_view else "sparse"
        need = [w / "tokenizer", w / "unet" / mode / "ema-checkpoint", w / "unet" / "SR" / "ema-checkpoint"]
        absent = [str(p.relative_to(w)) for p in need if not p.is_dir()]
        if absent:
            raise ConfigError(f"{_NEED}; {str(w)!r} lacks {', '.join(absent)}")
        self.checkout, self.weights = co.resolve(), w.resolve()
        self.python = python or sys.executable
        self.single_view, self.super_resolution = bool(single_view), bool(super_resolution)
        self.keep_known, self.timeout_s, self.device = bool(keep_known), float(timeout_s), str(device)

    def config(self) -> dict[str, Any]:
        """Checkout, weights and modes."""
        return {"checkout": str(self.checkout), "weights": str(self.weights), "single_view": self.single_view,
                "super_resolution": self.super_resolution, "keep_known": self.keep_known}

    def generate(self, reference: np.ndarray, warped: WarpedTrajectory) -> np.ndarray:
        """Write See3D's input layout, run its inference, read the predictions back."""
        import cv2

        H, W = warped.size
        with tempfile.TemporaryDirectory(prefix="see3d.") as tmp:
            root = Path(tmp)
            write_image(root / "reference_images" / "ref.png", reference)
            for n in range(warped.frames):
                write_image(root / "warp_images" / f"warp_{n:02d}.png", warped.rgb[n])
                write_image(root / "warp_images" / f"mask_{n:02d}.png", warped.mask[n].astype(np.uint8) * 255)
            cmd = [self.python, "inference.py", "--base_model_path", str(self.weights) + "/",
                   "--source_imgs_dir", str(root / "reference_images") + "/",
                   "--warp_root_dir", str(root / "warp_images") + "/", "--output_dir", str(root / "out") + "/"]
            if self.single_view:
                cmd.append("--single_view")
            if self.super_resolution:
                cmd.append("--super_resolution")
            env = dict(os.environ)
            if self.device.startswith("cuda:"):
                env["CUDA_VISIBLE_DEVICES"] = self.device.split(":", 1)[1]
            try:
                run = subprocess.run(cmd, cwd=self.checkout, env=env, capture_output=True, text=True,
                                     timeout=self.timeout_s)
            except subprocess.TimeoutExpired as err:
                raise AugmentError(f"generator 'see3d': inference.py ran past {self.timeout_s:.0f} s") from err
            if run.returncode != 0:
                tail = (run.stderr or run.stdout).strip().splitlines()[-15:]
                raise AugmentError(f"generator 'see3d': `{' '.join(cmd)}` in {self.checkout} exited "
                                   f"{run.returncode}:\n" + "\n".join(tail))
            prefix = "SR_predict_" if self.super_resolution else "predict_"
            out = warped.rgb.copy()
            for n in range(warped.frames):
                path = root / "out" / f"{prefix}warp_{n:02d}.png.jpg"
                if not path.is_file():
                    found = sorted(p.name for p in (root / "out").glob("*"))[:8] if (root / "out").is_dir() else []
                    raise AugmentError(f"generator 'see3d': inference.py wrote no {path.name} (found {found})")
                img = read_image(path, "rgb")
                if img.shape[:2] != (H, W):
                    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
                out[n] = np.where(warped.mask[n][..., None], warped.rgb[n], img) if self.keep_known else img
        return out
