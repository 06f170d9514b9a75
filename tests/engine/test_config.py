"""MapConfig: the frame-scale anchor is one choice; maps stored with the old two fields still load."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from scarf_service.engine.config import MapConfig
from scarf_service.engine.frame_scale import FrameScaleOptions


@pytest.mark.parametrize(("old", "new"), [
    ({}, "mean"),
    ({"frame_scale_anchor": True}, "mean"),
    ({"frame_scale_anchor": True, "frame_scale_anchor_mode": "middle"}, "middle"),
    ({"frame_scale_anchor_mode": "middle"}, "middle"),
    ({"frame_scale_anchor": False}, "none"),
    ({"frame_scale_anchor": False, "frame_scale_anchor_mode": "middle"}, "none"),
    ({"frame_scale_anchor": "middle"}, "middle"),
    ({"frame_scale_anchor": "none", "frame_scale_anchor_mode": "none"}, "none"),
])
def test_old_anchor_fields_map_to_the_one_choice(old: dict, new: str) -> None:
    cfg = MapConfig(**old)
    assert cfg.frame_scale_anchor == new
    assert "frame_scale_anchor_mode" not in cfg.model_dump()
    assert MapConfig.model_validate(cfg.model_dump()) == cfg  # a stored config loads back as it was


def test_conflicting_or_unknown_anchor_is_refused() -> None:
    with pytest.raises(ValidationError, match="disagree"):
        MapConfig(frame_scale_anchor="middle", frame_scale_anchor_mode="mean")
    with pytest.raises(ValidationError):
        MapConfig(frame_scale_anchor="first")


def test_frame_scale_options_follow_the_anchor_choice() -> None:
    assert FrameScaleOptions.for_map(MapConfig(), 6).anchor == "mean"
    assert FrameScaleOptions.for_map(MapConfig(frame_scale_anchor="middle"), 6).anchor == 3
    opts = FrameScaleOptions.for_map(MapConfig(frame_scale_anchor="none", huber_k=0.2), 5)
    assert opts.anchor is None and opts.huber_k == 0.2
