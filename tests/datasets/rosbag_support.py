"""Small ROS bags written with the `rosbags` library from synthetic frames (tests of `datasets/rosbag.py`)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from scarf_service.datasets.base import FrameRecord
from scarf_service.datasets.loader import load_dataset
from scarf_service.datasets.rosbag import R_BODY_OPTICAL
from scarf_service.geometry.se3 import invert_pose, make_pose, rotmat_to_quat

SOURCE = "synthetic:room?frames=12&seed=1"
T0 = 1_700_000_000.0  # s: bag stamps are Unix times
#: the world -> odom offset published on /tf_static (the dynamic odom -> camera edge carries the rest)
T_WORLD_ODOM = make_pose(np.eye(3), np.array([0.5, -0.25, 0.1]))


def frames(source: str = SOURCE) -> list[FrameRecord]:
    ds = load_dataset(source)
    return [ds.frame(i) for i in range(len(ds))]


def _stamp(ts: Any, t: float) -> Any:
    sec = int(t)
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((t - sec) * 1e9))


def _header(ts: Any, t: float, frame_id: str, ros1: bool) -> Any:
    kw = {"seq": 0} if ros1 else {}
    return ts.types["std_msgs/msg/Header"](stamp=_stamp(ts, t), frame_id=frame_id, **kw)


def _pose_msgs(ts: Any, T: np.ndarray) -> tuple[Any, Any]:
    q = rotmat_to_quat(T[:3, :3])
    point = ts.types["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3]))
    quat = ts.types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
    return point, quat


def _camera_info(ts: Any, f: FrameRecord, t: float, ros1: bool) -> Any:
    cam = f.camera
    K = [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0]
    P = [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    arrays = {"D": np.zeros(5), "K": np.array(K), "R": np.eye(3).ravel(), "P": np.array(P)}
    if not ros1:
        arrays = {k.lower(): v for k, v in arrays.items()}
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return ts.types["sensor_msgs/msg/CameraInfo"](
        header=_header(ts, t, "camera_optical", ros1), height=cam.height, width=cam.width,
        distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi, **arrays)


def _image(ts: Any, f: FrameRecord, t: float, ros1: bool) -> Any:
    h, w = f.image.shape[:2]
    bgr = np.ascontiguousarray(f.image[:, :, ::-1])
    return ts.types["sensor_msgs/msg/Image"](header=_header(ts, t, "camera_optical", ros1), height=h, width=w,
                                             encoding="bgr8", is_bigendian=0, step=3 * w,
                                             data=bgr.reshape(-1))


def _jpeg(ts: Any, f: FrameRecord, t: float, ros1: bool, fmt: str = "JPEG") -> Any:
    buf = io.BytesIO()
    Image.fromarray(f.image).save(buf, format=fmt, **({"quality": 95} if fmt == "JPEG" else {}))
    return ts.types["sensor_msgs/msg/CompressedImage"](header=_header(ts, t, "camera_optical", ros1),
                                                       format=fmt.lower(),
                                                       data=np.frombuffer(buf.getvalue(), np.uint8))


def _depth(ts: Any, f: FrameRecord, t: float, ros1: bool, encoding: str) -> Any:
    assert f.depth is not None
    h, w = f.depth.shape
    if encoding == "16UC1":
        data = np.round(f.depth * 1000.0).astype("<u2").view(np.uint8).reshape(-1)
        step = 2 * w
    else:
        data = f.depth.astype("<f4").view(np.uint8).reshape(-1)
        step = 4 * w
    return ts.types["sensor_msgs/msg/Image"](header=_header(ts, t, "camera_optical", ros1), height=h, width=w,
                                             encoding=encoding, is_bigendian=0, step=step, data=data)


def write_ros2_bag(path: Path, recs: list[FrameRecord], storage: str = "mcap", poses: str = "tf") -> Path:
    """A rosbag2 folder (MCAP or sqlite3): 16UC1 depth, CameraInfo, and either raw bgr8 images with the poses as
    TF (``poses="tf"``: ``world -> odom`` on /tf_static, ``odom -> camera_optical`` on /tf at the image stamps),
    or PNG CompressedImages with a PoseStamped topic (``poses="topic"``: /slam/pose, the optical frame)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    types = {"/camera/depth": "sensor_msgs/msg/Image", "/camera/camera_info": "sensor_msgs/msg/CameraInfo"}
    if poses == "tf":
        types |= {"/camera/image_raw": "sensor_msgs/msg/Image", "/tf": "tf2_msgs/msg/TFMessage",
                  "/tf_static": "tf2_msgs/msg/TFMessage"}
    else:
        types |= {"/camera/image/compressed": "sensor_msgs/msg/CompressedImage",
                  "/slam/pose": "geometry_msgs/msg/PoseStamped"}
    TS = ts.types["geometry_msgs/msg/TransformStamped"]

    def transform(t: float, parent: str, child: str, T: np.ndarray) -> Any:
        q = rotmat_to_quat(T[:3, :3])
        tr = ts.types["geometry_msgs/msg/Transform"](
            translation=ts.types["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            rotation=ts.types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                              w=float(q[3])))
        return TS(header=_header(ts, t, parent, False), child_frame_id=child, transform=tr)

    TF = ts.types["tf2_msgs/msg/TFMessage"]
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {topic: w.add_connection(topic, msgtype, typestore=ts) for topic, msgtype in types.items()}

        def put(topic: str, t: float, msg: Any) -> None:
            w.write(conns[topic], round(t * 1e9), ts.serialize_cdr(msg, types[topic]))

        if poses == "tf":
            put("/tf_static", T0, TF(transforms=[transform(T0, "world", "odom", T_WORLD_ODOM)]))
        for f in recs:
            t = T0 + f.timestamp
            if poses == "tf":
                put("/tf", t, TF(transforms=[transform(t, "odom", "camera_optical",
                                                       invert_pose(T_WORLD_ODOM) @ f.T_world_cam)]))
                put("/camera/image_raw", t, _image(ts, f, t, False))
            else:
                point, quat = _pose_msgs(ts, f.T_world_cam)
                put("/slam/pose", t, ts.types["geometry_msgs/msg/PoseStamped"](
                    header=_header(ts, t, "map", False),
                    pose=ts.types["geometry_msgs/msg/Pose"](position=point, orientation=quat)))
                put("/camera/image/compressed", t, _jpeg(ts, f, t, False, "PNG"))
            put("/camera/camera_info", t, _camera_info(ts, f, t, False))
            put("/camera/depth", t, _depth(ts, f, t, False, "16UC1"))
    return path


def write_ros1_bag(path: Path, recs: list[FrameRecord]) -> Path:
    """A ROS 1 bag: JPEG CompressedImages, 32FC1 depth, CameraInfo, and the SLAM poses on an Odometry topic as
    a ROS body frame (x forward, y left, z up), read back with ``axes=ros``; the odometry runs at twice the
    image rate (the images fall on every other pose)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    types = {"/cam/compressed": "sensor_msgs/msg/CompressedImage", "/cam/depth": "sensor_msgs/msg/Image",
             "/cam/info": "sensor_msgs/msg/CameraInfo", "/slam/odom": "nav_msgs/msg/Odometry"}
    T_optical_body = invert_pose(make_pose(R_BODY_OPTICAL, np.zeros(3)))
    cov = np.zeros(36)
    with Writer(path) as w:
        conns = {topic: w.add_connection(topic, msgtype, typestore=ts) for topic, msgtype in types.items()}

        def put(topic: str, t: float, msg: Any) -> None:
            w.write(conns[topic], round(t * 1e9), ts.serialize_ros1(msg, types[topic]))

        def odom(t: float, T_world_cam: np.ndarray) -> Any:
            point, quat = _pose_msgs(ts, T_world_cam @ T_optical_body)
            pose = ts.types["geometry_msgs/msg/PoseWithCovariance"](
                pose=ts.types["geometry_msgs/msg/Pose"](position=point, orientation=quat), covariance=cov)
            zero = ts.types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
            twist = ts.types["geometry_msgs/msg/TwistWithCovariance"](
                twist=ts.types["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=cov)
            return ts.types["nav_msgs/msg/Odometry"](header=_header(ts, t, "map", True), child_frame_id="base_link",
                                                     pose=pose, twist=twist)

        for k, f in enumerate(recs):
            t = T0 + f.timestamp
            put("/slam/odom", t, odom(t, f.T_world_cam))
            if k + 1 < len(recs):  # a pose between two images: the midpoint of the motion (not used by images)
                nxt = recs[k + 1]
                put("/slam/odom", t + 0.5 * (nxt.timestamp - f.timestamp), odom(
                    t + 0.5 * (nxt.timestamp - f.timestamp), f.T_world_cam))
            put("/cam/info", t, _camera_info(ts, f, t, True))
            put("/cam/compressed", t, _jpeg(ts, f, t, True))
            put("/cam/depth", t, _depth(ts, f, t, True, "32FC1"))
    return path
