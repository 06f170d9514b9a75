"""The ``da3`` depth backend: Depth Anything 3 (model classes of the ``depth_anything_3`` package).

Our own adapter around the network (the package's high-level ``api`` module is not used: it imports
torchvision, huggingface_hub and more). What it does, per batch of N views:

1. images (N, h, w, 3) uint8 -> the processing grid (long side ``processing_resolution``, sides
   multiples of 14; no resize when the images already are on such a grid), ImageNet normalization,
   layout (1, N, 3, H, W); intrinsics rescaled per axis.
2. With poses (``use_pose_input``): world-to-camera extrinsics ``inv(T_world_cam)`` made relative to
   view 0 and divided by the median camera distance from view 0 (clamped to >= 0.1), as the network
   was trained; plus the intrinsics. Without poses: images only.
3. Scale: the network's camera estimates are aligned to the SLAM camera centres by Umeyama Sim(3)
   (``geometry.align.umeyama``) and depth is multiplied by the fitted scale, so it comes out in the
   units of the SLAM poses. Degenerate geometry (< 3 views, collinear or static cameras) -> pose-free
   inference and the scale that is still determined (ratio of the centres' spreads for 2 views or a
   line; 1 for static cameras), with the reason in ``DepthPrediction.diagnostics``.

Weights come from a local directory (``config.json`` naming the model + ``model.safetensors``), never
from the internet. Random weights only with ``allow_random_weights`` (tests, benchmarks).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from scarf_service.engine.depth.base import DepthPrediction
from scarf_service.engine.resize import processing_size, resize_image, resize_intrinsics
from scarf_service.errors import (
    BackendUnavailableError,
    ConfigError,
    GeometryError,
    InvalidInputError,
)
from scarf_service.geometry.align import umeyama

#: Variants this adapter accepts (names of the package's model configurations).
DA3_VARIANTS: tuple[str, ...] = ("da3-small", "da3-base", "da3-large", "da3-giant", "da3nested-giant-large")
#: Environment variable / setting that names the weights directory (read by the service settings).
WEIGHTS_ENV = "SCARF_DA3_WEIGHTS"
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
PATCH = 14
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: Median camera distance floor used when normalizing the input poses (pose units).
MIN_POSE_NORM = 0.1
#: Camera centres closer than this (relative to their distance from view 0, floor 1e-3 pose units)
#: count as static; a second singular value below COLLINEAR_RATIO of the first counts as a line.
STATIC_TOL = 1e-3
COLLINEAR_RATIO = 1e-3

_CACHE: dict[tuple[str, str | None, str], torch.nn.Module] = {}
_CACHE_LOCK = threading.Lock()


def resolve_device(device: str) -> torch.device:
    """``auto`` -> cuda when available else cpu; ``cpu``/``cuda``/``cuda:K`` as given."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cpu" or device.startswith("cuda"):
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise BackendUnavailableError(f"device {device!r} requested but CUDA is not available")
        return torch.device(device)
    raise ConfigError(f"device must be auto, cpu or cuda, got {device!r}")


def build_da3_network(variant: str) -> torch.nn.Module:
    """The DA3 network of ``variant`` with random weights (eval mode, CPU)."""
    if variant not in DA3_VARIANTS:
        raise ConfigError(f"unknown DA3 variant {variant!r}; expected one of {list(DA3_VARIANTS)}")
    try:
        from depth_anything_3.cfg import create_object, load_config
        from depth_anything_3.registry import MODEL_REGISTRY
    except ImportError as e:  # pragma: no cover - depends on the install
        raise BackendUnavailableError(f"the depth_anything_3 package is not importable: {e}") from e
    return create_object(load_config(MODEL_REGISTRY[variant])).eval()


def save_da3_weights(net: torch.nn.Module, weights_dir: str | Path, variant: str) -> Path:
    """Write ``net``'s weights as ``weights_dir/model.safetensors`` + ``config.json`` naming ``variant``."""
    from safetensors.torch import save_file

    d = Path(weights_dir)
    d.mkdir(parents=True, exist_ok=True)
    # clone: some head layers share parameters, which safetensors refuses to store twice as views
    state = {k: v.detach().cpu().clone().contiguous() for k, v in net.state_dict().items()}
    save_file(state, str(d / WEIGHTS_FILE))
    (d / CONFIG_FILE).write_text(json.dumps({"model_name": variant}))
    return d


def _read_weights_variant(d: Path) -> str | None:
    cfg = d / CONFIG_FILE
    if not cfg.is_file():
        return None
    try:
        data = json.loads(cfg.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{cfg} is not valid JSON: {e}") from e
    name = data.get("model_name") or data.get("variant") or data.get("model")
    return str(name) if name else None


def load_da3_weights(net: torch.nn.Module, weights_dir: str | Path, variant: str) -> None:
    """Load ``weights_dir/model.safetensors`` into ``net`` (strict). Keys saved from the package's
    wrapper (prefix ``model.``) are accepted. Raises ``BackendUnavailableError`` when files are missing,
    ``ConfigError`` when ``config.json`` names another variant or the keys do not fit."""
    from safetensors.torch import load_file

    d = Path(weights_dir)
    f = d / WEIGHTS_FILE
    if not f.is_file():
        raise BackendUnavailableError(f"DA3 weights not found: {f} does not exist ({WEIGHTS_ENV}={d})")
    named = _read_weights_variant(d)
    if named is not None and named != variant:
        raise ConfigError(f"DA3 weights in {d} are for {named!r}, but variant {variant!r} was requested")
    state = load_file(str(f))
    if state and all(k.startswith("model.") for k in state):
        state = {k[len("model."):]: v for k, v in state.items()}
    # parameters shared between modules may be stored once (safetensors' save_model drops aliases)
    by_ptr: dict[int, set[str]] = {}
    for k, v in net.state_dict().items():
        by_ptr.setdefault(v.data_ptr(), set()).add(k)
    aliased = {k for names in by_ptr.values() if len(names) > 1 and names & state.keys() for k in names}
    try:
        missing, unexpected = net.load_state_dict(state, strict=False)
    except RuntimeError as e:
        raise ConfigError(f"DA3 weights in {d} do not fit variant {variant!r}: {e}") from e
    missing = [k for k in missing if k not in aliased]
    if missing or unexpected:
        raise ConfigError(
            f"DA3 weights in {d} do not fit variant {variant!r}: {len(missing)} missing keys "
            f"(e.g. {missing[:3]}), {len(unexpected)} unexpected keys (e.g. {list(unexpected)[:3]})"
        )


def get_da3_network(
    variant: str, weights_dir: str | Path | None, device: str = "auto", *, allow_random_weights: bool = False
) -> torch.nn.Module:
    """The process-wide DA3 network for (variant, weights, device), built and loaded once (thread-safe).

    ``weights_dir`` None requires ``allow_random_weights`` (tests/benchmarks only), else
    ``BackendUnavailableError`` naming ``SCARF_DA3_WEIGHTS``.
    """
    if variant not in DA3_VARIANTS:
        raise ConfigError(f"unknown DA3 variant {variant!r}; expected one of {list(DA3_VARIANTS)}")
    if weights_dir is None and not allow_random_weights:
        raise BackendUnavailableError(
            f"no Depth Anything 3 weights configured: set {WEIGHTS_ENV} to a local directory holding "
            f"{CONFIG_FILE} and {WEIGHTS_FILE} for {variant!r} (weights are never downloaded), or use "
            "depth_source 'mvs' or 'uploaded'"
        )
    dev = resolve_device(device)
    key = (variant, None if weights_dir is None else str(Path(weights_dir).resolve()), str(dev))
    with _CACHE_LOCK:
        net = _CACHE.get(key)
        if net is None:
            net = build_da3_network(variant)
            if weights_dir is not None:
                load_da3_weights(net, weights_dir, variant)
            net = net.to(dev).eval()
            _CACHE[key] = net
    return net


def clear_da3_cache() -> None:
    """Forget every cached network (frees their memory)."""
    with _CACHE_LOCK:
        _CACHE.clear()


# ----------------------------------------------------------------------------------------------
# pose handling


def camera_geometry(centres: np.ndarray) -> str:
    """Classify camera centres (N, 3) in pose units: ``static`` (all within ``STATIC_TOL`` of view 0),
    ``collinear`` (also any 2 distinct views) or ``general``."""
    c = np.asarray(centres, dtype=np.float64)
    if float(np.linalg.norm(c - c[0], axis=1).max()) <= STATIC_TOL:
        return "static"
    if len(c) < 3:
        return "collinear"
    sv = np.linalg.svd(c - c.mean(axis=0), compute_uv=False)
    return "collinear" if sv[1] <= COLLINEAR_RATIO * sv[0] else "general"


def fit_depth_scale(pred_centres: np.ndarray, slam_centres: np.ndarray) -> tuple[float, str]:
    """Scale s (pose units per network unit) with ``slam ≈ s R pred + t``, and the method used.

    Umeyama Sim(3) when the geometry allows it; otherwise the ratio of the RMS spreads of the two sets
    of centres (rotation-free, valid for 2 views or a line); ``(1.0, "none")`` when either set is static.
    """
    pred = np.asarray(pred_centres, dtype=np.float64)
    slam = np.asarray(slam_centres, dtype=np.float64)
    if len(pred) >= 3:
        try:
            return float(umeyama(pred, slam, with_scale=True).s), "umeyama"
        except GeometryError:
            pass
    sp = float(np.sqrt(np.mean(np.sum((pred - pred.mean(0)) ** 2, axis=1))))
    ss = float(np.sqrt(np.mean(np.sum((slam - slam.mean(0)) ** 2, axis=1))))
    if sp > 1e-9 and ss > STATIC_TOL * 0.5 and np.isfinite(sp) and np.isfinite(ss):
        return ss / sp, "spread_ratio"
    return 1.0, "none"


def normalize_extrinsics(T_world_cam: np.ndarray) -> tuple[np.ndarray, float]:
    """World-to-camera extrinsics (N, 4, 4) relative to view 0 with translations divided by the median
    camera distance from view 0 (clamped to >= ``MIN_POSE_NORM``), and that divisor."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    ext = np.linalg.inv(T)
    ext_rel = ext @ T[0]  # maps view-0 camera coordinates to each camera
    centres_rel = np.linalg.inv(ext_rel)[:, :3, 3]
    norm = max(float(np.median(np.linalg.norm(centres_rel, axis=1))), MIN_POSE_NORM)
    ext_rel[:, :3, 3] /= norm
    return ext_rel, norm


def _centres_from_w2c(ext: np.ndarray) -> np.ndarray:
    """Camera centres (N, 3) of world-to-camera extrinsics (N, 3|4, 4): C = -Rᵀ t."""
    R = ext[:, :3, :3]
    t = ext[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)


# ----------------------------------------------------------------------------------------------


def _check_inputs(images: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray | None) -> None:
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise InvalidInputError(f"images must be (N, h, w, 3) uint8, got {images.shape} {images.dtype}")
    n = images.shape[0]
    if n < 1:
        raise InvalidInputError("images must hold at least one view")
    if np.shape(K) != (n, 3, 3):
        raise InvalidInputError(f"K must be ({n}, 3, 3), got shape {np.shape(K)}")
    if T_world_cam is not None:
        if np.shape(T_world_cam) != (n, 4, 4):
            raise InvalidInputError(f"T_world_cam must be ({n}, 4, 4), got shape {np.shape(T_world_cam)}")
        if not np.isfinite(T_world_cam).all():
            raise GeometryError("T_world_cam contains non-finite values")


def _resize_maps(t: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of network maps (1, N, H, W) to (1, N, h, w)."""
    return torch.nn.functional.interpolate(t, size=hw, mode="bilinear", align_corners=False)


class DA3Depth:
    """Depth Anything 3 depth + confidence, in the units of the SLAM poses when poses are given.

    ``variant``: one of ``DA3_VARIANTS``; ``weights_dir``: local directory with ``config.json`` +
    ``model.safetensors`` (None -> needs ``allow_random_weights``); ``device``: auto|cpu|cuda (bf16 or
    fp16 autocast on CUDA only); ``processing_resolution``: long side of the network grid (multiple
    of 14); ``use_pose_input``: condition the network on the poses (else pose-free + our scale fit).
    The network is loaded once per process (``get_da3_network``), at construction.
    """

    name = "da3"

    def __init__(
        self,
        variant: str = "da3-small",
        weights_dir: str | Path | None = None,
        device: str = "auto",
        processing_resolution: int = 504,
        use_pose_input: bool = True,
        *,
        allow_random_weights: bool = False,
        ref_view_strategy: str = "saddle_balanced",
    ) -> None:
        if processing_resolution % PATCH or processing_resolution < PATCH:
            raise ConfigError(
                f"processing_resolution must be a positive multiple of 14, got {processing_resolution}"
            )
        self.variant = variant
        self.weights_dir = None if weights_dir is None else Path(weights_dir)
        self.device = resolve_device(device)
        self.processing_resolution = int(processing_resolution)
        self.use_pose_input = bool(use_pose_input)
        self.ref_view_strategy = ref_view_strategy
        self.random_weights = weights_dir is None
        self.net = get_da3_network(
            variant, weights_dir, str(self.device), allow_random_weights=allow_random_weights
        )

    # -- input preparation -------------------------------------------------------------------

    def network_size(self, width: int, height: int) -> tuple[int, int]:
        """Network grid (w, h) for images of ``width`` x ``height``: unchanged when both sides are
        multiples of 14 and the long side is at most ``processing_resolution``."""
        if width % PATCH == 0 and height % PATCH == 0 and max(width, height) <= self.processing_resolution:
            return width, height
        return processing_size(width, height, self.processing_resolution, PATCH, allow_upsample=True)

    def prepare_inputs(
        self, images: np.ndarray, K: np.ndarray
    ) -> tuple[torch.Tensor, np.ndarray, tuple[int, int]]:
        """Network image tensor (1, N, 3, H, W) float32 (ImageNet-normalized, on the device), intrinsics
        (N, 3, 3) of the network grid and that grid's size (W, H)."""
        h, w = images.shape[1:3]
        size = self.network_size(w, h)
        if size != (w, h):
            images = np.stack([resize_image(im, size) for im in images])
        K_net = resize_intrinsics(K, (w, h), size)
        x = torch.from_numpy(np.ascontiguousarray(images)).to(self.device)
        x = x.permute(0, 3, 1, 2).float().div_(255.0)
        mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)
        x = ((x - mean) / std)[None]
        return x, K_net, size

    def _forward(self, x: torch.Tensor, ext: np.ndarray | None, K_net: np.ndarray | None) -> dict[str, Any]:
        ext_t = None if ext is None else torch.from_numpy(ext).float().to(self.device)[None]
        K_t = None if K_net is None else torch.from_numpy(K_net).float().to(self.device)[None]
        cuda = self.device.type == "cuda"
        dtype = torch.bfloat16 if cuda and torch.cuda.is_bf16_supported() else torch.float16
        with torch.inference_mode(), torch.autocast(device_type=self.device.type, dtype=dtype, enabled=cuda):
            out = self.net(x, ext_t, K_t, export_feat_layers=[], ref_view_strategy=self.ref_view_strategy)
        return out

    # -- prediction --------------------------------------------------------------------------

    def predict(
        self,
        images: np.ndarray,
        K: np.ndarray,
        T_world_cam: np.ndarray | None,
        *,
        depth: np.ndarray | None = None,
        confidence: np.ndarray | None = None,
    ) -> DepthPrediction:
        """Depth (N, h, w) float32 (pose units when ``T_world_cam`` is given, else the network's units),
        confidence (N, h, w) float32 (> 0), sky (N, h, w) bool when the variant predicts it."""
        images = np.asarray(images)
        _check_inputs(images, K, T_world_cam)
        n, h, w = images.shape[:3]
        diag: dict[str, Any] = {"backend": self.name, "variant": self.variant, "device": str(self.device),
                                "random_weights": self.random_weights}
        t0 = time.perf_counter()
        x, K_net, size = self.prepare_inputs(images, np.asarray(K, dtype=np.float64))
        diag["network_size"] = list(size)

        geometry = None
        slam_centres = None
        if T_world_cam is not None:
            T = np.asarray(T_world_cam, dtype=np.float64)
            slam_centres = T[:, :3, 3]
            geometry = camera_geometry(slam_centres)
            diag["camera_geometry"] = geometry
        pose_cond = self.use_pose_input and T_world_cam is not None and geometry == "general"
        if self.use_pose_input and T_world_cam is not None and not pose_cond:
            diag["fallback"] = (
                f"pose-conditioned inference needs >= 3 non-collinear camera centres; cameras are {geometry} "
                f"({n} views): used pose-free inference and a "
                f"{'spread-ratio' if geometry == 'collinear' else 'no'} scale fit"
            )
        ext_norm, norm = (None, 1.0)
        if pose_cond:
            ext_norm, norm = normalize_extrinsics(T)
            diag["pose_normalization"] = norm
        out = self._forward(x, ext_norm, K_net if pose_cond else None)
        diag["mode"] = "pose_conditioned" if pose_cond else "pose_free"

        d = out["depth"].float()
        c = out["depth_conf"].float() if "depth_conf" in out else torch.ones_like(d)
        sky_t = out["sky"].float() if "sky" in out else None
        if d.shape[-2:] != (h, w):
            d, c = _resize_maps(d, (h, w)), _resize_maps(c, (h, w))
            sky_t = None if sky_t is None else _resize_maps(sky_t, (h, w))
        depth_np = d[0].cpu().numpy().astype(np.float32)
        conf_np = c[0].cpu().numpy().astype(np.float32)
        sky = None if sky_t is None else (sky_t[0].cpu().numpy() >= 0.5)

        scale, method = 1.0, "none"
        if slam_centres is not None and "extrinsics" in out:
            pred_ext = out["extrinsics"][0].float().cpu().numpy().astype(np.float64)
            scale, method = fit_depth_scale(_centres_from_w2c(pred_ext), slam_centres)
            if not (np.isfinite(scale) and scale > 0):
                scale, method = 1.0, "none"
            if method == "none" and pose_cond:
                scale, method = norm, "pose_normalization"  # the network saw poses divided by ``norm``
        diag["scale"] = float(scale)
        diag["scale_method"] = method
        depth_np *= np.float32(scale)

        valid = np.isfinite(depth_np) & (depth_np > 0) & np.isfinite(conf_np)
        depth_np = np.where(valid, depth_np, np.float32(0.0))
        conf_np = np.where(valid, np.maximum(conf_np, np.float32(0.0)), np.float32(0.0))
        diag["seconds"] = time.perf_counter() - t0
        return DepthPrediction(
            depth=np.ascontiguousarray(depth_np, dtype=np.float32),
            confidence=np.ascontiguousarray(conf_np, dtype=np.float32),
            K=np.array(K, dtype=np.float64),
            sky=sky,
            diagnostics=diag,
        )
