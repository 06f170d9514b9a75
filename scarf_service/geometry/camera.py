"""Camera descriptions: ``pinhole``, ``opencv`` (radial-tangential) and ``fisheye`` (Kannala-Brandt).

The projection functions for the distorted models live in ``geometry.distortion``; rectification to a
pinhole image in ``geometry.rectify``. Pixels follow OpenCV (centre of the top-left pixel at (0, 0)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from scarf_service.errors import CameraModelError, GeometryError

CameraModelName = Literal["pinhole", "opencv", "fisheye"]
CAMERA_MODELS: tuple[str, ...] = ("pinhole", "opencv", "fisheye")
_DISTORTION_LENGTHS: dict[str, tuple[int, ...]] = {"pinhole": (0,), "opencv": (0, 4, 5), "fisheye": (0, 4)}


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one camera. Focal lengths and principal point in pixels.

    ``distortion``: ``opencv`` -> (k1, k2, p1, p2[, k3]); ``fisheye`` -> (k1, k2, k3, k4); ``pinhole`` -> ().
    """

    model: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            try:
                ok = float(v).is_integer()
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise GeometryError(f"camera {name} must be a whole number of pixels, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("fx", "fy", "cx", "cy"):
            try:
                object.__setattr__(self, name, float(getattr(self, name)))
            except (TypeError, ValueError) as exc:
                raise GeometryError(f"camera {name} must be a number, got {getattr(self, name)!r}") from exc
        object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))
        self.validate()

    def validate(self) -> None:
        """Raise ``CameraModelError``/``GeometryError`` naming the bad field."""
        if self.model not in CAMERA_MODELS:
            raise CameraModelError(
                f"unknown camera model {self.model!r}; expected one of {list(CAMERA_MODELS)}"
            )
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise GeometryError(f"camera width and height must be positive, got {self.width}x{self.height}")
        vals = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        for k, v in vals.items():
            if not math.isfinite(float(v)):
                raise GeometryError(f"camera {k} must be finite, got {v}")
        if self.fx <= 0 or self.fy <= 0:
            raise GeometryError(f"camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if len(self.distortion) not in _DISTORTION_LENGTHS[self.model]:
            raise CameraModelError(
                f"camera model {self.model!r} takes {_DISTORTION_LENGTHS[self.model]} distortion "
                f"coefficients, got {len(self.distortion)}"
            )
        if not all(math.isfinite(d) for d in self.distortion):
            raise GeometryError("camera distortion coefficients must be finite")

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix (3, 3) float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def is_pinhole(self) -> bool:
        """True when no rectification is needed: ``pinhole``, or ``opencv`` with all-zero coefficients.

        (A ``fisheye`` camera is never pinhole: with zero coefficients it is the equidistant model.)"""
        return self.model == "pinhole" or (self.model == "opencv" and not any(self.distortion))

    @classmethod
    def pinhole(cls, K: np.ndarray, width: int, height: int) -> Camera:
        """A pinhole camera from a (3, 3) intrinsic matrix."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise GeometryError(f"intrinsic matrix K must be (3, 3), got {K.shape}")
        return cls("pinhole", int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                   float(K[1, 2]))

    def to_dict(self) -> dict:
        return {"model": self.model, "width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "distortion": list(self.distortion)}

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        return cls(d["model"], int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                   float(d["cx"]), float(d["cy"]), tuple(d.get("distortion") or ()))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics ``(..., 3, 3)`` of an image resized by ``sx`` horizontally and ``sy`` vertically
    (pixel-centre convention: c' = (c + 0.5) * s - 0.5)."""
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[..., 0, 0] *= sx
    K2[..., 1, 1] *= sy
    K2[..., 0, 2] = (K2[..., 0, 2] + 0.5) * sx - 0.5
    K2[..., 1, 2] = (K2[..., 1, 2] + 0.5) * sy - 0.5
    return K2
