"""7-Scenes loader on the shared redkitchen subset; TUM RGB-D loader on a folder written here."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from scarf_service.datasets.loader import load_dataset
from scarf_service.datasets.sevenscenes import SevenScenesDataset, register_depth, sevenscenes_T_depth_color
from scarf_service.datasets.synthetic import SyntheticDataset
from scarf_service.datasets.tum import TUMDataset, associate_nearest, tum_camera
from scarf_service.errors import InvalidInputError
from scarf_service.io.trajectory import write_tum

REDKITCHEN = Path("/work/shared/data/7scenes-redkitchen")
needs_data = pytest.mark.skipif(not (REDKITCHEN / "camera-intrinsics.txt").is_file(),
                                reason="7-Scenes redkitchen data not present")


@pytest.mark.data
@needs_data
def test_7scenes_redkitchen() -> None:
    ds = load_dataset(str(REDKITCHEN))
    assert isinstance(ds, SevenScenesDataset)
    assert len(ds) == 334
    assert not hasattr(ds, "_images")  # lazy: only paths and poses are held
    np.testing.assert_allclose(ds.timestamps[:3], [0.0, 0.1, 0.2])  # frames 0, 3, 6 at 30 Hz
    f = ds.frame(1)
    assert f.keyframe_id == "frame-000003"
    assert f.image.shape == (480, 640, 3) and f.image.dtype == np.uint8
    # the colour camera's focal length; the shipped K (585) is the depth camera's, whose depth is registered
    assert (f.camera.fx, f.camera.fy, f.camera.cx, f.camera.cy) == (525.0, 525.0, 320.0, 240.0)
    assert ds.depth_camera.fx == 585.0
    raw_depth = cv2.imread(str(REDKITCHEN / "frame-000003.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    raw_m = np.where(raw_depth == 65535, 0, raw_depth) / 1000.0
    # the pose is the colour camera's: the shipped (depth camera) pose times the measured T_depth_color
    raw = np.loadtxt(REDKITCHEN / "frame-000003.pose.txt")
    T_dc = sevenscenes_T_depth_color()
    np.testing.assert_allclose(f.T_world_cam, raw @ T_dc, atol=1e-12)
    np.testing.assert_allclose(ds.poses_depth_camera[1], raw)
    assert np.linalg.norm(f.T_world_cam[:3, 3] - raw[:3, 3]) == pytest.approx(0.025, abs=1e-5)
    np.testing.assert_allclose(f.T_world_cam @ np.linalg.inv(f.T_world_cam_gt), np.eye(4), atol=1e-12)
    # the registered depth is the depth camera's surface seen from the colour camera: same coverage and scale
    assert f.depth is not None and f.depth.dtype == np.float32
    v = f.depth[f.depth > 0]
    assert 0.3 < np.median(v) < 4.5 and v.max() < 10.0  # metres, 65535 removed
    # "none": the colour camera at the depth camera's centre and orientation (the shipped poses, resampled depth)
    old = load_dataset(f"{REDKITCHEN}?frames=2&color_extrinsic=none").frame(1)
    assert old.depth is not None
    assert abs((f.depth > 0).mean() - (old.depth > 0).mean()) < 0.03  # the colour view's share the depth sees
    assert np.median(v) == pytest.approx(np.median(raw_m[raw_m > 0]), rel=0.02)
    np.testing.assert_allclose(old.T_world_cam, raw)
    assert old.depth[240, 320] == pytest.approx(raw_m[240, 320])  # the centre ray is shared
    u = 320 + 100  # 100 px right of the centre in colour = 100 * 585 / 525 px in the depth image
    assert old.depth[240, u] == pytest.approx(raw_m[240, round(320 + 100 * 585 / 525)])
    same = load_dataset(f"{REDKITCHEN}?frames=2&color_focal=585&color_extrinsic=none").frame(1)
    np.testing.assert_array_equal(same.depth, raw_m)
    with pytest.raises(InvalidInputError, match="color_extrinsic"):
        load_dataset(f"{REDKITCHEN}?frames=2&color_extrinsic=factory")
    sub = load_dataset(f"{REDKITCHEN}?start=2&stride=5&frames=4&depth=none")
    assert len(sub) == 4
    np.testing.assert_allclose(sub.timestamps, np.array([6, 21, 36, 51]) / 30.0)
    assert sub.frame(0).depth is None
    assert sub.gt_surface() is None
    with pytest.raises(InvalidInputError):
        load_dataset(f"{REDKITCHEN}?bogus=1")


def _write_tum_folder(root: Path, n: int = 6) -> SyntheticDataset:
    src = SyntheticDataset("room", frames=n, width=64, height=48, seed=5)
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines = ["# color images"], ["# depth maps"]
    for i in range(n):
        f = src.frame(i)
        t = 1305031102.0 + f.timestamp
        cv2.imwrite(str(root / f"rgb/{t:.6f}.png"), cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / f"depth/{t + 0.004:.6f}.png"), np.rint(f.depth_gt * 5000).astype(np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
    rgb_lines.append("1305031199.000000 rgb/orphan.png")  # no depth, no pose: dropped by association
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    # ground truth at 100 Hz-like offsets: 3 ms after every image
    write_tum(root / "groundtruth.txt", 1305031102.0 + src.timestamps + 0.003, src.poses_gt)
    return src


def test_tum_folder_round_trip(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg3_synthetic"
    src = _write_tum_folder(root)
    ds = load_dataset(str(root))
    assert isinstance(ds, TUMDataset)
    assert len(ds) == 6
    assert ds.camera.model == "pinhole" and ds.camera.fx == 535.4  # fr3 from the folder name
    f = ds.frame(2)
    g = src.frame(2)
    np.testing.assert_array_equal(f.image, g.image)
    np.testing.assert_allclose(f.depth, g.depth_gt, atol=0.5 / 5000 + 1e-7)  # 5000 units per metre
    np.testing.assert_allclose(f.T_world_cam, g.T_world_cam_gt, atol=1e-8)
    assert f.timestamp == pytest.approx(1305031102.2)
    assert len(load_dataset(f"{root}?stride=2")) == 3


def test_tum_intrinsics_and_association() -> None:
    assert tum_camera("rgbd_dataset_freiburg1_xyz").model == "opencv"
    assert tum_camera("rgbd_dataset_freiburg2_desk").fx == 520.9
    j = associate_nearest(np.array([0.0, 1.0, 2.0, 5.0]), np.array([0.01, 1.03, 1.995]), 0.02)
    np.testing.assert_array_equal(j, [0, -1, 2, -1])


def test_neither_format(tmp_path: Path) -> None:
    (tmp_path / "readme.txt").write_text("nothing here")
    with pytest.raises(InvalidInputError, match="neither 7-Scenes"):
        load_dataset(str(tmp_path))


def test_register_depth_matches_a_render_from_the_colour_camera() -> None:
    """Depth rendered from a depth camera (f = 585 at 640 x 480 scaled down), registered onto a colour camera
    2.5 cm to its right, rolled and tilted (f = 525), equals the depth rendered from the colour camera."""
    from scarf_service.datasets.analytic import default_room, look_at

    scene = default_room(1)
    w, h = 160, 120
    K_d = np.array([[585 / 4, 0, 80.0], [0, 585 / 4, 60.0], [0, 0, 1]])
    K_c = np.array([[525 / 4, 0, 80.0], [0, 525 / 4, 60.0], [0, 0, 1]])
    T_world_depth = look_at(np.array([0.3, -0.2, -0.5]), np.array([0.0, 0.0, 1.5]))
    T_dc = sevenscenes_T_depth_color()
    _, d_depth = scene.render(K_d, w, h, T_world_depth)
    _, d_color = scene.render(K_c, w, h, T_world_depth @ T_dc)
    reg = register_depth(d_depth.astype(np.float32), K_d, K_c, T_dc, (h, w))
    both = (reg > 0) & (d_color > 0)
    # f 585 -> 525: the depth camera sees ~90 % of the colour view's width and height; inside it every pixel
    # gets a depth (the finer depth grid plus hole filling), outside none
    assert both[15:-15, 15:-15].mean() > 0.99 and (reg[:, :4] == 0).all()
    rel = np.abs(reg[both] - d_color[both]) / d_color[both]
    assert np.mean(rel < 0.01) > 0.97  # all but the pixels at depth edges
    ident = register_depth(d_depth.astype(np.float32), K_d, K_d, np.eye(4), (h, w))
    ok = d_depth > 0
    np.testing.assert_allclose(ident[ok], d_depth[ok], rtol=1e-5)  # the identity leaves it unchanged
