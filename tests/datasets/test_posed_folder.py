"""The README's robot-side folder (rgb/, depth/, poses.tum, camera.json) as a dataset source."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scarf_service.datasets.loader import load_dataset
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.se3 import pose_to_quat_t
from scarf_service.io.images import decode_image, encode_depth_png, encode_jpeg

SOURCE = "synthetic:room?frames=6&seed=1&width=160&height=120"


def write_posed_folder(out: Path, source: str = SOURCE, n: int = 6, depth: bool = True) -> None:
    """What the README's snippet writes (plus camera.json): rgb/<n>.jpg, depth/<n>.png (mm), poses.tum."""
    ds = load_dataset(source)
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(exist_ok=True)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(n):
        f = ds.frame(i)
        q, t = pose_to_quat_t(f.T_world_cam)
        (out / f"rgb/{i}.jpg").write_bytes(encode_jpeg(f.image))
        if depth:
            assert f.depth is not None
            (out / f"depth/{i}.png").write_bytes(encode_depth_png(f.depth))
        lines.append(f"{f.timestamp:.6f} " + " ".join(f"{v:.9f}" for v in (*t, *q)))
    (out / "poses.tum").write_text("\n".join(lines) + "\n")
    (out / "camera.json").write_text(json.dumps(ds.frame(0).camera.to_dict()))


def test_posed_folder_reads_back_what_was_written(tmp_path: Path) -> None:
    write_posed_folder(tmp_path / "seq")
    ref = load_dataset(SOURCE)
    ds = load_dataset(str(tmp_path / "seq"))
    assert len(ds) == 6 and ds.name == "folder:seq"
    for i in range(6):
        f, r = ds.frame(i), ref.frame(i)
        assert f.keyframe_id == f"kf-{i:06d}"
        assert f.timestamp == pytest.approx(r.timestamp, abs=1e-6)
        assert np.allclose(f.T_world_cam, r.T_world_cam, atol=1e-6)
        assert np.array_equal(f.image, decode_image(encode_jpeg(r.image)))  # the JPEG as written
        assert f.depth is not None and r.depth is not None
        assert np.allclose(f.depth, r.depth, atol=6e-4)  # millimetres
        assert f.camera.to_dict() == r.camera.to_dict()
    sub = load_dataset(f"{tmp_path / 'seq'}?start=1&stride=2&depth=none")
    assert [sub.frame(i).keyframe_id for i in range(len(sub))] == ["kf-000001", "kf-000003", "kf-000005"]
    assert sub.frame(0).depth is None


def test_posed_folder_without_depth_or_camera(tmp_path: Path) -> None:
    write_posed_folder(tmp_path / "seq", depth=False)
    assert load_dataset(str(tmp_path / "seq")).frame(0).depth is None
    (tmp_path / "seq" / "camera.json").unlink()
    with pytest.raises(InvalidInputError, match=r"camera\.json is missing"):
        load_dataset(str(tmp_path / "seq"))


def test_posed_folder_with_a_missing_image_names_it(tmp_path: Path) -> None:
    write_posed_folder(tmp_path / "seq")
    (tmp_path / "seq" / "rgb" / "3.jpg").unlink()
    with pytest.raises(InvalidInputError, match=r"no rgb/3\.jpg"):
        load_dataset(str(tmp_path / "seq"))
    with pytest.raises(InvalidInputError, match="unknown option"):
        load_dataset(f"{tmp_path / 'seq'}?max_dt=1")
