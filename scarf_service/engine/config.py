"""Per-map engine configuration (defaults from the ScaRF paper and its authors' configuration)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class MapConfig(BaseModel):
    """Everything the engine needs to know about how to map one map. Unknown keys are refused.

    Distances in metres, angles in degrees, times in seconds.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    batch_size: int = Field(6, ge=2, le=64, description="keyframes per submap")
    overlap: int = Field(1, ge=0, le=8, description="keyframes shared by consecutive submaps")
    depth_source: Literal["auto", "da3", "mvs", "uploaded"] = "auto"
    use_pose_input: bool = Field(True, description="condition the depth model on the SLAM poses")
    matcher: Literal["sift", "lightglue"] = "sift"
    feature_resolution: int = Field(
        336, ge=0, le=8192, description="long side (px) of the image SIFT features are extracted at where the "
                                        "processing grid is larger (keypoints come back at the processing grid; "
                                        "engine.features.extraction_size); 0: the processing grid. 336 at the "
                                        "504 grid: half the extraction CPU, precision on GFM-corrupted 7-Scenes no "
                                        "lower (docs/benchmarks.md, issue-12 cost)")
    keyframe_selection: Literal["adaptive", "fixed", "all"] = "adaptive"
    tau_t: float = Field(0.2, gt=0, le=100, description="translation threshold for a new keyframe (m)")
    tau_t_max: float = Field(1.0, gt=0, le=100, description="largest adaptive translation threshold (m)")
    tau_r_deg: float = Field(10.0, gt=0, le=180, description="view-angle threshold (deg)")
    tau_d: float = Field(20.0, gt=0, description="median depth that marks an open scene (m)")
    min_dt: float = Field(0.32, ge=0, le=60, description="minimum time between keyframes (s)")
    alpha: float = Field(20.0, gt=0, description="range filter d_max = alpha * tau_t")
    d_max_cap: float = Field(50.0, gt=0, description="upper bound of the range filter (m)")
    confidence_filter: Literal["adaptive", "percentile"] = Field(
        "adaptive", description="how the confidence threshold is chosen: 'adaptive' cuts only as deep as low "
                                "confidence marks depth that disagrees across views (nothing for an uninformative "
                                "confidence); 'percentile' cuts confidence_percentile of every submap (the paper)")
    confidence_percentile: float = Field(25.0, ge=0, lt=100, description="the cut of confidence_filter 'percentile'")
    speckle_filter: bool = Field(
        True, description="drop isolated depth values (a pixel that none of its neighbours agrees with within 5 %): "
                          "scattered gross errors that the confidence may not flag")
    denoise: bool = Field(
        True, description="measure each frame's per-pixel depth noise (second differences of inverse depth) and where "
                          "it is at least denoise_min_noise replace the depth by edge-preserving local plane fits in "
                          "inverse depth, dropping pixels far off them (engine.denoise): i.i.d. noise and unflagged "
                          "gross errors of a depth source; smooth depth is left as it is")
    denoise_min_noise: float = Field(
        0.003, gt=0, le=1, description="relative per-pixel noise from which a frame is denoised (0.3 %)")
    denoise_radius: int = Field(2, ge=1, le=8, description="half size of the plane-fit windows of denoise (pixels)")
    scene_range_factor: float = Field(
        3.0, ge=0, le=100, description="where the range filter would remove most of a batch's depth (an open scene), "
                                       "scale estimation uses depth up to this multiple of the batch's median "
                                       "depth (at most d_max_cap); the map keeps the range filter")
    dense_correspondences: bool = Field(
        True, description="frame-scale optimization also uses correspondences from the depth itself (each frame's "
                          "depth transferred into its pair frames): frames on weak texture get a scale too")
    dense_per_pair: int = Field(400, ge=10, le=20000, description="dense correspondences per frame pair")
    dense_min_sparse: int = Field(
        100, ge=0, le=100000, description="a frame with fewer verified feature matches with a depth at both "
                                          "ends than this (over all its pairs) gets dense correspondences with its "
                                          "pair frames (0: never; a large number: always)")
    fusion_depth_threshold: float = Field(0.05, gt=0, description="fusion correspondence threshold (m)")
    fusion_neighbours: int = Field(1, ge=1, le=8, description="previous frames each frame is fused into")
    max_pairs_per_frame: int = Field(5, ge=1, le=16, description="previous frames matched per frame")
    huber_k: float = Field(0.1, gt=0, description="robust kernel width of the scale residuals")
    frame_scale_opt: bool = True
    frame_scale_anchor: Literal["mean", "middle", "none"] = Field(
        "mean", description="how frame-scale optimization ties the absolute scale to the depth (metric depth "
                            "sources): the mean log-scale of the submap's frames (prior sigma/sqrt(n)), the middle "
                            "frame's scale alone (prior sigma), or not at all ('none'). Formerly a bool plus "
                            "frame_scale_anchor_mode; those are still read (true: the mode, false: 'none')")
    frame_scale_anchor_sigma: float = Field(
        0.05, gt=0, le=1, description="frame opt: log-scale error of one frame's depth that the anchor allows (the "
                                      "mean anchor holds a submap's mean log-scale with this / sqrt(frames)): how far "
                                      "the depth source's own scale is trusted against the baselines of the poses")
    frame_scale_translation_sigma: float = Field(
        0.02, gt=0, le=1, description="frame opt: uncertainty (m) of a frame pair's relative translation from the "
                                      "poses (a per-pair offset with this prior absorbs it): the absolute scale is "
                                      "set by a pair's baseline only as far as the baseline exceeds it")
    frame_scale_min_gain: float = Field(
        0.15, ge=0, lt=1, description="keep s = 1 unless the solved scales lower the median match residual by "
                                      "at least this fraction (consistent depth needs no correction)")
    frame_scale_pin_parallax: float = Field(
        0.05, ge=0, le=1, description="with the mean anchor: where no feature-match pair of a submap has a baseline of "
                                      "this fraction of its median match depth (a rotating camera), frame opt keeps "
                                      "the mean of the frames' log-scales at the depth's own and solves relative "
                                      "scales only (the baselines cannot fix the absolute scale there, and the "
                                      "depth's non-scale errors pull every scale down); 0: never")
    frame_scale_max_common: float | None = Field(
        None, gt=0, le=1, description="with the mean anchor: a frame-opt solution that moves the mean log-scale of "
                                      "a submap's frames by more than this is solved again with the mean held (the "
                                      "matches' depth error, e.g. all matches on one object, not the frames' "
                                      "scale); None (the default): no limit. Off by default: a depth source whose "
                                      "scale is off for a whole batch is then never corrected (measured: gfm_tilt "
                                      "x 1.08 in the room, 84 % precision without the limit, 39 % with 0.03)")
    frame_scale_resolve: bool = Field(
        True, description="after an accepted depth correction (a field without shift), solve the frame scales again "
                          "on the corrected depth (the first solve saw each frame's tilt at its matched pixels); "
                          "kept only where it lowers the median match residual")
    depth_correction: Literal["off", "tilt", "tilt_metric", "tilt_metric_grid", "tilt_shift", "quadratic",
                              "quadratic_shift", "grid"] = Field(
        "tilt_metric", description="after frame opt, a per-frame low-order depth field (engine.depth_correction): "
                                   "'tilt' exp(c + a x + b y), 'quadratic' adds x^2, y^2, xy, '*_shift' adds a depth "
                                   "shift; fitted from dense depth transfers with the poses, kept only where it "
                                   "explains the held-out transfer residual (per frame, on held-out pairs; not a field "
                                   "common to all frames); 'tilt_metric' (the default) also corrects the field common "
                                   "to the frames (scale and tilt) from the feature matches triangulated with the "
                                   "poses (gated on held-out match pairs), and where no frame needed a tilt the "
                                   "common scale alone (a depth source's shared scale error, corrected only where "
                                   "it is 3 uncertainties off, with a 0.5 % floor), with a common inverse-depth "
                                   "shift where the matches at different ranges ask for one (an affine error in "
                                   "disparity, gated the same way); 'tilt_metric_grid' is "
                                   "'tilt_metric' and, "
                                   "in a submap where that corrects nothing, a per-frame smooth field on a 5 x 4 grid "
                                   "of nodes ('grid', gated the same way: a warp beyond a tilt); 'off' keeps one "
                                   "scale per frame (measured in docs/benchmarks.md: the shift and quadratic modes are "
                                   "not better)")
    submap_scale_opt: bool = True
    submap_link_sigma: float | None = Field(
        0.05, gt=0, description="the most one overlap or loop link counts for in submap opt, as a measurement of "
                                "the log-scale ratio of its two submaps (None: one per correspondence)")
    submap_prior_sigma: float | None = Field(
        0.02, gt=0, description="uncertainty (log-scale) of a submap's own absolute scale, a prior toward s = 1 in "
                                "submap opt: the mean of its frames' metric depth (about 5 % per frame / sqrt(6)); "
                                "None: the paper's weak prior (sigma 1) and one anchor")
    submap_prior_huber: float | None = Field(
        1.0, gt=0, le=10, description="a heavy-tailed (Huber) submap prior: beyond this many submap_prior_sigma "
                                      "the prior's pull toward s = 1 stops growing, so a submap whose depth is "
                                      "off by more than the prior expects is corrected by its links (None: "
                                      "Gaussian); which priors, submap_prior_huber_where says (measured in "
                                      "docs/benchmarks.md)")
    submap_prior_huber_where: Literal["all", "agree"] = Field(
        "agree", description="which submap priors submap_prior_huber makes heavy-tailed: 'all', or 'agree': only "
                             "those of submaps that the Gaussian solve leaves beyond submap_prior_huber sigmas and "
                             "whose links agree among themselves about their scale (two links within 2 standard "
                             "errors; one link where its other submap's prior and other links agree) "
                             "(engine.submap_scale.huber_release; 'all' makes 4 held-out runs worse)")
    submap_link_solved_sigma: float = Field(
        0.01, gt=0, description="uncertainty (log-scale) of an overlap frame's scale in a submap whose frame opt "
                                "solved it; an unsolved one counts submap_link_sigma")
    submap_accept_gate: bool = Field(
        True, description="keep a submap-scale correction only where it lowers the residual of that submap's links")
    submap_fresh_start: bool = Field(
        True, description="every submap-opt window solves its submaps from s = 1 and keeps a move only against s = 1 "
                          "(submap_accept_gate), the submaps outside it at their current scales: the whole-map "
                          "solve at the end of a run is then one batch solve, whatever windows ran before; False: "
                          "from the current scales (a move an earlier, shorter window made can stick: "
                          "docs/benchmarks.md)")
    submap_metric_gate: bool = Field(
        False, description="in submap opt, hold a submap at its old scale where the solve moves it by less than its "
                           "own uncertainty (prior and links) and its depth, transferred between its own frames with "
                           "their SLAM poses, agrees significantly worse (2 standard errors over its frame pairs) at "
                           "the new scale; the others are solved again (engine.submap_gate). Off by default: on the "
                           "held-out table it fixes room heavy_tail seed 0 (80.3 -> 94.4 %) but the transfers are "
                           "biased on flat scenes and tilted or shifted depth (flat seeds 10-13 points lower, mean "
                           "lower; docs/benchmarks.md)")
    rebuild_on_update: bool = Field(
        True, description="after a trajectory update, build again (frame scales and fusion, from the stored depth) "
                          "the submaps whose frames moved relative to each other; the others only move rigidly")
    rebuild_min_translation: float = Field(0.005, gt=0, description="relative frame move that triggers it (m)")
    rebuild_min_rotation_deg: float = Field(0.2, gt=0, description="relative frame rotation that triggers it (deg)")
    point_fusion: bool = True
    processing_resolution: int = Field(504, ge=56, le=2016, description="long side in pixels (multiple of 14)")
    submap_overlap_points: int = Field(1000, ge=10, le=100000, description="correspondences per overlap")

    @model_validator(mode="before")
    @classmethod
    def _legacy_anchor(cls, data: Any) -> Any:
        """Stored maps and older clients: ``frame_scale_anchor`` true/false plus ``frame_scale_anchor_mode``
        ("mean" | "middle") become the one choice ``frame_scale_anchor`` ("mean" | "middle" | "none")."""
        if not isinstance(data, Mapping):
            return data
        anchor = data.get("frame_scale_anchor")
        if not isinstance(anchor, bool) and "frame_scale_anchor_mode" not in data:
            return data
        out = {k: v for k, v in data.items() if k != "frame_scale_anchor_mode"}
        mode = data.get("frame_scale_anchor_mode", "mean")
        if anchor is None or isinstance(anchor, bool):
            out["frame_scale_anchor"] = mode if anchor is None or anchor else "none"
        elif anchor != mode:
            raise ValueError(f"frame_scale_anchor {anchor!r} and the old frame_scale_anchor_mode {mode!r} disagree; "
                             "give frame_scale_anchor alone")
        return out

    @model_validator(mode="after")
    def _check(self) -> MapConfig:
        if self.overlap >= self.batch_size:
            raise ValueError(f"overlap ({self.overlap}) must be smaller than batch_size ({self.batch_size})")
        if self.tau_t_max < self.tau_t:
            raise ValueError(f"tau_t_max ({self.tau_t_max}) must be at least tau_t ({self.tau_t})")
        if self.processing_resolution % 14:
            raise ValueError(f"processing_resolution must be a multiple of 14, got {self.processing_resolution}")
        return self
