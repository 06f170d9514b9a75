"""Learned matching: kornia DISK features + LightGlue, with weights from a local directory only.

Expected files in ``weights_dir``:

- ``disk.pth``: a state dict of ``kornia.feature.DISK()`` (128-d descriptors), or the original DISK
  checkpoint layout ``{"extractor": state_dict}`` (as in cvlab-epfl's ``depth-save.pth``);
- ``lightglue_disk.pth``: a state dict of ``kornia.feature.LightGlue(None, input_dim=128)``, or the cvg
  release ``disk_lightglue.pth`` (old ``self_attn.{i}`` / ``cross_attn.{i}`` key names are renamed).

Both modules are built with ``DISK()`` and ``LightGlue(features=None, ...)``, which construct random
weights and download nothing; then ``load_state_dict(strict)``. A missing directory, a missing or
unreadable file, or a state dict that does not fit raises ``BackendUnavailableError`` at construction.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from scarf_service.engine.matching.base import Features, Matches
from scarf_service.engine.matching.sift import check_rgb_image
from scarf_service.errors import BackendUnavailableError, InvalidInputError

DISK_FILE = "disk.pth"
LIGHTGLUE_FILE = "lightglue_disk.pth"
DISK_DIM = 128
#: LightGlue architecture for DISK features (kornia's "disk" preset)
LIGHTGLUE_DISK_CONF: dict[str, Any] = {
    "input_dim": DISK_DIM,
    "descriptor_dim": 256,
    "n_layers": 9,
    "num_heads": 4,
}


@dataclass
class SizedFeatures(Features):
    """Features plus the image size (w, h) in pixels, which LightGlue needs to normalise keypoints."""

    image_size: tuple[int, int] = (0, 0)


def build_disk() -> torch.nn.Module:
    """A randomly initialised kornia DISK (no download)."""
    from kornia.feature import DISK

    return DISK(desc_dim=DISK_DIM)


def build_lightglue(**conf: Any) -> torch.nn.Module:
    """A randomly initialised kornia LightGlue for DISK descriptors (``features=None``: no download)."""
    from kornia.feature import LightGlue

    return LightGlue(None, **{**LIGHTGLUE_DISK_CONF, **conf})


def _load_state(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise BackendUnavailableError(
            f"LightGlue backend: weight file {path} is missing (expected {DISK_FILE} "
            f"and {LIGHTGLUE_FILE} in {path.parent})"
        )
    try:
        sd = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # a corrupt or foreign file: a backend problem, not a crash
        raise BackendUnavailableError(f"LightGlue backend: cannot read {path}: {e}") from e
    if not isinstance(sd, dict):
        raise BackendUnavailableError(f"LightGlue backend: {path} does not hold a state dict")
    return sd


def _load_into(module: torch.nn.Module, sd: dict[str, torch.Tensor], path: Path) -> None:
    """Load every learned parameter (missing derived buffers, e.g. LightGlue's confidence thresholds, are
    recomputed at construction and may be absent); anything else that does not fit raises."""
    try:
        res = module.load_state_dict(sd, strict=False)
    except RuntimeError as e:  # shape mismatch
        raise BackendUnavailableError(f"LightGlue backend: {path} does not fit the model: {e}") from e
    params = dict(module.named_parameters())
    missing = [k for k in res.missing_keys if k in params]
    if missing or res.unexpected_keys:
        raise BackendUnavailableError(
            f"LightGlue backend: {path} does not fit the model: missing "
            f"{missing[:5]}, unexpected {list(res.unexpected_keys)[:5]}"
        )


def _rename_lightglue_keys(sd: dict[str, torch.Tensor], n_layers: int) -> dict[str, torch.Tensor]:
    """cvg/LightGlue checkpoints name the attention blocks ``self_attn.{i}``; kornia nests them in
    ``transformers.{i}``."""
    out = {}
    for k, v in sd.items():
        for i in range(n_layers):
            k = k.replace(f"self_attn.{i}.", f"transformers.{i}.self_attn.")
            k = k.replace(f"cross_attn.{i}.", f"transformers.{i}.cross_attn.")
        out[k] = v
    return out


class LightGlueMatcher:
    """DISK keypoints (up to ``max_keypoints`` per image) matched by LightGlue.

    weights_dir: directory with ``disk.pth`` and ``lightglue_disk.pth`` (see the module docstring);
    device: torch device string; filter_threshold: LightGlue's match-score threshold.
    """

    name = "lightglue"

    def __init__(
        self,
        weights_dir: str | Path,
        device: str = "cpu",
        max_keypoints: int = 2048,
        filter_threshold: float = 0.1,
    ) -> None:
        wd = Path(weights_dir).expanduser()
        if not wd.is_dir():
            raise BackendUnavailableError(
                f"LightGlue backend: weights directory {wd} does not exist "
                f"(expected {DISK_FILE} and {LIGHTGLUE_FILE} in it)"
            )
        if max_keypoints < 1:
            raise InvalidInputError(f"max_keypoints must be >= 1, got {max_keypoints}")
        try:
            self.device = torch.device(device)
        except RuntimeError as e:
            raise BackendUnavailableError(f"LightGlue backend: bad device {device!r}: {e}") from e
        disk_sd = _load_state(wd / DISK_FILE)
        lg_sd = _load_state(wd / LIGHTGLUE_FILE)
        if "extractor" in disk_sd and isinstance(disk_sd["extractor"], dict):
            disk_sd = disk_sd["extractor"]
        self.disk = build_disk()
        _load_into(self.disk, disk_sd, wd / DISK_FILE)
        self.lightglue = build_lightglue(filter_threshold=float(filter_threshold))
        lg_sd = _rename_lightglue_keys(lg_sd, LIGHTGLUE_DISK_CONF["n_layers"])
        _load_into(self.lightglue, lg_sd, wd / LIGHTGLUE_FILE)
        self.disk = self.disk.to(self.device).eval()
        self.lightglue = self.lightglue.to(self.device).eval()
        self.max_keypoints = int(max_keypoints)
        self.weights_dir = wd

    @property
    def signature(self) -> str:
        """What changes the DISK features: the weights file (path, size, mtime) and the keypoint count."""
        st = (self.weights_dir / DISK_FILE).stat()
        return f"disk|{self.weights_dir.resolve()}|{st.st_size}|{int(st.st_mtime)}|n{self.max_keypoints}"

    @torch.inference_mode()
    def extract(self, image: np.ndarray) -> SizedFeatures:
        """image (H, W, 3) uint8 RGB -> keypoints (M, 2) float32 pixels (x, y), descriptors (M, 128) float32
        (unit L2), image_size (W, H)."""
        image = check_rgb_image(image)
        h, w = image.shape[:2]
        x = torch.from_numpy(image).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        f = self.disk(x, n=self.max_keypoints, pad_if_not_divisible=True)[0]
        kp = f.keypoints.float().cpu().numpy().reshape(-1, 2).astype(np.float32)
        desc = f.descriptors.float().cpu().numpy().reshape(-1, DISK_DIM).astype(np.float32)
        return SizedFeatures(kp, desc, (w, h))

    @staticmethod
    def _size(f: Features) -> tuple[int, int]:
        size = getattr(f, "image_size", (0, 0))
        if size[0] > 0 and size[1] > 0:
            return int(size[0]), int(size[1])
        # plain Features: the keypoints' bounding box is the best guess of the image extent
        mx = f.keypoints.max(axis=0) if len(f) else np.ones(2)
        return int(np.ceil(mx[0])) + 1, int(np.ceil(mx[1])) + 1

    @torch.inference_mode()
    def match(self, fa: Features, fb: Features) -> Matches:
        """LightGlue matches between two DISK feature sets; score (M,) float32 in [0, 1]."""
        for nm, f in (("fa", fa), ("fb", fb)):
            if len(f) and (f.descriptors.ndim != 2 or f.descriptors.shape[1] != DISK_DIM):
                raise InvalidInputError(
                    f"{nm}.descriptors must be (M, {DISK_DIM}), got {f.descriptors.shape}"
                )
        if len(fa) == 0 or len(fb) == 0:
            return Matches.empty()

        def side(f: Features) -> dict[str, torch.Tensor]:
            w, h = self._size(f)
            return {
                "keypoints": torch.from_numpy(np.ascontiguousarray(f.keypoints, np.float32))[None].to(
                    self.device
                ),
                "descriptors": torch.from_numpy(np.ascontiguousarray(f.descriptors, np.float32))[None].to(
                    self.device
                ),
                "image_size": torch.tensor([[w, h]], dtype=torch.float32, device=self.device),
            }

        out = self.lightglue({"image0": side(fa), "image1": side(fb)})
        idx = out["matches"][0].cpu().numpy().reshape(-1, 2).astype(np.int64)
        if len(idx) == 0:
            return Matches.empty()
        score = out["scores"][0].float().cpu().numpy().reshape(-1).astype(np.float32)
        return Matches(
            fa.keypoints[idx[:, 0]].astype(np.float32), fb.keypoints[idx[:, 1]].astype(np.float32), score
        )
