"""One submap from a batch of posed frames: method steps 3-7 (depth, filter, matching, frame scales,
fusion, anchoring). Every stage can be switched off through ``MapConfig`` for the ablation."""

from __future__ import annotations

import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scarf_service.engine.config import MapConfig
from scarf_service.engine.consistency import dense_correspondences
from scarf_service.engine.denoise import denoise_depth
from scarf_service.engine.depth.base import DepthModel, DepthPrediction
from scarf_service.engine.depth_correction import DepthCorrection, fit_depth_correction
from scarf_service.engine.features import FeatureCache, feature_plan, frame_features
from scarf_service.engine.filtering import filter_depth
from scarf_service.engine.frame_scale import FrameScaleOptions, FrameScaleResult, PairMatches, optimize_frame_scales
from scarf_service.engine.fusion import fuse_frames
from scarf_service.engine.matching.base import Matcher
from scarf_service.engine.matching.pairs import select_pairs
from scarf_service.engine.matching.verify import verify_matches
from scarf_service.engine.resize import (
    processing_size,
    resize_confidence,
    resize_depth,
    resize_image,
    resize_intrinsics,
)
from scarf_service.engine.types import Frame, Submap
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.projection import sample_nearest
from scarf_service.geometry.se3 import invert_pose, relative_pose, rotation_angle, transform_points, validate_pose

OPEN_SCENE_SHARE = 0.5
"""A batch is an open scene when the selector's range filter would remove more than this share of its depth."""
DENSE_RETRANSFERS = 5
"""Most re-transfers of the dense correspondences at the solved scales (each then solved again)."""
DENSE_SETTLED_LOG = 3e-4
"""The scales have settled when no log-scale moved more than this in the last solve."""


@dataclass
class PreparedBatch:
    """Frames resized to the processing resolution.

    images: (N, h, w, 3) uint8. K: (N, 3, 3). T_world_cam: (N, 4, 4). depth/confidence: (N, h, w)
    float32 client measurements, or None when any frame lacks them.
    """

    keyframe_ids: list[str]
    images: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    depth: np.ndarray | None
    confidence: np.ndarray | None


@dataclass
class StageTimer:
    """Wall-clock seconds (``timings``) and CPU seconds of the calling thread (``cpu``, ``time.thread_time``:
    what one core spent, whatever else the machine runs) per named stage."""

    timings: dict[str, float] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str):  # type: ignore[no-untyped-def]
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            yield
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0
            self.cpu[name] = self.cpu.get(name, 0.0) + time.thread_time() - c0


def feature_grid(frames: Sequence[Frame], config: MapConfig) -> tuple[int, int]:
    """The processing grid ``(w, h)`` pixels that ``prepare_batch`` resizes ``frames`` to (the first frame's
    size at ``config.processing_resolution``): the grid their features are given at (extracted at
    ``engine.features.feature_plan`` of it)."""
    if not frames:
        raise InvalidInputError("no frames")
    H0, W0 = frames[0].image.shape[:2]
    return processing_size(W0, H0, config.processing_resolution)


def prepare_batch(frames: Sequence[Frame], processing_resolution: int) -> PreparedBatch:
    """Resize every frame to one processing grid (long side ``processing_resolution``, multiples of 14)."""
    if len(frames) < 2:
        raise InvalidInputError(f"a submap needs at least 2 frames, got {len(frames)}")
    H0, W0 = frames[0].image.shape[:2]
    w, h = processing_size(W0, H0, processing_resolution)
    images, Ks, Ts, depths, confs = [], [], [], [], []
    have_depth = all(f.depth is not None for f in frames)
    for f in frames:
        if f.image.ndim != 3 or f.image.shape[2] != 3 or f.image.dtype != np.uint8:
            raise InvalidInputError(f"keyframe {f.keyframe_id}: image must be (H, W, 3) uint8")
        Hf, Wf = f.image.shape[:2]
        images.append(resize_image(f.image, (w, h)))
        Ks.append(resize_intrinsics(f.K, (Wf, Hf), (w, h)))
        Ts.append(validate_pose(f.T_world_cam, f"keyframe {f.keyframe_id} T_world_cam"))
        if have_depth:
            assert f.depth is not None
            if f.depth.shape != (Hf, Wf):
                raise InvalidInputError(
                    f"keyframe {f.keyframe_id}: depth {f.depth.shape} does not match image {(Hf, Wf)}")
            depths.append(resize_depth(f.depth, (w, h)))
            c = f.confidence if f.confidence is not None else (f.depth > 0).astype(np.float32)
            confs.append(resize_confidence(c.astype(np.float32), (w, h)))
    return PreparedBatch(
        keyframe_ids=[f.keyframe_id for f in frames],
        images=np.stack(images),
        K=np.stack(Ks),
        T_world_cam=np.stack(Ts),
        depth=np.stack(depths).astype(np.float32) if have_depth else None,
        confidence=np.stack(confs).astype(np.float32) if have_depth else None,
    )


def predict_depth(batch: PreparedBatch, model: DepthModel, use_pose_input: bool = True) -> DepthPrediction:
    """Run the depth backend on a prepared batch. The poses always go to the backend: whether they condition
    the network is the backend's own ``use_pose_input`` (DA3 without pose input still fits its scale to them;
    MVS needs them)."""
    pred = model.predict(batch.images, batch.K, batch.T_world_cam, depth=batch.depth, confidence=batch.confidence)
    n, h, w = batch.images.shape[:3]
    if pred.depth.shape != (n, h, w):
        raise InvalidInputError(f"depth backend {model.name} returned {pred.depth.shape}, expected {(n, h, w)}")
    return pred


def scene_range_limit(d_max: float | None, depth: np.ndarray, config: MapConfig) -> float | None:
    """The range (m) within which a batch's depth is used for scale estimation: the selector's ``d_max`` (alpha
    times the keyframe spacing), unless it would remove most of what the batch sees: then
    ``config.scene_range_factor`` times the batch's median depth, at most ``config.d_max_cap``. (The map's points
    keep the selector's ``d_max``.)

    The spacing rule alone removes an open scene (buildings at 5-40 m seen from keyframes 0.3 m apart: d_max
    ~7 m) whole, matches included, so frame opt never runs. Indoors it stays as it is: widened there, the far
    walls' points (larger absolute depth errors) cost precision (measured). None stays None (no range filter).
    """
    if d_max is None:
        return None
    d = depth[(depth > 0) & np.isfinite(depth)]
    if d.size == 0 or np.mean(d > d_max) <= OPEN_SCENE_SHARE:
        return d_max
    return float(min(config.d_max_cap, max(d_max, config.scene_range_factor * float(np.median(d)))))


def dense_pair_matches(batch: PreparedBatch, depth: np.ndarray, valid: np.ndarray, config: MapConfig,
                       pairs: list[tuple[int, int]], timer: StageTimer | None = None) -> list[PairMatches]:
    """Dense geometric correspondences (``engine.consistency.dense_correspondences``) of ``pairs`` as
    ``PairMatches`` of kind "dense". With ``timer``, their cost also goes to its "dense_correspondences" stage
    (part of the "matching" and "frame_opt" stages that call this)."""
    if timer is None:
        timer = StageTimer()
    with timer.stage("dense_correspondences"):
        return [PairMatches(i=i, j=j, uv_i=uv_i.astype(np.float32), uv_j=uv_j.astype(np.float32), kind="dense")
                for i, j, uv_i, uv_j in dense_correspondences(depth, valid, batch.K, batch.T_world_cam, pairs,
                                                              max_per_pair=config.dense_per_pair)]


def _with_depth(uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(M,) bool: the pixels ``uv`` (M, 2) whose nearest pixel of ``depth`` (h, w) has a depth (> 0)."""
    d, inside = sample_nearest(depth, uv)
    return np.asarray(inside & (d > 0))


def match_batch(batch: PreparedBatch, depth: np.ndarray, valid: np.ndarray, matcher: Matcher | None,
                config: MapConfig, features: FeatureCache | None = None, timer: StageTimer | None = None
                ) -> tuple[list[PairMatches], dict]:
    """Pairs by frustum overlap; per pair the feature matches (``matcher``; pose-aware verification) and, with
    ``config.dense_correspondences``, geometric correspondences from the depth itself (frame i's depth
    transferred into frame j: no texture needed). ``features``: keyframe id -> features at this batch's grid
    (``engine.features``), reused where present and filled where extracted. -> matches per pair (sparse and
    dense pairs listed apart), counts (``features``: how many frames were extracted / reused). ``timer``: gets
    the sub-stages "features" (extraction) and "dense_correspondences"."""
    timer = timer or StageTimer()
    _, h, w = depth.shape
    masked = np.where(valid, depth, 0.0)
    med = np.array([float(np.median(d[d > 0])) if np.any(d > 0) else 0.0 for d in masked])
    stats: dict[str, Any] = {"pairs": 0, "raw": 0, "verified": 0, "dense": 0}
    has_depth = med > 0
    if has_depth.sum() < 2:
        return [], stats
    med = np.where(has_depth, med, np.median(med[has_depth]))
    pairs = [(i, j) for i, j in select_pairs(batch.K, batch.T_world_cam, (h, w), med,
                                              max_previous=config.max_pairs_per_frame)
             if has_depth[i] and has_depth[j]]
    out: list[PairMatches] = []
    stats["pairs"] = len(pairs)
    sparse_count = dict.fromkeys(pairs, 0)
    if matcher is not None:
        with timer.stage("features"):
            extract, _ = feature_plan(matcher, (w, h), config.feature_resolution)
            feats, use = frame_features(batch.keyframe_ids, batch.images, matcher, features, extract=extract)
        stats["features"] = use.summary()
        for i, j in pairs:
            m = matcher.match(feats[i], feats[j])
            stats["raw"] += len(m)
            if len(m) == 0:
                continue
            v, _ = verify_matches(m, batch.K[i], batch.K[j], batch.T_world_cam[i], batch.T_world_cam[j],
                                  masked[i], masked[j])
            stats["verified"] += len(v)
            # what frame opt can use: a match with a depth at both ends (the check passes a match without one)
            usable = _with_depth(v.uv_a, masked[i]) & _with_depth(v.uv_b, masked[j])
            sparse_count[(i, j)] = int(np.count_nonzero(usable))
            if len(v):
                out.append(PairMatches(i=i, j=j, uv_i=v.uv_a, uv_j=v.uv_b, weight=None))
    if config.dense_correspondences:
        # for frames whose texture gives too few feature matches: next to hundreds of feature matches, dense
        # correspondences made the relative scales worse (measured: GFM-corrupted room submaps 0.18-0.31 % ->
        # 0.28-0.38 % mean error; with a smooth tilt per frame, precision 0.71 -> 0.64), so they fill in for
        # weakly textured frames, they do not replace feature matches
        per_frame = np.zeros(len(depth), np.int64)
        for (i, j), c in sparse_count.items():
            per_frame[[i, j]] += c
        weak = [(i, j) for i, j in pairs if min(per_frame[i], per_frame[j]) < config.dense_min_sparse]
        dense = dense_pair_matches(batch, depth, valid, config, weak, timer)
        out += dense
        stats["dense"] = sum(len(p.uv_i) for p in dense)
        stats["dense_pairs"] = len(dense)
    return out, stats


def submap_summary(sm: Submap) -> dict:
    """What a submap's record says about it (the full diagnostics stay with the submap): depth source, range
    limit (m), the confidence threshold and the share of pixels it cut, per frame the solved scale, whether
    frame opt solved it (an unsolved frame keeps its depth source's own scale error) and its matches, the
    share of points fused."""
    d = sm.diagnostics
    fo = d.get("frame_opt") or {}
    flt = d.get("filter") or {}
    return {
        "depth_source": d.get("depth_source"), "frame_scales": sm.frame_scales.tolist(),
        "frame_opt": fo.get("reason"), "frames_solved": fo.get("solved", [False] * len(sm.keyframe_ids)),
        "frame_matches": fo.get("frame_matches"), "frame_opt_gain": fo.get("gain"),
        "d_max": d.get("d_max"), "confidence_filter": flt.get("mode"),
        "confidence_threshold": flt.get("threshold"), "confidence_cut_share": flt.get("cut_share"),
        "fused_fraction": (d.get("fusion") or {}).get("fused_fraction"),
        "cpu_seconds": {k: round(v, 4) for k, v in (d.get("cpu_seconds") or {}).items()},
        "features": (d.get("matching") or {}).get("features"),
        "denoise": d.get("denoise"),
        "depth_correction": _correction_summary(d.get("depth_correction")),
        "frame_resolve": {k: v for k, v in (d.get("frame_resolve") or {}).items() if k != "reason"} or None,
        "common_pinned": (d.get("frame_opt") or {}).get("common_pinned"),
    }


def _correction_summary(dc: dict | None) -> dict | None:
    """Per frame the fitted correction and whether it was accepted (``engine.depth_correction``), for the record."""
    if not dc:
        return None
    keys = ("mode", "reason", "applied", "basis", "coeffs", "log_scale", "shift", "inv_shift", "median_depth",
            "accepted", "per_frame_gain", "residual_before", "residual_after", "seconds", "common")
    return {k: dc.get(k) for k in keys}


def _frame_match_counts(pairs: Sequence[PairMatches], n: int) -> dict[str, list[int]]:
    """Matches touching each of the ``n`` frames, by kind ("sparse" features, "dense" depth transfers)."""
    out = {"sparse": [0] * n, "dense": [0] * n}
    for p in pairs:
        counts = out.setdefault(p.kind, [0] * n)
        counts[p.i] += len(p.uv_i)
        counts[p.j] += len(p.uv_i)
    return out


def apply_depth_correction(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                           scales: np.ndarray, config: MapConfig, diagnostics: dict,
                           matches: Sequence[PairMatches] = ()) -> tuple[np.ndarray, np.ndarray]:
    """The per-frame low-order depth correction (``engine.depth_correction``, ``config.depth_correction``) of depth
    ``(N, h, w)`` metres with the frame ``scales`` ``(N,)`` applied: -> (corrected depth, scales with each frame's
    accepted log-scale refinement folded in). The fit and what was accepted go to ``diagnostics["depth_correction"]``;
    the field without the scale is what ``stored_prediction`` undoes; ``matches`` the feature matches (``*_metric``
    modes fit the field common to the frames from them)."""
    fo = diagnostics.get("frame_opt") or {}
    # frame opt solved the submap and its baselines were long enough not to pin its common scale
    parallax_ok = bool(fo.get("applied") and fo.get("parallax") and not fo.get("common_pinned"))
    moved = float(np.mean(np.log(scales))) if len(scales) and np.all(scales > 0) else 0.0
    corr = fit_depth_correction(depth, valid, K, T_world_cam, config.depth_correction, matches=matches,
                                parallax_ok=parallax_ok, moved=moved)
    diagnostics["depth_correction"] = corr.summary()
    if not corr.applied:
        return depth, scales
    return corr.apply(depth), scales * np.exp(corr.log_scale)


def residual_gain(res: FrameScaleResult) -> float:
    """How much a frame-opt solve lowered the median match residual: ``1 - after / before`` (0 when undefined)."""
    before = float(res.residual_before.get("median", float("nan")))
    after = float(res.residual_after.get("median", float("nan")))
    return 1.0 - after / before if before > 0 and np.isfinite(after) else 0.0


def resolve_frame_scales(batch: PreparedBatch, depth: np.ndarray, valid: np.ndarray, K: np.ndarray,
                         sparse: list[PairMatches], dense_pairs: list[tuple[int, int]], options: FrameScaleOptions,
                         scales: np.ndarray, config: MapConfig, diagnostics: dict, timer: StageTimer | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Frame opt again on depth ``(N, h, w)`` metres that a depth correction changed (``valid`` ``(N, h, w)``):
    the first solve measured every frame's scale at its matched pixels, where the frame's tilt biased it, so
    on weakly textured frames (matches in one part of the image) the tilts became scale errors that the
    correction's gauge keeps. ``sparse``: the feature matches; ``dense_pairs``: pairs whose dense
    correspondences are transferred again with this depth. -> (depth, scales ``(N,)`` with the new solve's
    factors folded in), unchanged unless the solve lowers the median match residual (``frame_resolve`` in
    ``diagnostics`` says what happened)."""
    pm = sparse + dense_pair_matches(batch, depth, valid, config, dense_pairs, timer) if dense_pairs else sparse
    res = optimize_frame_scales(depth, valid, K, batch.T_world_cam, pm, options)
    gain = residual_gain(res)
    applied = bool(res.optimized.any()) and gain > 0.0
    diagnostics["frame_resolve"] = {"scales": res.scales.tolist(), "reason": res.reason, "gain": gain,
                                    "applied": applied,
                                    "common_pinned": res.diagnostics.get("common_pinned", [])}
    if not applied:
        return depth, scales
    s2 = np.asarray(res.scales, np.float64)
    return depth * s2[:, None, None].astype(np.float32), scales * s2


def build_submap(submap_id: str, frames: Sequence[Frame], config: MapConfig, depth_model: DepthModel | None,
                 matcher: Matcher | None, *, d_max: float | None = None,
                 prediction: DepthPrediction | None = None, features: FeatureCache | None = None) -> Submap:
    """Method steps 3-7 for one batch. ``prediction`` skips depth inference (it ran as its own job, or it is
    a submap's stored depth); without one, ``depth_model`` is required. ``features``: keyframe id -> its
    features at the processing grid (``engine.features.feature_signature`` of ``matcher`` and that grid);
    frames found there are not extracted again, the others are extracted and added to it.

    Returns a Submap whose points are in the anchor (middle) keyframe's camera frame.
    """
    timer = StageTimer()
    with timer.stage("prepare"):
        batch = prepare_batch(frames, config.processing_resolution)
    if prediction is None:
        if depth_model is None:
            raise InvalidInputError("build_submap needs a depth model or a depth prediction")
        with timer.stage("depth"):
            prediction = predict_depth(batch, depth_model, config.use_pose_input)
    depth = np.asarray(prediction.depth, np.float32)
    K = np.asarray(prediction.K, np.float64)
    # the scale estimation may see farther than the map keeps: in an open scene the selector's range filter
    # (alpha x keyframe spacing) removes every match, while the far points' absolute depth errors (several % of
    # 20-40 m) do not belong in the map (measured on the held-out street: widening the map's range as well
    # raised the mean error from 13.6 to 36 cm)
    d_match = scene_range_limit(d_max, depth, config)
    with timer.stage("filter"):
        filter_report: dict = {}
        pct = None if config.confidence_filter == "adaptive" else config.confidence_percentile
        valid_match = filter_depth(depth, prediction.confidence, percentile=pct,
                                   d_max=d_match, sky=prediction.sky, K=K, T_world_cam=batch.T_world_cam,
                                   report=filter_report, drop_speckles=config.speckle_filter)
        valid = valid_match if d_max is None or d_match == d_max else valid_match & (depth <= d_max)
    diagnostics: dict = {"depth": prediction.diagnostics, "d_max": d_max, "d_max_scale": d_match,
                         "filter": filter_report}
    n = len(frames)
    scales = np.ones(n)
    if config.frame_scale_opt and (matcher is not None or config.dense_correspondences):
        with timer.stage("matching"):
            pair_matches, mstats = match_batch(batch, depth, valid_match, matcher, config, features, timer)
        diagnostics["matching"] = mstats
        with timer.stage("frame_opt"):
            # The depth backends all deliver metric depth (uploaded sensor depth, MVS on the SLAM poses, DA3
            # aligned to the poses), so the depth anchors the absolute scale: baselines of a few cm cannot
            # (measured on 7-Scenes with SIFT matches). By default the mean log-scale of all frames is tied to
            # it (per-frame errors average out: 7-Scenes batch 6 precision 43.5 -> 60.5 %), not one frame as in
            # the authors' configuration ("middle").
            options = FrameScaleOptions.for_map(config, n)

            def solve(pm: list[PairMatches]) -> FrameScaleResult:
                return optimize_frame_scales(depth, valid_match, K, batch.T_world_cam, pm, options)

            res = solve(pair_matches)
            sparse = [p for p in pair_matches if p.kind != "dense"]
            for _ in range(DENSE_RETRANSFERS if len(sparse) < len(pair_matches) else 0):
                # A dense correspondence is where frame i's point lands in j with i's depth as it was; once the
                # scales move the point, its correspondence moves too. Transferred again with the solved scales
                # until they settle, it no longer ties a frame to its old scale (measured on a 6-frame orbit
                # with exact depth: one transfer at s = 1 left every scale 0.8 % small, then 0.25 %, ...).
                if not res.optimized.any():
                    break
                previous = res.scales
                rescaled = depth * previous[:, None, None].astype(np.float32)
                dense_pairs = [(p.i, p.j) for p in pair_matches if p.kind == "dense"]
                pair_matches = sparse + dense_pair_matches(batch, rescaled, valid_match, config, dense_pairs, timer)
                res = solve(pair_matches)
                if np.max(np.abs(np.log(res.scales / previous))) < DENSE_SETTLED_LOG:
                    break
        scales = np.asarray(res.scales, np.float64)
        gain = residual_gain(res)
        gated = bool(np.any(scales != 1.0)) and gain < config.frame_scale_min_gain
        if gated:
            # Model selection: depth that is already consistent (sensor depth; measured on 7-Scenes Kinect
            # frames: gain -0.13..0.07, against 0.36..0.73 with simulated GFM errors) keeps s = 1, so the
            # optimizer does not fit registration noise.
            scales = np.ones(n)
        diagnostics["frame_opt"] = {
            "scales": scales.tolist(), "reason": res.reason, "iterations": res.iterations,
            "n_matches": res.n_matches, "n_inliers": res.n_inliers,
            "residual_before": res.residual_before, "residual_after": res.residual_after,
            "gain": gain, "applied": not gated,
            "solved": [bool(x) and not gated for x in res.optimized],
            "frame_matches": _frame_match_counts(pair_matches, n),
            "common_pinned": res.diagnostics.get("common_pinned", []),
            "parallax": res.diagnostics.get("parallax", []),
        }
        depth = depth * scales[:, None, None].astype(np.float32)
        if config.depth_correction != "off":
            with timer.stage("depth_correction"):
                depth, scales = apply_depth_correction(depth, valid_match, K, batch.T_world_cam, scales, config,
                                                       diagnostics, sparse)
                valid = valid & (depth > 0)
            dc = diagnostics.get("depth_correction") or {}
            field_applied = bool(np.any(dc.get("coeffs") or [0.0]))  # not only a common scale (nothing to re-solve)
            if (config.frame_scale_resolve and dc.get("applied") and field_applied
                    and not np.any(dc.get("shift") or [0.0]) and not np.any(dc.get("inv_shift") or [0.0])
                    and not gated):
                with timer.stage("frame_resolve"):
                    dense_pairs = [(p.i, p.j) for p in pair_matches if p.kind == "dense"]
                    depth, scales = resolve_frame_scales(batch, depth, valid_match & (depth > 0), K, sparse,
                                                         dense_pairs, options, scales, config, diagnostics, timer)
    if config.denoise:
        # after frame opt and depth correction, on the depth the map gets: scale estimation and its model selection
        # see the depth as it came (measured: smoothed before frame opt, tilted depth with exact scales made the
        # frame-opt gain gate pass and fit the tilts as 2 % scale errors, rotation seed 0: 72.1 -> 64.3 %)
        with timer.stage("denoise"):
            dn = denoise_depth(depth, valid, radius=config.denoise_radius, min_noise=config.denoise_min_noise)
        diagnostics["denoise"] = dn.summary()
        if dn.applied.any():
            depth, valid = dn.depth, dn.valid
    conf = np.where(valid, prediction.confidence, 0.0).astype(np.float32)
    with timer.stage("fusion"):
        fused = fuse_frames(depth, valid, conf, batch.images, K, batch.T_world_cam,
                            threshold=config.fusion_depth_threshold, neighbours=config.fusion_neighbours,
                            enabled=config.point_fusion)
    diagnostics["fusion"] = {"n_input": fused.n_input, "n_points": len(fused.points),
                             "fused_fraction": fused.fused_fraction}
    diagnostics["cpu_seconds"] = dict(timer.cpu)
    anchor = n // 2
    T_world_anchor = batch.T_world_cam[anchor]
    points = transform_points(invert_pose(T_world_anchor), fused.points.astype(np.float64)).astype(np.float32)
    return Submap(
        submap_id=submap_id,
        keyframe_ids=list(batch.keyframe_ids),
        anchor_keyframe_id=batch.keyframe_ids[anchor],
        T_world_anchor=T_world_anchor,
        points=points,
        colors=fused.colors,
        confidence=fused.confidence.astype(np.float32),
        pixel_index=fused.pixel_index,
        depth=np.where(valid, depth, 0.0).astype(np.float32),
        depth_confidence=conf,
        K=K,
        T_world_cam=batch.T_world_cam,
        frame_scales=scales,
        session=frames[0].session,
        timings=timer.timings,
        diagnostics=diagnostics,
    )


def stored_prediction(sm: Submap) -> DepthPrediction:
    """The depth a submap was built from, as a prediction to build it again: its stored (filtered, denoised) depth
    with the frame scales undone, its confidence and intrinsics. Pixels the filter dropped stay dropped; denoised
    depth measures far below the denoise gate, so a rebuild does not smooth it again."""
    scales = np.asarray(sm.frame_scales, np.float64)
    stored = sm.depth
    dc = sm.diagnostics.get("depth_correction")
    if dc and dc.get("applied"):  # the correction's field (its scale part is in the frame scales)
        stored = DepthCorrection.from_summary(dc).undo(np.asarray(stored, np.float64))
    depth = np.where(stored > 0, stored / scales[:, None, None], 0.0).astype(np.float32)
    return DepthPrediction(depth=depth, confidence=np.where(depth > 0, sm.depth_confidence, 0.0).astype(np.float32),
                           K=np.asarray(sm.K, np.float64), diagnostics={"rebuilt_from": sm.submap_id})


def relative_pose_change(T_before: np.ndarray, T_now: np.ndarray, anchor: int) -> tuple[float, float]:
    """How much a batch's poses moved relative to its anchor frame: ``T_before``, ``T_now`` ``(N, 4, 4)``
    camera-to-world -> (largest change of a frame's position in the anchor frame (m), largest change of its
    rotation relative to the anchor (degrees)). A rigid move of the whole batch gives (0, 0)."""
    T_before = np.asarray(T_before, np.float64)
    T_now = np.asarray(T_now, np.float64)
    a = relative_pose(T_before[anchor], T_before)  # (N, 4, 4) T_anchor_cam before
    b = relative_pose(T_now[anchor], T_now)
    dt = float(np.max(np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)))
    dr = rotation_angle(np.swapaxes(a[:, :3, :3], -1, -2) @ b[:, :3, :3])
    return dt, float(np.degrees(np.max(dr)))


def needs_rebuild(sm: Submap, T_now: np.ndarray, config: MapConfig) -> bool:
    """Whether a trajectory update changed the submap's frames relative to each other enough that its frame
    scales and fusion should be solved again (``config.rebuild_min_translation`` m or
    ``config.rebuild_min_rotation_deg``); a rigid move of the batch only moves the submap."""
    dt, dr = relative_pose_change(sm.T_world_cam, T_now, sm.anchor_index)
    return dt > config.rebuild_min_translation or dr > config.rebuild_min_rotation_deg
