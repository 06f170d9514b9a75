"""``load_dataset(source, **options)``: one entry point for every dataset source.

Source forms:

- ``synthetic:room`` / ``synthetic:corridor`` / ``synthetic:open``, options in a query string, e.g.
  ``synthetic:room?frames=60&seed=0&width=320&height=240&depth=gt`` (``depth`` in gt | gfm | none;
  also ``rate``, ``drift``, ``batch_size`` and ``sim.gfm`` levels such as ``scale_sigma``).
- a 7-Scenes folder (``frame-000000.color.jpg`` + ``camera-intrinsics.txt``), options ``start``,
  ``stride``, ``frames``, ``depth`` (sensor | none), ``drift``, ``seed``, ``color_focal``,
  ``color_extrinsic`` (measured | none); e.g. ``/data/redkitchen?stride=2``.
- a TUM RGB-D folder (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``), the same options plus ``max_dt``.
- a posed-keyframe folder (``rgb/<n>.jpg``, optional ``depth/<n>.png``, ``poses.tum``, ``camera.json``: the
  robot-side format of the README), options ``start``, ``stride``, ``frames``, ``depth``, ``session``,
  ``depth_scale``.
- a ROS 1 bag (``run.bag``) or a ROS 2 bag folder (rosbag2: sqlite3 or MCAP), options ``image``, ``depth``,
  ``info``, ``pose`` (a topic or ``tf``), ``world_frame``, ``axes``, ``tolerance``, ``max_gap``, ``start``,
  ``stride``, ``frames``, ``session`` (``datasets/rosbag.py``).

Keyword options override query-string options. Values in the query string are parsed as int, then
float, else kept as strings. A bad source raises ``InvalidInputError`` saying what was expected.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl

from scarf_service.datasets.base import Dataset
from scarf_service.errors import InvalidInputError

_FOLDER_OPTIONS = {"start", "stride", "frames", "depth", "drift", "seed", "session"}
_TUM_OPTIONS = _FOLDER_OPTIONS | {"max_dt"}
_ROSBAG_TEXT = {"image", "depth", "info", "pose", "world_frame", "session"}  # kept as text even when numeric


def _parse_value(v: str) -> Any:
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return v


def parse_source(source: str) -> tuple[str, dict[str, Any]]:
    """``"kind?k=v&..."`` -> (``"kind"``, {k: parsed v})."""
    if not isinstance(source, str) or not source.strip():
        raise InvalidInputError(f"dataset source must be a non-empty string, got {source!r}")
    base, _, query = source.strip().partition("?")
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
        opts = {k: _parse_value(v) for k, v in pairs}
    except ValueError:
        raise InvalidInputError(f"dataset source {source!r}: malformed query string {query!r}") from None
    return base, opts


def _check_options(kind: str, opts: dict[str, Any], allowed: set[str]) -> None:
    bad = sorted(set(opts) - allowed)
    if bad:
        raise InvalidInputError(f"{kind} dataset: unknown option(s) {bad}; allowed: {sorted(allowed)}")


def load_dataset(source: str, **options: Any) -> Dataset:
    """Open a dataset (lazily: frames are read or rendered by ``frame(i)``). See the module docstring."""
    base, opts = parse_source(source)
    opts.update(options)
    if base.startswith("synthetic:"):
        from scarf_service.datasets.synthetic import LAYOUTS, SyntheticDataset

        layout = base.split(":", 1)[1]
        if layout not in LAYOUTS:
            raise InvalidInputError(f"unknown synthetic layout {layout!r} in {source!r}; expected one of "
                                    f"{['synthetic:' + x for x in LAYOUTS]}")
        try:
            return SyntheticDataset(layout, **opts)
        except TypeError as e:
            raise InvalidInputError(f"synthetic dataset {source!r}: bad option ({e})") from None
    path = Path(base).expanduser()
    if not path.exists():
        raise InvalidInputError(
            f"dataset source {source!r}: not 'synthetic:room|corridor|open' and no such folder or bag {str(path)!r}")
    from scarf_service.datasets.sevenscenes import SevenScenesDataset, is_7scenes_folder
    from scarf_service.datasets.tum import TUMDataset, is_tum_folder

    if is_7scenes_folder(path):
        _check_options("7-Scenes", opts, _FOLDER_OPTIONS | {"color_focal", "color_extrinsic"})
        return SevenScenesDataset(path, **opts)
    if is_tum_folder(path):
        _check_options("TUM", opts, _TUM_OPTIONS)
        return TUMDataset(path, **opts)
    from scarf_service.datasets.rosbag import ROSBAG_OPTIONS, RosBagDataset, is_rosbag

    if is_rosbag(path):
        _check_options("ROS bag", opts, ROSBAG_OPTIONS)
        bag_opts: dict[str, Any] = {k: (str(v) if k in _ROSBAG_TEXT else v) for k, v in opts.items()}
        return RosBagDataset(path, **bag_opts)
    from scarf_service.datasets.posed_folder import POSED_FOLDER_OPTIONS, PosedFolderDataset, is_posed_folder

    if is_posed_folder(path):
        _check_options("posed folder", opts, POSED_FOLDER_OPTIONS)
        return PosedFolderDataset(path, **opts)
    raise InvalidInputError(
        f"dataset folder {str(path)!r} is neither 7-Scenes (frame-000000.color.jpg + camera-intrinsics.txt), "
        "TUM RGB-D (rgb.txt, depth.txt, groundtruth.txt) nor a posed-keyframe folder (rgb/, poses.tum, "
        "camera.json)")
