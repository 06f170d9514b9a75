"""Binary little-endian PLY of point clouds: x, y, z float32; nx, ny, nz float32; red, green, blue uchar;
confidence float32.

One 31-byte record per point, written and read through a numpy structured dtype (no per-point loop).
The header is the standard one Open3D, CloudCompare and MeshLab read (``nx ny nz`` are their normal
properties; ``confidence`` is an extra scalar property they keep or ignore), with ``comment`` lines that
say what the file is (``map_comments``). Files are written atomically: temp file in the same directory,
fsync, rename.

Coordinates are metres in the SLAM world frame (the frame of the uploaded camera-to-world poses
``T_world_cam``); normals are unit vectors in that frame, oriented toward the cameras that saw the point
(0, 0, 0 where none could be estimated). ``confidence`` is the point's evidence, ``CONFIDENCE_MEANING``.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import BinaryIO

import numpy as np

from scarf_service.errors import InvalidInputError, StorageError

#: Our vertex record (packed, little-endian): 31 bytes.
PLY_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                      ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("confidence", "<f4")])

#: What a point's ``confidence`` is (the PLY header, the README and the API contract say the same).
CONFIDENCE_MEANING = ("the sum of the depth confidences of the pixels fused into the point (a pixel of uploaded "
                      "depth without confidence counts 1, a plane-sweep stereo pixel its matching score in "
                      "[0, 1], a Depth Anything 3 pixel the model's confidence); in the fused map summed over "
                      "the voxel. Higher = more, and more confident, observations; compare it within one map")

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
              "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
              "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8"}
_NP_TO_PLY = {"<f4": "float", "|u1": "uchar"}
_MAX_HEADER = 64 * 1024


def map_comments(map_id: str, what: str, versions: Mapping[str, int]) -> list[str]:
    """The header comments of a map file: ``what`` it is (e.g. ``fused map, voxel 0.02 m``), the map id, the
    ``versions`` that identify its content (e.g. ``{"map_version": 3}``: what its ETag is made of, so that a
    header never changes length under an ETag), frame, units and the meaning of the normals and of ``confidence``."""
    return [f"scarf {what}", f"map_id {map_id}", *(f"{k} {int(v)}" for k, v in versions.items()),
            "frame world = the SLAM world frame of the uploaded poses (T_world_cam: camera-to-world, OpenCV axes)",
            "units metres", "normals nx ny nz: unit length, oriented toward the cameras that saw the point "
                            "(0 0 0 = none estimated)",
            f"confidence {CONFIDENCE_MEANING}"]


def _records(points: np.ndarray, colors: np.ndarray | None, confidence: np.ndarray | None,
             normals: np.ndarray | None = None) -> np.ndarray:
    """Pack points (P, 3), normals (P, 3) (None: 0), colors (P, 3) uint8 (None: 0) and confidence (P,)
    (None: 1) into PLY_DTYPE (P,)."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InvalidInputError(f"points must be (P, 3), got {pts.shape}")
    n = len(pts)
    rec = np.empty(n, PLY_DTYPE)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if normals is not None:
        nrm = np.asarray(normals)
        if nrm.shape != (n, 3):
            raise InvalidInputError(f"normals must be ({n}, 3), got {nrm.shape}")
        rec["nx"], rec["ny"], rec["nz"] = nrm[:, 0], nrm[:, 1], nrm[:, 2]
    else:
        rec["nx"] = rec["ny"] = rec["nz"] = 0.0
    if colors is not None:
        col = np.asarray(colors)
        if col.shape != (n, 3):
            raise InvalidInputError(f"colors must be ({n}, 3), got {col.shape}")
        if col.dtype != np.uint8:
            raise InvalidInputError(f"colors must be uint8, got {col.dtype}")
        rec["red"], rec["green"], rec["blue"] = col[:, 0], col[:, 1], col[:, 2]
    else:
        rec["red"] = rec["green"] = rec["blue"] = 0
    if confidence is not None:
        conf = np.asarray(confidence)
        if conf.shape != (n,):
            raise InvalidInputError(f"confidence must be ({n},), got {conf.shape}")
        rec["confidence"] = conf
    else:
        rec["confidence"] = 1.0
    return rec


def ply_header(n_points: int, comments: Sequence[str] = ("scarf point cloud",)) -> bytes:
    """The ASCII header (bytes) of a binary little-endian PLY with ``n_points`` PLY_DTYPE vertices and one
    ``comment`` line per item of ``comments`` (ASCII, no line breaks)."""
    for c in comments:
        if "\n" in c or "\r" in c or not c.isascii():
            raise InvalidInputError(f"a PLY comment must be one ASCII line, got {c!r}")
    lines = ["ply", "format binary_little_endian 1.0", *(f"comment {c}" for c in comments),
             f"element vertex {int(n_points)}"]
    for name in PLY_DTYPE.names or ():
        lines.append(f"property {_NP_TO_PLY[PLY_DTYPE[name].str]} {name}")
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def write_ply_stream(stream: BinaryIO, points: np.ndarray, colors: np.ndarray | None = None,
                     confidence: np.ndarray | None = None, normals: np.ndarray | None = None,
                     comments: Sequence[str] = ("scarf point cloud",)) -> int:
    """Write a PLY to a binary stream; returns the number of bytes written."""
    rec = _records(points, colors, confidence, normals)
    head = ply_header(len(rec), comments)
    stream.write(head)
    stream.write(rec.data.cast("B"))
    return len(head) + rec.nbytes


def ply_bytes(points: np.ndarray, colors: np.ndarray | None = None, confidence: np.ndarray | None = None,
              normals: np.ndarray | None = None, comments: Sequence[str] = ("scarf point cloud",)) -> bytes:
    """The PLY file as bytes (header + 31 bytes per point)."""
    rec = _records(points, colors, confidence, normals)
    return ply_header(len(rec), comments) + rec.tobytes()


def write_ply(path: str | os.PathLike[str], points: np.ndarray, colors: np.ndarray | None = None,
              confidence: np.ndarray | None = None, normals: np.ndarray | None = None) -> int:
    """Write a PLY to ``path`` atomically (temp file in the same directory, fsync, rename).

    Returns the file size in bytes. Raises ``StorageError`` when the file cannot be written (the
    previous file at ``path``, if any, is then left unchanged).
    """
    rec = _records(points, colors, confidence, normals)  # validate before touching the disk
    path = Path(path)
    fd, tmp = -1, ""
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as f:
            fd = -1
            f.write(ply_header(len(rec)))
            f.write(rec.data.cast("B"))
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a map file is meant to be shared
        os.replace(tmp, path)
        tmp = ""
        with contextlib.suppress(OSError):  # persist the rename; not every filesystem allows it
            dfd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        return path.stat().st_size
    except OSError as exc:
        raise StorageError(f"cannot write PLY {path}: {exc}") from exc
    finally:
        if fd >= 0:
            os.close(fd)
        if tmp:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def _parse_header(buf: bytes) -> tuple[int, np.dtype, int]:
    """-> (vertex count, vertex dtype, offset of the binary body). Only a binary little-endian file
    whose first element is ``vertex`` with scalar properties is accepted."""
    end = buf.find(b"end_header", 0, _MAX_HEADER)
    if not buf.startswith(b"ply") or end < 0:
        raise InvalidInputError("not a PLY file (missing 'ply' magic or 'end_header')")
    nl = buf.find(b"\n", end)
    body = nl + 1 if nl >= 0 else len(buf)
    lines = buf[:end].decode("ascii", errors="replace").splitlines()
    fmt, count, fields, element = None, None, [], None
    for raw in lines[1:]:
        tok = raw.strip().split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            element = tok[1]
            if element == "vertex":
                count = int(tok[2])
            elif count is not None:
                break  # vertices come first; later elements (faces) are not read
        elif tok[0] == "property" and element == "vertex":
            if tok[1] == "list":
                raise InvalidInputError("PLY vertex list properties are not supported")
            if tok[1] not in _PLY_TYPES:
                raise InvalidInputError(f"unknown PLY property type {tok[1]!r}")
            fields.append((tok[2], _PLY_TYPES[tok[1]]))
    if fmt != "binary_little_endian":
        raise InvalidInputError(f"only binary_little_endian PLY is supported, got {fmt!r}")
    if count is None:
        raise InvalidInputError("PLY has no vertex element")
    return count, np.dtype(fields), body


PlySource = str | os.PathLike[str] | bytes | bytearray | memoryview


def read_ply(source: PlySource) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a binary little-endian PLY (path or bytes) -> (points (P, 3) float32, colors (P, 3) uint8,
    confidence (P,) float32). Missing colors read as 0, missing confidence as 1."""
    points, colors, confidence, _ = read_ply_cloud(source)
    return points, colors, confidence


def read_ply_comments(source: PlySource) -> list[str]:
    """The ``comment`` lines of a PLY header (without the keyword), in order."""
    buf = bytes(source[:_MAX_HEADER]) if isinstance(source, bytes | bytearray | memoryview) else _read(source)
    end = buf.find(b"end_header", 0, _MAX_HEADER)
    lines = buf[:max(end, 0)].decode("ascii", errors="replace").splitlines()
    return [ln[len("comment "):] for ln in lines if ln.startswith("comment ")]


def _read(source: str | os.PathLike[str]) -> bytes:
    try:
        return Path(source).read_bytes()
    except OSError as exc:
        raise StorageError(f"cannot read PLY {source}: {exc}") from exc


def read_ply_cloud(source: PlySource) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """``read_ply`` plus the normals: (points (P, 3) float32, colors (P, 3) uint8, confidence (P,) float32,
    normals (P, 3) float32, or None when the file has no ``nx ny nz``)."""
    if isinstance(source, bytes | bytearray | memoryview):
        buf = bytes(source)
    else:
        buf = _read(source)
    count, dtype, body = _parse_header(buf)
    if len(buf) - body < count * dtype.itemsize:
        raise InvalidInputError(f"PLY body truncated: {count} vertices of {dtype.itemsize} bytes need "
                                f"{count * dtype.itemsize} bytes, got {len(buf) - body}")
    rec = np.frombuffer(buf, dtype=dtype, count=count, offset=body)
    names = set(dtype.names or ())
    if not {"x", "y", "z"} <= names:
        raise InvalidInputError("PLY vertices have no x, y, z")
    points = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    if {"red", "green", "blue"} <= names:
        colors = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1).astype(np.uint8)
    else:
        colors = np.zeros((count, 3), np.uint8)
    confidence = rec["confidence"].astype(np.float32) if "confidence" in names else np.ones(count, np.float32)
    normals = np.stack([rec["nx"], rec["ny"], rec["nz"]], axis=1).astype(np.float32) \
        if {"nx", "ny", "nz"} <= names else None
    return points, colors, confidence, normals


#: A mesh vertex record (packed, little-endian): position, normal (float32), colour (uchar): 27 bytes.
MESH_VERTEX_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"),
                              ("nz", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
#: A triangle record: the list length (3, uchar) and three int32 vertex indices: 13 bytes.
MESH_FACE_DTYPE = np.dtype([("n", "u1"), ("v", "<i4", (3,))])


def mesh_ply_bytes(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, normals: np.ndarray,
                   comments: Sequence[str] = ("scarf mesh",)) -> bytes:
    """A binary little-endian PLY triangle mesh: ``vertices`` (V, 3) float32, ``faces`` (F, 3) int vertex indices,
    ``colors`` (V, 3) uint8, ``normals`` (V, 3) float32; ``element face`` with ``property list uchar int
    vertex_indices`` (what Open3D, MeshLab and Blender read)."""
    v, f = np.asarray(vertices), np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise InvalidInputError(f"vertices and faces must be (V, 3) and (F, 3), got {v.shape}, {f.shape}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise InvalidInputError(f"face indices must be in [0, {len(v)})")
    vrec = np.empty(len(v), MESH_VERTEX_DTYPE)
    for i, name in enumerate(("x", "y", "z")):
        vrec[name] = v[:, i]
    for name, src, k in (("nx", normals, 0), ("ny", normals, 1), ("nz", normals, 2),
                         ("red", colors, 0), ("green", colors, 1), ("blue", colors, 2)):
        vrec[name] = np.asarray(src)[:, k]
    frec = np.empty(len(f), MESH_FACE_DTYPE)
    frec["n"] = 3
    frec["v"] = f
    ply_type = {"<f4": "float", "|u1": "uchar"}
    lines = ["ply", "format binary_little_endian 1.0", *(f"comment {c}" for c in comments),
             f"element vertex {len(v)}",
             *(f"property {ply_type[MESH_VERTEX_DTYPE[n].str]} {n}" for n in MESH_VERTEX_DTYPE.names or ()),
             f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(lines) + "\n").encode("ascii") + vrec.tobytes() + frec.tobytes()
