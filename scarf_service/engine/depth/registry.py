"""Choosing and building depth backends: ``uploaded``, ``da3``, ``mvs`` and the ``auto`` policy."""

from __future__ import annotations

from pathlib import Path

from scarf_service.engine.depth.base import DepthModel
from scarf_service.errors import BackendUnavailableError, ConfigError, InvalidInputError

DEPTH_SOURCES: tuple[str, ...] = ("auto", "uploaded", "da3", "mvs")


def resolve_depth_source(requested: str, has_uploaded_depth: bool, da3_weights_configured: bool) -> str:
    """The concrete backend for a request.

    ``auto``: ``uploaded`` when the keyframes carry depth, else ``da3`` when weights are configured,
    else ``mvs``. An explicit ``uploaded`` without depth raises ``InvalidInputError``; an explicit
    ``da3`` without weights raises ``BackendUnavailableError``; ``mvs`` is always available.
    """
    if requested not in DEPTH_SOURCES:
        raise ConfigError(f"unknown depth source {requested!r}; expected one of {list(DEPTH_SOURCES)}")
    if requested == "auto":
        if has_uploaded_depth:
            return "uploaded"
        return "da3" if da3_weights_configured else "mvs"
    if requested == "uploaded" and not has_uploaded_depth:
        raise InvalidInputError("depth source 'uploaded' requested but the keyframes carry no depth")
    if requested == "da3" and not da3_weights_configured:
        raise BackendUnavailableError(
            "depth source 'da3' requested but no Depth Anything 3 weights are configured "
            "(set SCARF_DA3_WEIGHTS to a local weights directory)"
        )
    return requested


def create_depth_model(
    name: str,
    *,
    da3_variant: str = "da3-small",
    da3_weights: str | Path | None = None,
    device: str = "auto",
    processing_resolution: int = 504,
    use_pose_input: bool = True,
    allow_random_weights: bool = False,
) -> DepthModel:
    """A depth backend by concrete name (``uploaded``, ``da3``, ``mvs``; resolve ``auto`` first with
    ``resolve_depth_source``). DA3 networks are cached per process, so this is cheap to call per batch.
    ``device`` auto|cpu|cuda applies to da3 and mvs."""
    if name == "uploaded":
        from scarf_service.engine.depth.uploaded import UploadedDepth

        return UploadedDepth()
    if name == "mvs":
        from scarf_service.engine.depth.mvs import MVSDepth

        return MVSDepth(device=device)
    if name == "da3":
        from scarf_service.engine.depth.da3 import DA3Depth

        return DA3Depth(
            da3_variant,
            weights_dir=da3_weights,
            device=device,
            processing_resolution=processing_resolution,
            use_pose_input=use_pose_input,
            allow_random_weights=allow_random_weights,
        )
    if name == "auto":
        raise ConfigError("resolve 'auto' with resolve_depth_source() before create_depth_model()")
    raise ConfigError(f"unknown depth backend {name!r}; expected uploaded, da3 or mvs")
