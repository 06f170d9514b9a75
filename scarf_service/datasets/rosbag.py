"""ROS bags as datasets: ROS 1 (``.bag``) and ROS 2 (rosbag2 folders, sqlite3 or MCAP), read with the pure-Python
``rosbags`` library (``pip install 'scarf-service[ros]'``; no ROS installation).

A bag gives the frames of one image topic (``sensor_msgs/Image`` or ``CompressedImage``), optionally a depth
topic (``16UC1`` millimetres, ``32FC1`` metres, or ``compressedDepth``), the intrinsics of a ``CameraInfo`` topic,
and the SLAM poses from a pose topic (``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped`` or
``nav_msgs/Odometry``) or from TF (``/tf`` and ``/tf_static``: the chain from ``world_frame`` to the images'
``header.frame_id``).

Conventions: poses are ``T_world_cam`` (camera-to-world), OpenCV camera axes (x right, y down, z forward). The
image's TF frame is taken to be an optical frame (the ROS rule for ``*_optical_frame``); a pose topic gives the
optical frame too unless ``axes=ros``, which reads it as a ROS body frame (x forward, y left, z up) and turns it
into the optical one. Each image is associated with the pose at its header stamp: interpolated (linear position,
spherical rotation) between the poses around it when they are at most ``max_gap`` seconds apart, else the nearest
pose within ``tolerance`` seconds; images without one are skipped (``skipped`` counts them). Depth images are
associated with the nearest depth stamp within ``tolerance`` and resampled (nearest) to the colour image's size.

Source form: ``path/to/run.bag?image=/cam/image_raw&depth=/cam/depth&info=/cam/camera_info&pose=/slam/pose``;
topics are found by message type when a bag has only one of a kind. Options: ``image``, ``depth`` (a topic or
``none``), ``info``, ``pose`` (a topic, or ``tf``), ``world_frame`` (TF, default the root of the camera's TF
tree), ``axes`` (``opencv`` | ``ros``), ``tolerance`` (s, 0.02), ``max_gap`` (s, 0.25), ``start``, ``stride``,
``frames``, ``session``. Keyframe ids are ``kf-<n>`` (six digits, the n-th image message of the topic).
"""

from __future__ import annotations

import io
import threading
import weakref
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scarf_service.datasets.base import FrameRecord, SequenceDataset, check_folder_options
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.camera import Camera
from scarf_service.geometry.se3 import make_pose, pose_from_quat_t, quat_to_rotmat, rotmat_to_quat

ROSBAG_OPTIONS = {"image", "depth", "info", "pose", "world_frame", "axes", "tolerance", "max_gap", "start",
                  "stride", "frames", "session"}
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "nav_msgs/msg/Odometry")
TF_TYPE = "tf2_msgs/msg/TFMessage"
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
#: The optical frame's axes in a ROS body frame (x forward, y left, z up), as columns: R_body_optical.
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def is_rosbag(path: str | Path) -> bool:
    """A ROS 1 ``.bag`` file or a rosbag2 folder (``metadata.yaml``), or a file inside one."""
    p = Path(path)
    if p.is_file() and p.suffix == ".bag":
        return True
    folder = p if p.is_dir() else p.parent
    return (folder / "metadata.yaml").is_file()


def _bag_path(path: Path) -> Path:
    return path if path.suffix == ".bag" or path.is_dir() else path.parent


def stamp_seconds(header: Any) -> float:
    """A ``std_msgs/Header`` stamp in seconds (ROS 1 and ROS 2 field names)."""
    st = header.stamp
    return float(st.sec) + 1e-9 * float(getattr(st, "nanosec", getattr(st, "nsec", 0)))


@dataclass(frozen=True)
class _Stamped:
    """Poses (N, 4, 4) at sorted times (N,) seconds."""

    t: np.ndarray
    T: np.ndarray


def interpolate_pose(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """The pose ``w`` of the way from ``a`` to ``b`` (4, 4): linear position, spherical rotation (shortest arc)."""
    qa, qb = rotmat_to_quat(a[:3, :3]), rotmat_to_quat(b[:3, :3])
    if float(np.dot(qa, qb)) < 0.0:
        qb = -qb
    dot = min(1.0, float(np.dot(qa, qb)))
    theta = np.arccos(dot)
    if theta < 1e-9:
        q = qa
    else:
        q = (np.sin((1 - w) * theta) * qa + np.sin(w * theta) * qb) / np.sin(theta)
    q = q / np.linalg.norm(q)
    return make_pose(quat_to_rotmat(q), (1 - w) * a[:3, 3] + w * b[:3, 3])


def associate(times: np.ndarray, track: _Stamped, tolerance: float, max_gap: float) -> list[np.ndarray | None]:
    """The pose at each time (N,) seconds: interpolated between neighbours at most ``max_gap`` apart, else the
    nearest within ``tolerance``, else None."""
    out: list[np.ndarray | None] = []
    n = len(track.t)
    for t in np.asarray(times, np.float64):
        k = int(np.searchsorted(track.t, t))
        if k < n and abs(track.t[k] - t) <= 1e-9:
            out.append(track.T[k].copy())
            continue
        if 0 < k < n and track.t[k] - track.t[k - 1] <= max_gap:
            w = (t - track.t[k - 1]) / (track.t[k] - track.t[k - 1])
            out.append(interpolate_pose(track.T[k - 1], track.T[k], float(w)))
            continue
        near = [j for j in (k - 1, k) if 0 <= j < n]
        best = min(near, key=lambda j: abs(track.t[j] - t)) if near else None
        out.append(track.T[best].copy() if best is not None and abs(track.t[best] - t) <= tolerance else None)
    return out


def _pose_of(msg: Any) -> np.ndarray:
    """T (4, 4) of a PoseStamped / PoseWithCovarianceStamped / Odometry."""
    pose = msg.pose
    pose = getattr(pose, "pose", pose)  # WithCovariance: one level more
    p, q = pose.position, pose.orientation
    return pose_from_quat_t(np.array([q.x, q.y, q.z, q.w]), np.array([p.x, p.y, p.z]))


def _transform_of(tf: Any) -> np.ndarray:
    tr, q = tf.transform.translation, tf.transform.rotation
    return pose_from_quat_t(np.array([q.x, q.y, q.z, q.w]), np.array([tr.x, tr.y, tr.z]))


class TfTree:
    """Transforms parent->child (``T_parent_child``) over time, from TFMessages; static ones hold at all times."""

    def __init__(self) -> None:
        self.dynamic: dict[tuple[str, str], list[tuple[float, np.ndarray]]] = {}
        self.static: dict[tuple[str, str], np.ndarray] = {}

    def add(self, msg: Any, static: bool) -> None:
        for tf in msg.transforms:
            edge = (tf.header.frame_id.lstrip("/"), tf.child_frame_id.lstrip("/"))
            if static:
                self.static[edge] = _transform_of(tf)
            else:
                self.dynamic.setdefault(edge, []).append((stamp_seconds(tf.header), _transform_of(tf)))

    def parent_of(self, frame: str) -> str | None:
        for parent, child in (*self.static, *self.dynamic):
            if child == frame:
                return parent
        return None

    def chain(self, world: str | None, frame: str) -> tuple[str, list[tuple[str, str]]]:
        """(the world frame, the edges from it down to ``frame``); ``world`` None: the root of ``frame``'s tree."""
        edges: list[tuple[str, str]] = []
        f = frame
        while f != world:
            parent = self.parent_of(f)
            if parent is None:
                if world is None and edges:
                    return f, edges[::-1]
                known = sorted({e for pair in (*self.static, *self.dynamic) for e in pair})
                raise InvalidInputError(f"TF has no chain from {world or 'a world frame'!r} to {frame!r} "
                                        f"(frames: {known})")
            edges.append((parent, f))
            f = parent
            if len(edges) > 64:
                raise InvalidInputError(f"TF loop above {frame!r}")
        return f, edges[::-1]

    def lookup(self, edges: list[tuple[str, str]], times: np.ndarray, tolerance: float,
               max_gap: float) -> list[np.ndarray | None]:
        """T_world_frame at each time along ``edges`` (each dynamic edge associated as ``associate`` does)."""
        out: list[np.ndarray | None] = [np.eye(4) for _ in times]
        for edge in edges:
            if edge in self.static:
                per: list[np.ndarray | None] = [self.static[edge]] * len(times)
            else:
                rows = sorted(self.dynamic[edge], key=lambda r: r[0])
                track = _Stamped(np.array([r[0] for r in rows]), np.stack([r[1] for r in rows]))
                per = associate(times, track, tolerance, max_gap)
            out = [None if a is None or b is None else a @ b for a, b in zip(out, per, strict=True)]
        return out


def _camera_of(info: Any) -> Camera:
    """The scarf camera of a CameraInfo (ROS 1 ``K``/``D``, ROS 2 ``k``/``d``)."""
    K = np.asarray(getattr(info, "k", getattr(info, "K", None)), np.float64).reshape(3, 3)
    D = [float(x) for x in np.asarray(getattr(info, "d", getattr(info, "D", [])), np.float64).ravel()]
    model_name = str(info.distortion_model or "").lower()
    dist: tuple[float, ...] = ()
    if not any(D):
        model = "pinhole"
    elif model_name in ("equidistant", "fisheye"):
        model, dist = "fisheye", tuple(D[:4])
    elif model_name in ("plumb_bob", "rational_polynomial"):
        if any(D[5:]):
            raise InvalidInputError(f"CameraInfo distortion {model_name} with {len(D)} coefficients: only "
                                    "k1 k2 p1 p2 k3 are supported")
        model, dist = "opencv", tuple(D[:5])
    else:
        raise InvalidInputError(f"CameraInfo distortion model {info.distortion_model!r} is not supported "
                                "(plumb_bob, rational_polynomial with 5 coefficients, equidistant)")
    return Camera(model=model, width=int(info.width), height=int(info.height), fx=float(K[0, 0]),
                  fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), distortion=dist)


def decode_image(msg: Any, msgtype: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an Image (rgb8, bgr8, rgba8, bgra8, mono8) or a CompressedImage (JPEG, PNG)."""
    if msgtype.endswith("CompressedImage"):
        from PIL import Image

        with Image.open(io.BytesIO(bytes(msg.data))) as im:
            return np.asarray(im.convert("RGB"))
    enc = str(msg.encoding).lower()
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}.get(enc)
    if channels is None:
        raise InvalidInputError(f"image encoding {msg.encoding!r} is not supported (rgb8, bgr8, rgba8, bgra8, mono8)")
    h, w = int(msg.height), int(msg.width)
    rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(h, int(msg.step))
    px = rows[:, : w * channels].reshape(h, w, channels)
    if channels == 1:
        return np.repeat(px, 3, axis=2)
    if enc.startswith("bgr") or enc == "8uc3":
        px = px[:, :, [2, 1, 0]]
    return np.ascontiguousarray(px[:, :, :3])


def decode_depth(msg: Any, msgtype: str) -> np.ndarray:
    """(H, W) float32 metres (0 invalid) of a depth Image (16UC1/mono16 millimetres, 32FC1 metres) or a
    ``compressedDepth`` CompressedImage (a 12-byte header, then a 16-bit PNG of millimetres)."""
    if msgtype.endswith("CompressedImage"):
        from PIL import Image

        raw = bytes(msg.data)
        start = raw.find(b"\x89PNG")
        if start < 0:
            raise InvalidInputError(f"compressed depth format {msg.format!r}: no PNG in the message")
        with Image.open(io.BytesIO(raw[start:])) as im:
            return np.asarray(im, np.float32) / 1000.0
    enc = str(msg.encoding)
    h, w = int(msg.height), int(msg.width)
    big = bool(getattr(msg, "is_bigendian", 0))
    if enc in ("16UC1", "mono16"):
        rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(h, int(msg.step))[:, : 2 * w]
        mm = np.ascontiguousarray(rows).view(np.dtype(">u2" if big else "<u2")).reshape(h, w)
        return mm.astype(np.float32) / 1000.0
    if enc == "32FC1":
        rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(h, int(msg.step))[:, : 4 * w]
        d = np.ascontiguousarray(rows).view(np.dtype(">f4" if big else "<f4")).reshape(h, w).astype(np.float32)
        return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
    raise InvalidInputError(f"depth encoding {enc!r} is not supported ({', '.join(DEPTH_ENCODINGS)})")


def _resample_nearest(depth: np.ndarray, h: int, w: int) -> np.ndarray:
    if depth.shape == (h, w):
        return depth
    rows = np.minimum((np.arange(h) + 0.5) * depth.shape[0] / h, depth.shape[0] - 1).astype(int)
    cols = np.minimum((np.arange(w) + 0.5) * depth.shape[1] / w, depth.shape[1] - 1).astype(int)
    return depth[rows[:, None], cols[None, :]]


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _open(path: Path) -> Any:
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise InvalidInputError("reading ROS bags needs the rosbags package: pip install 'scarf-service[ros]'") \
            from None
    return AnyReader([_bag_path(path)], default_typestore=_typestore())


class RosBagDataset(SequenceDataset):
    """The frames of a ROS 1 / ROS 2 bag (see the module docstring)."""

    def __init__(self, path: str | Path, *, image: str | None = None, depth: str | None = None,
                 info: str | None = None, pose: str | None = None, world_frame: str | None = None,
                 axes: str = "opencv", tolerance: float = 0.02, max_gap: float = 0.25, start: int = 0,
                 stride: int = 1, frames: int | None = None, session: str = "default") -> None:
        self.path = Path(path)
        check_folder_options("ROS bag", start, stride, frames, "sensor")
        if axes not in ("opencv", "ros"):
            raise InvalidInputError(f"ROS bag option axes must be 'opencv' or 'ros', got {axes!r}")
        if not (tolerance >= 0 and max_gap >= 0):
            raise InvalidInputError(f"ROS bag tolerance and max_gap must be >= 0 s, got {tolerance}, {max_gap}")
        self.session = session
        self.name = f"rosbag:{self.path.name}"
        self._open_reader: Any = None
        self._lock = threading.Lock()
        with _open(self.path) as reader:
            by_topic = {c.topic: c for c in reader.connections}
            types = {c.topic: c.msgtype for c in reader.connections}
            self.image_topic = self._pick(types, image, IMAGE_TYPES, "image", exclude_depth=True, reader=reader)
            self.depth_topic = None if depth == "none" else self._pick_depth(types, depth, reader)
            self.info_topic = self._pick(types, info, (INFO_TYPE,), "info", reader=reader)
            use_tf = pose == "tf" or (pose is None and not any(t in POSE_TYPES for t in types.values()))
            self.pose_topic = None if use_tf else self._pick(types, pose, POSE_TYPES, "pose", reader=reader)

            camera_info = None
            img_rows: list[tuple[float, int, str]] = []  # (header stamp, bag time ns, frame id)
            depth_rows: list[tuple[float, int]] = []
            pose_rows: list[tuple[float, np.ndarray]] = []
            tf = TfTree()
            wanted = [by_topic[t] for t in (self.image_topic, self.depth_topic, self.info_topic, self.pose_topic)
                      if t is not None]
            if use_tf:
                wanted += [c for c in reader.connections if c.msgtype == TF_TYPE]
            for conn, bag_ns, raw in reader.messages(connections=wanted):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.topic == self.image_topic:
                    img_rows.append((stamp_seconds(msg.header), bag_ns, msg.header.frame_id.lstrip("/")))
                elif conn.topic == self.depth_topic:
                    depth_rows.append((stamp_seconds(msg.header), bag_ns))
                elif conn.topic == self.info_topic:
                    camera_info = camera_info or msg
                elif conn.topic == self.pose_topic:
                    pose_rows.append((stamp_seconds(msg.header), _pose_of(msg)))
                elif conn.msgtype == TF_TYPE:
                    tf.add(msg, static=conn.topic.endswith("tf_static"))
        if camera_info is None:
            raise InvalidInputError(f"{self.path}: no CameraInfo message on {self.info_topic!r}")
        if not img_rows:
            raise InvalidInputError(f"{self.path}: no messages on the image topic {self.image_topic!r}")
        self.camera = _camera_of(camera_info)
        self._image_conn = self.image_topic
        times = np.array([r[0] for r in img_rows])
        if use_tf:
            frame_id = img_rows[0][2]
            if not frame_id:
                raise InvalidInputError(f"{self.path}: the images have no header.frame_id to look up in TF")
            self.world_frame, edges = tf.chain(world_frame, frame_id)
            poses = tf.lookup(edges, times, tolerance, max_gap)
            self.pose_source = f"tf {self.world_frame} -> {frame_id}"
        else:
            if not pose_rows:
                raise InvalidInputError(f"{self.path}: no messages on the pose topic {self.pose_topic!r}")
            pose_rows.sort(key=lambda r: r[0])
            track = _Stamped(np.array([r[0] for r in pose_rows]), np.stack([r[1] for r in pose_rows]))
            poses = associate(times, track, tolerance, max_gap)
            if axes == "ros":
                poses = [None if T is None else T @ make_pose(R_BODY_OPTICAL, np.zeros(3)) for T in poses]
            self.world_frame = world_frame or ""
            self.pose_source = f"topic {self.pose_topic}"
        numbers = [n for n in range(len(img_rows)) if poses[n] is not None][start::stride]
        if frames is not None:
            numbers = numbers[:frames]
        self.skipped = sum(T is None for T in poses)
        if not numbers:
            raise InvalidInputError(f"{self.path}: none of the {len(img_rows)} images has a pose within "
                                    f"{tolerance} s ({self.pose_source})")
        self._numbers = numbers
        self._bag_ns = [img_rows[n][1] for n in numbers]
        self.timestamps = times[numbers]
        self.poses = np.stack([poses[n] for n in numbers])  # type: ignore[misc]
        self.poses_gt = None
        self._depth_ns: list[int | None] = [None] * len(numbers)
        if depth_rows:
            dt = np.array([r[0] for r in depth_rows])
            for i, t in enumerate(self.timestamps):
                j = int(np.argmin(np.abs(dt - t)))
                if abs(dt[j] - t) <= tolerance:
                    self._depth_ns[i] = depth_rows[j][1]

    @staticmethod
    def _topics_of(types: dict[str, str], kinds: Iterable[str]) -> list[str]:
        return sorted(t for t, ty in types.items() if ty in kinds)

    def _pick(self, types: dict[str, str], given: str | None, kinds: tuple[str, ...], what: str,
              exclude_depth: bool = False, reader: Any = None) -> str:
        if given is not None:
            if given not in types:
                raise InvalidInputError(f"{self.path}: no topic {given!r} (topics: {sorted(types)})")
            if types[given] not in kinds:
                raise InvalidInputError(f"{self.path}: topic {given!r} is {types[given]}, not one of {list(kinds)}")
            return given
        found = self._topics_of(types, kinds)
        if exclude_depth:
            found = [t for t in found if not self._is_depth(t, types[t], reader)]
        if len(found) != 1:
            raise InvalidInputError(f"{self.path}: {'no' if not found else 'several'} {what} topic(s) of type "
                                    f"{' / '.join(kinds)} ({found or sorted(types)}); name one with ?{what}=TOPIC")
        return found[0]

    def _pick_depth(self, types: dict[str, str], given: str | None, reader: Any) -> str | None:
        if given is not None:
            return self._pick(types, given, IMAGE_TYPES, "depth")
        found = [t for t in self._topics_of(types, IMAGE_TYPES) if self._is_depth(t, types[t], reader)]
        if len(found) > 1:
            raise InvalidInputError(f"{self.path}: several depth topics {found}; name one with ?depth=TOPIC")
        return found[0] if found else None

    @staticmethod
    def _is_depth(topic: str, msgtype: str, reader: Any) -> bool:
        """A depth topic: an Image of a depth encoding, or a CompressedImage in compressedDepth format (the first
        message decides)."""
        conns = [c for c in reader.connections if c.topic == topic]
        for _, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, msgtype)
            if msgtype.endswith("CompressedImage"):
                return "compresseddepth" in str(msg.format).lower()
            return str(msg.encoding) in DEPTH_ENCODINGS
        return False

    def _read(self, reader: Any, topic: str, bag_ns: int) -> tuple[Any, str]:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, ns, raw in reader.messages(connections=conns, start=bag_ns, stop=bag_ns + 1):
            if ns == bag_ns:
                return reader.deserialize(raw, conn.msgtype), conn.msgtype
        raise InvalidInputError(f"{self.path}: message of {topic} at {bag_ns} ns vanished")

    def _reader(self) -> Any:
        """One open reader for the frames (opened on first use, closed when the dataset is collected)."""
        if self._open_reader is None:
            reader = _open(self.path)
            reader.open()
            self._open_reader = reader
            weakref.finalize(self, reader.close)
        return self._open_reader

    def _load(self, i: int) -> FrameRecord:
        with self._lock:  # the reader is not meant for several threads at once (replay --concurrency)
            reader = self._reader()
            msg, msgtype = self._read(reader, self.image_topic, self._bag_ns[i])
            img = decode_image(msg, msgtype)
            depth = None
            dns = self._depth_ns[i]
            dmsg = self._read(reader, self.depth_topic, dns) if dns is not None and self.depth_topic else None
        if dmsg is not None:
            depth = _resample_nearest(decode_depth(*dmsg), img.shape[0], img.shape[1])
        if img.shape[:2] != (self.camera.height, self.camera.width):
            raise InvalidInputError(f"{self.path}: image {self._numbers[i]} is {img.shape[1]}x{img.shape[0]}, "
                                    f"CameraInfo says {self.camera.width}x{self.camera.height}")
        return FrameRecord(keyframe_id=f"kf-{self._numbers[i]:06d}", timestamp=float(self.timestamps[i]),
                           camera=self.camera, T_world_cam=self.poses[i].copy(), image=img, depth=depth,
                           session=self.session, index=i)
