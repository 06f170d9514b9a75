"""Global map (ScaRF method step 10): the union of all submaps in the world frame, confidence-filtered
and voxel-downsampled, with a cache so that after a trajectory update only moved submaps are
re-transformed.

A submap's world points are ``t + s R p`` for its anchor-frame points ``p`` (P, 3), its current anchor
pose ``T_world_anchor`` (4, 4) and scale ``s``. Anything with ``points`` (P, 3) float32, ``colors``
(P, 3) uint8 and ``confidence`` (P,) float32 attributes works as a submap (``Submap``, ``SubmapPoints``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from scarf_service.errors import InvalidInputError

#: Voxel index extent beyond which the packed int64 voxel key could overflow.
_MAX_PACKED = 2**62
MAX_WORLD_COORD_M = 1.0e6  # metres: map points beyond this from the world origin are dropped (a corrupt submap)


class HasPoints(Protocol):
    """What the assembler needs of a submap: anchor-frame points, colours, confidences."""

    points: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray


@dataclass
class SubmapPoints:
    """Just a submap's cloud: points (P, 3) float32 anchor frame (unscaled), colors (P, 3) uint8,
    confidence (P,) float32."""

    points: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray


@dataclass
class PointCloud:
    """A world-frame cloud: points (P, 3) float32 metres, colors (P, 3) uint8 RGB, confidence (P,) float32."""

    points: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray

    def __len__(self) -> int:
        return len(self.points)

    @staticmethod
    def empty() -> PointCloud:
        return PointCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32))


def _check_cloud(name: str, obj: HasPoints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p, c, f = np.asarray(obj.points), np.asarray(obj.colors), np.asarray(obj.confidence)
    n = len(p)
    if p.ndim != 2 or p.shape[1] != 3 or c.shape != (n, 3) or f.shape != (n,):
        raise InvalidInputError(f"{name}: points (P, 3), colors (P, 3), confidence (P,) expected, got "
                                f"{p.shape}, {c.shape}, {f.shape}")
    return p, c, f


def transform_cloud(points: np.ndarray, T_world_anchor: np.ndarray, scale: float) -> np.ndarray:
    """Anchor-frame points (P, 3) -> world points ``t + scale R p`` (P, 3) float32."""
    T = np.asarray(T_world_anchor, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InvalidInputError(f"T_world_anchor must be a finite (4, 4) pose, got shape {T.shape}")
    if not (np.isfinite(scale) and scale > 0):
        raise InvalidInputError(f"scale must be finite and > 0, got {scale}")
    M = (scale * T[:3, :3]).T.astype(np.float32)
    out = np.asarray(points, np.float32) @ M
    out += T[:3, 3].astype(np.float32)
    return out


def confidence_mask(confidence: np.ndarray, percentile: float) -> np.ndarray | None:
    """Keep-mask (P,) bool of the points whose confidence is above the ``percentile`` of the non-zero
    confidences (so points of zero confidence go too); None when everything is kept
    (``percentile = 0``). When all non-zero confidences are equal (uploaded depth without
    confidence), they rank nothing: all of them are kept."""
    if not 0 <= percentile < 100:
        raise InvalidInputError(f"confidence_percentile must be in [0, 100), got {percentile}")
    if percentile == 0 or len(confidence) == 0:
        return None
    positive = confidence > 0
    nz = confidence[positive]
    if len(nz) == 0:
        return positive
    thr = np.percentile(nz, percentile, overwrite_input=True)  # nz is our own copy: partition it in place
    keep = confidence > thr
    if not keep.any():
        keep = positive
    return keep


def confidence_filter(cloud: PointCloud, percentile: float) -> PointCloud:
    """The points of ``cloud`` that ``confidence_mask(cloud.confidence, percentile)`` keeps."""
    keep = confidence_mask(cloud.confidence, percentile)
    if keep is None or keep.all():
        return cloud
    return PointCloud(cloud.points[keep], cloud.colors[keep], cloud.confidence[keep])


def _voxel_groups(key: np.ndarray | None, n_keys: float, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Group points by voxel: ``key`` (K,) int64 packed voxel keys (None when the extents are too
    large to pack) and ``cells`` (K, 3) float32 integer voxel coordinates -> (order (K,): point indices
    sorted by voxel, then by index; starts (V,) of each voxel's run in ``order``).

    Fast path: the packed voxel key and the point's index share one int64 that ``np.sort`` sorts
    (numpy's SIMD sort: ~0.1 s for 10 M keys, against 0.6 s for ``argsort`` and 2.2 s for
    ``np.unique(return_inverse=True)``); larger products of key and index fall back to a stable
    ``argsort``, absurd extents to ``lexsort`` of the rows.
    """
    n = len(cells)
    idx_bits = max(int(n - 1).bit_length(), 1)
    if key is not None and n_keys * 2.0**idx_bits < _MAX_PACKED:
        key = key << idx_bits
        key |= np.arange(n, dtype=np.int64)
        key.sort()
        order = key & ((1 << idx_bits) - 1)
        key >>= idx_bits
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    elif key is not None:
        order = np.argsort(key, kind="stable")
        skey = key[order]
        starts = np.flatnonzero(np.r_[True, skey[1:] != skey[:-1]])
    else:  # absurd extents: lexicographic rows (slower, but correct)
        order = np.lexsort(cells.T[::-1])
        srt = cells[order]
        starts = np.flatnonzero(np.r_[True, np.any(srt[1:] != srt[:-1], axis=1)])
    return order, starts


_TABLE_CHUNK = 1 << 15
"""Rows per block when filling the (K, 8) table: a block's rows stay in cache across its 8 column writes."""


def _weighted_table(local: np.ndarray, cols: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """(K, 8) float32 rows ``[w x, w y, w z, w r, w g, w b, w, 0]`` of offsets ``local`` (K, 3) float32,
    colours ``cols`` (K, 3) uint8 and weights ``w = max(conf, 1e-12)`` (K,), filled block by block."""
    n = len(local)
    tab = np.empty((n, 8), np.float32)
    w = np.empty(min(n, _TABLE_CHUNK), np.float32)
    for a in range(0, n, _TABLE_CHUNK):
        b = min(a + _TABLE_CHUNK, n)
        wb = np.maximum(conf[a:b], np.float32(1e-12), out=w[: b - a], dtype=np.float32)
        t = tab[a:b]
        for k in range(3):
            np.multiply(local[a:b, k], wb, out=t[:, k])
            np.multiply(cols[a:b, k], wb, out=t[:, 3 + k])
        t[:, 6] = wb
        t[:, 7] = 0.0
    return tab


def _segment_sums(table: np.ndarray, order: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Sums (V, 8) float32 of the rows of ``table`` (K, 8) float32 over the runs ``starts`` (V,) of
    ``order`` (K,). The rows are gathered in voxel order as 32-byte items (3x faster than a row gather
    of 8 float32) and reduced as 4 complex64 per row (a complex add is two float32 adds; 1.5x faster
    than ``reduceat`` over 8 float32 columns)."""
    rows = np.take(table.view(np.complex128), order, axis=0)  # (K, 4) complex128 = (K, 8) float32
    return np.add.reduceat(rows.view(np.complex64), starts, axis=0).view(np.float32)


def voxel_downsample(cloud: PointCloud, voxel_size: float, *, keep: np.ndarray | None = None,
                     bounds: tuple[np.ndarray, np.ndarray] | None = None) -> PointCloud:
    """One point per occupied voxel (cubes of ``voxel_size`` metres on a world-aligned grid, faces at
    multiples of ``voxel_size``): confidence-weighted mean position and colour (points of zero
    confidence get a tiny weight); confidence = sum over the voxel. Output in voxel-key order.

    keep: optional (P,) bool mask of the points to use (saves compressing the cloud first).
    bounds: optional (lo (3,), hi (3,)) enclosing the points (saves two passes over them).
    Vectorized numpy: the kept points are compacted once, one sort of packed voxel keys groups them,
    one gather of a (K, 8) float32 table puts them in voxel order and one ``np.add.reduceat`` sums the
    runs.
    Open3D's ``voxel_down_sample`` would not weight by confidence nor carry it.
    """
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise InvalidInputError(f"voxel_size must be finite and > 0, got {voxel_size}")
    index = None if keep is None else np.flatnonzero(keep)
    if index is not None and len(index) == len(cloud):
        index = None
    if len(cloud) == 0 or (index is not None and len(index) == 0):
        return PointCloud.empty()
    if index is None:
        pts, cols, conf = cloud.points, cloud.colors, cloud.confidence
    else:  # compact once: everything below runs on the kept points only
        pts = np.take(cloud.points, index, axis=0)
        cols = np.take(cloud.colors, index, axis=0)
        conf = np.take(cloud.confidence, index)
    if bounds is None:
        lo, hi = pts.min(axis=0).astype(np.float64), pts.max(axis=0).astype(np.float64)
    else:
        lo, hi = np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64)
    origin = (np.floor(lo / voxel_size) * voxel_size).astype(np.float32)
    ext = np.floor((hi - origin) / voxel_size).astype(np.int64) + 2  # +1 for float rounding at the top
    grid = np.subtract(pts, origin, dtype=np.float32)
    grid *= np.float32(1.0 / voxel_size)
    np.maximum(grid, 0, out=grid)  # float32 rounding at the lowest face
    cell = np.floor(grid)
    # Offsets inside the voxel, in [0, voxel_size): float32 sums of them stay accurate to ~1e-7 m.
    local = np.subtract(grid, cell, out=grid)
    local *= np.float32(voxel_size)
    n_keys = float(ext[0]) * float(ext[1]) * float(ext[2])
    key = None
    if n_keys < _MAX_PACKED:  # packed voxel key (i * ext_y + j) * ext_z + k, built column by column
        key = cell[:, 0].astype(np.int64)
        key *= int(ext[1])
        key += cell[:, 1].astype(np.int64)
        key *= int(ext[2])
        key += cell[:, 2].astype(np.int64)
    order, starts = _voxel_groups(key, n_keys, cell)
    tab = _weighted_table(local, cols, conf)
    del grid, local
    sums = _segment_sums(tab, order, starts)
    del tab
    wsum = sums[:, 6:7]
    if key is not None:  # voxel coordinates of each run, decoded from its packed key
        vk = key[order[starts]]
        ijk = np.empty((len(vk), 3), np.int64)
        ijk[:, 0], rest = np.divmod(vk, int(ext[1]) * int(ext[2]))
        ijk[:, 1], ijk[:, 2] = np.divmod(rest, int(ext[2]))
    else:
        ijk = cell[order[starts]].astype(np.int64)
    corner = ijk * voxel_size + origin.astype(np.float64)
    out_p = (corner + sums[:, 0:3] / wsum).astype(np.float32)
    out_c = np.clip(np.rint(sums[:, 3:6] / wsum), 0, 255).astype(np.uint8)
    out_f = np.where(wsum[:, 0] > 1e-6, wsum[:, 0], 0.0).astype(np.float32)
    return PointCloud(out_p, out_c, out_f)


@dataclass
class _CacheEntry:
    key: tuple
    source: np.ndarray  # the submap's own points array (held, so that ``is`` identifies it)
    points: np.ndarray  # (P, 3) float32 world
    lo: np.ndarray  # (3,) float64 bounds of points
    hi: np.ndarray
    keep: np.ndarray | None = None  # (P,) bool: the submap's points kept (finite, inside the world bound); None all


@dataclass
class AssemblyStats:
    """What the last ``assemble`` call did: submaps re-transformed and reused from the cache."""

    transformed: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    dropped: dict[str, int] = field(default_factory=dict)  # submap id -> points left out (non-finite, out of bounds)


def _world_entry(key: tuple, source: np.ndarray, p: np.ndarray, T: np.ndarray, scale: float) -> _CacheEntry:
    """One submap's points (P, 3) in the world frame, without the non-finite ones and those beyond
    ``MAX_WORLD_COORD_M`` (a stored submap with absurd intrinsics, pose or scale must not break the map)."""
    if not (np.isfinite(T).all() and np.isfinite(scale) and scale > 0):
        wp = np.zeros((0, 3), np.float32)
        keep: np.ndarray | None = np.zeros(len(p), bool)
    else:
        with np.errstate(over="ignore", invalid="ignore"):
            wp = transform_cloud(p, T, scale)
            ok = np.asarray(np.isfinite(wp).all(axis=1) & (np.abs(wp) <= MAX_WORLD_COORD_M).all(axis=1), bool)
        keep = None if bool(ok.all()) else ok
        if keep is not None:
            wp = wp[keep]
    if len(wp):
        lo, hi = wp.min(axis=0).astype(np.float64), wp.max(axis=0).astype(np.float64)
    else:
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    return _CacheEntry(key, source, wp, lo, hi, keep)


class GlobalMapAssembler:
    """Assembles the global map, caching each submap's world points keyed by (submap id, pose, scale,
    identity of its point array). Not thread-safe: one assembler per map, used under the map's lock.

    The cache holds one world-frame copy of every submap's points (12 bytes per point). Pass the
    same point arrays from call to call to benefit (a submap re-read from disk is a new array and is
    re-transformed); if a point array is modified in place, call ``invalidate(submap_id)``.
    """

    def __init__(self) -> None:
        self._cache: dict[str, _CacheEntry] = {}
        self.stats = AssemblyStats()
        self.bounds: tuple[np.ndarray, np.ndarray] | None = None  # of the last world_cloud (lo, hi)

    def invalidate(self, submap_id: str | None = None) -> None:
        """Forget one submap's cached world points (None: all)."""
        if submap_id is None:
            self._cache.clear()
        else:
            self._cache.pop(submap_id, None)

    def world_cloud(self, submaps: Mapping[str, HasPoints], poses: Mapping[str, np.ndarray],
                    scales: Mapping[str, float]) -> PointCloud:
        """The unfiltered union of the submaps in the world frame (submap order of ``submaps``)."""
        stats = AssemblyStats()
        pts, cols, confs, los, his = [], [], [], [], []
        for sid, sm in submaps.items():
            if sid not in poses or sid not in scales:
                raise InvalidInputError(f"submap {sid!r} has no pose or scale")
            p, c, f = _check_cloud(f"submap {sid!r}", sm)
            T = np.asarray(poses[sid], np.float64)
            key = (T.tobytes(), float(scales[sid]), p.shape)
            entry = self._cache.get(sid)
            if entry is None or entry.key != key or entry.source is not sm.points:
                entry = _world_entry(key, sm.points, p, T, float(scales[sid]))
                self._cache[sid] = entry
                stats.transformed.append(sid)
            else:
                stats.reused.append(sid)
            if entry.keep is not None:
                stats.dropped[sid] = int(len(entry.keep) - len(entry.points))
                c, f = c[entry.keep], f[entry.keep]
            pts.append(entry.points)
            los.append(entry.lo)
            his.append(entry.hi)
            cols.append(c)
            confs.append(f)
        for sid in set(self._cache) - set(submaps):
            del self._cache[sid]
        self.stats = stats
        self.bounds = (np.min(los, axis=0), np.max(his, axis=0)) if los else None
        if not pts:
            return PointCloud.empty()
        return PointCloud(np.concatenate(pts), np.concatenate(cols).astype(np.uint8, copy=False),
                          np.concatenate(confs).astype(np.float32, copy=False))

    def assemble(self, submaps: Mapping[str, HasPoints], poses: Mapping[str, np.ndarray],
                 scales: Mapping[str, float], *, confidence_percentile: float = 25.0,
                 voxel_size: float | None = 0.02) -> PointCloud:
        """Global map for the given current anchor poses (4, 4) and scales: union in the world frame,
        then the confidence filter (percentile of the non-zero confidences of the whole map), then
        voxel downsampling (``voxel_size`` metres; None: none)."""
        cloud = self.world_cloud(submaps, poses, scales)
        keep = confidence_mask(cloud.confidence, confidence_percentile)
        if voxel_size is not None:
            return voxel_downsample(cloud, voxel_size, keep=keep, bounds=self.bounds)
        if keep is None or keep.all():
            return cloud
        return PointCloud(cloud.points[keep], cloud.colors[keep], cloud.confidence[keep])
