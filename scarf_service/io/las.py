"""ASPRS LAS 1.4 (and LAZ, its compressed form) of point clouds, through laspy (LAZ: its lazrs backend).

Point format 7 (x, y, z as scaled int32, RGB as uint16 = 257 x uint8), plus extra bytes dimensions
``confidence`` and ``normal_x``, ``normal_y``, ``normal_z`` (float32). Coordinates are metres in the
SLAM world frame with no geographic CRS (a local frame: the header carries none); the scale is
``LAS_SCALE_M`` (0.1 mm) unless the cloud's extent needs a coarser one to fit int32, the offset is the
cloud's lower corner rounded down to a metre.
"""

from __future__ import annotations

import io

import numpy as np

from scarf_service.errors import BackendUnavailableError, InvalidInputError

LAS_SCALE_M = 1e-4
"""Coordinate resolution of the files (metres per integer step), unless the extent needs more."""
_INT32_SPAN = 2.0**31 - 2.0


def las_bytes(points: np.ndarray, colors: np.ndarray, confidence: np.ndarray, normals: np.ndarray | None, *,
              compress: bool = False, system_identifier: str = "scarf") -> bytes:
    """The LAS (``compress``: LAZ) file of ``points`` (P, 3) metres, ``colors`` (P, 3) uint8, ``confidence``
    (P,) and ``normals`` (P, 3) (None: zeros); ``system_identifier`` (at most 32 ASCII characters, e.g. the map
    id) goes into the header."""
    try:
        import laspy
    except ImportError as e:  # pragma: no cover - laspy is a dependency
        raise BackendUnavailableError(f"LAS export needs laspy ({e})") from None
    pts = np.asarray(points, np.float64)
    n = len(pts)
    if pts.ndim != 2 or pts.shape[1] != 3 or np.shape(colors) != (n, 3) or np.shape(confidence) != (n,):
        raise InvalidInputError(f"points (P, 3), colors (P, 3), confidence (P,) expected, got {pts.shape}, "
                                f"{np.shape(colors)}, {np.shape(confidence)}")
    nrm = np.zeros((n, 3), np.float32) if normals is None else np.asarray(normals, np.float32)
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.system_identifier = system_identifier[:32]
    header.generating_software = "scarf"
    lo = np.floor(pts.min(axis=0)) if n else np.zeros(3)
    extent = float((pts.max(axis=0) - lo).max()) if n else 0.0
    scale = max(LAS_SCALE_M, extent / _INT32_SPAN)
    header.offsets = lo
    header.scales = np.full(3, scale)
    header.add_extra_dims([
        laspy.ExtraBytesParams(name="confidence", type=np.float32, description="scarf point evidence"),
        laspy.ExtraBytesParams(name="normal_x", type=np.float32, description="unit normal, world x"),
        laspy.ExtraBytesParams(name="normal_y", type=np.float32, description="unit normal, world y"),
        laspy.ExtraBytesParams(name="normal_z", type=np.float32, description="unit normal, world z")])
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    rgb = np.asarray(colors, np.uint16) * np.uint16(257)
    las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    las.confidence = np.asarray(confidence, np.float32)
    las.normal_x, las.normal_y, las.normal_z = nrm[:, 0], nrm[:, 1], nrm[:, 2]
    buf = io.BytesIO()
    if compress:
        las.write(buf, do_compress=True, laz_backend=laspy.LazBackend.Lazrs)
    else:
        las.write(buf, do_compress=False)
    return buf.getvalue()
