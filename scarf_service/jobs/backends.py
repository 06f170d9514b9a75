"""Per-process backends for the workers: depth models and matchers built once and reused."""

from __future__ import annotations

import threading

from scarf_service.config import Settings
from scarf_service.engine.depth.base import DepthModel
from scarf_service.engine.depth.registry import create_depth_model, resolve_depth_source
from scarf_service.engine.matching.base import Matcher
from scarf_service.engine.matching.registry import create_matcher
from scarf_service.geometry.rectify import Rectifier

_lock = threading.Lock()
_rectifier: Rectifier | None = None


def rectifier() -> Rectifier:
    """The process-wide rectifier (its remap cache is shared by all jobs)."""
    global _rectifier
    with _lock:
        if _rectifier is None:
            _rectifier = Rectifier()
        return _rectifier


def depth_model_for(settings: Settings, requested: str, has_uploaded_depth: bool, processing_resolution: int,
                    use_pose_input: bool) -> tuple[str, DepthModel]:
    """Resolve ``auto`` and build (or reuse) the depth backend. Returns (source name, model)."""
    source = resolve_depth_source(requested, has_uploaded_depth, settings.da3_weights is not None)
    model = create_depth_model(
        source, da3_variant=settings.da3_variant, da3_weights=settings.da3_weights, device=settings.device,
        processing_resolution=processing_resolution, use_pose_input=use_pose_input,
    )
    return source, model


def matcher_for(settings: Settings, name: str) -> Matcher:
    return create_matcher(name, lightglue_weights=settings.lightglue_weights,
                          device="cpu" if settings.device == "auto" else settings.device)


def weights_problems(settings: Settings) -> dict[str, str]:
    """Configured model weights that cannot be used: {setting: "error: why"} (empty when every configured
    directory holds its files; an unset one is not a problem: that backend is just unavailable)."""
    if settings.da3_weights is None and settings.lightglue_weights is None:
        return {}  # (the imports below load torch and kornia: seconds, not for every readiness probe)
    from scarf_service.engine.depth.da3 import CONFIG_FILE, WEIGHTS_FILE
    from scarf_service.engine.matching.lightglue import DISK_FILE, LIGHTGLUE_FILE

    out: dict[str, str] = {}
    for name, path, files in (("da3_weights", settings.da3_weights, (CONFIG_FILE, WEIGHTS_FILE)),
                              ("lightglue_weights", settings.lightglue_weights, (DISK_FILE, LIGHTGLUE_FILE))):
        if path is None:
            continue
        missing = [f for f in files if not (path / f).is_file()]
        if missing:
            out[name] = f"error: SCARF_{name.upper()}={path} lacks {', '.join(missing)}"
    return out
