"""Adaptive mapping-keyframe selection over a stream of posed candidate frames (method step 1).

A candidate frame is kept when at least ``min_dt`` seconds passed since the last kept keyframe and
it moved far enough from it: translation >= ``tau_t`` (metres) or view-direction angle >= ``tau_R``
(degrees, the angle between the two optical axes). ``tau_t`` adapts per batch (``adaptive`` mode):
after a batch whose last frame shows an open scene (median depth > ``tau_d`` or a large sky fraction)
it grows by ``TAU_T_GROWTH`` up to ``tau_t_max``; after a near-field batch it returns to the base
``tau_t``. The range filter is ``d_max = min(alpha * max(median keyframe spacing, tau_t), d_max_cap)``.

Poses are camera-to-world ``T_world_cam`` (4, 4), OpenCV axes, metres; timestamps in seconds.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from scarf_service.engine.config import MapConfig
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.se3 import validate_pose

TAU_T_GROWTH = 2.0
"""Factor by which ``tau_t`` grows after each open-scene batch (capped at ``tau_t_max``)."""
SKY_OPEN_FRACTION = 0.3
"""Sky fraction of the last frame of a batch at or above which the scene counts as open."""
SPACING_WINDOW = 10
"""Number of most recent keyframe spacings whose median enters ``d_max``."""
STATE_VERSION = 1


@dataclass
class KeyframeDecision:
    """The outcome for one candidate frame.

    selected: whether it became a keyframe. reason: human-readable why. tau_t: the translation
    threshold in force (m). d_max: the range filter in force after this decision (m).
    """

    selected: bool
    reason: str
    tau_t: float
    d_max: float


def view_angle_deg(T_world_a: np.ndarray, T_world_b: np.ndarray) -> float:
    """Angle in degrees between the optical axes (camera +z in world) of two poses (4, 4)."""
    za = np.asarray(T_world_a, np.float64)[:3, 2]
    zb = np.asarray(T_world_b, np.float64)[:3, 2]
    c = float(np.dot(za, zb) / (np.linalg.norm(za) * np.linalg.norm(zb)))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


class KeyframeSelector:
    """Stateful keyframe selector for one map (see the module docstring for the rules).

    The state (last keyframe, adapted ``tau_t``, recent spacings) survives uploads through
    :meth:`state_dict` / :meth:`from_state`.
    """

    def __init__(self, config: MapConfig) -> None:
        self.config = config
        self._tau_t = float(config.tau_t)
        self._last_timestamp: float | None = None
        self._last_pose: np.ndarray | None = None
        self._spacings: deque[float] = deque(maxlen=SPACING_WINDOW)
        self.n_candidates = 0
        self.n_selected = 0

    # ------------------------------------------------------------------ thresholds
    @property
    def tau_t(self) -> float:
        """Translation threshold (m) in force for the current batch."""
        return self._tau_t

    @property
    def d_max(self) -> float:
        """Range filter (m): ``min(alpha * max(median recent keyframe spacing, tau_t), d_max_cap)``."""
        spacing = float(np.median(np.asarray(self._spacings))) if self._spacings else 0.0
        return float(min(self.config.alpha * max(spacing, self._tau_t), self.config.d_max_cap))

    # ------------------------------------------------------------------ decisions
    def _decision(self, selected: bool, reason: str) -> KeyframeDecision:
        return KeyframeDecision(selected, reason, self._tau_t, self.d_max)

    def _keep(self, timestamp: float, T: np.ndarray, translation: float | None, reason: str
              ) -> KeyframeDecision:
        if translation is not None:
            self._spacings.append(translation)
        self._last_timestamp = timestamp
        self._last_pose = T.copy()
        self.n_selected += 1
        return self._decision(True, reason)

    def decide(self, timestamp: float, T_world_cam: np.ndarray) -> KeyframeDecision:
        """Decide whether the candidate at ``timestamp`` (s) with pose ``T_world_cam`` (4, 4) is a keyframe.

        A kept frame becomes the reference of the next decisions. A timestamp earlier than the last
        keyframe's is refused (``selected=False``, the reason says so) and changes nothing.
        Raises ``GeometryError`` on an invalid pose, ``InvalidInputError`` on a non-finite timestamp.
        """
        T = validate_pose(T_world_cam)
        if T.shape != (4, 4):
            raise InvalidInputError(f"T_world_cam must be one (4, 4) pose, got shape {T.shape}")
        try:
            t = float(timestamp)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"timestamp must be a number of seconds, got {timestamp!r}") from exc
        if not math.isfinite(t):
            raise InvalidInputError(f"timestamp must be finite, got {timestamp!r}")
        self.n_candidates += 1
        cfg = self.config
        if self._last_pose is None or self._last_timestamp is None:
            return self._keep(t, T, None, "first frame")
        dt = t - self._last_timestamp
        if dt < 0:
            return self._decision(False, f"refused: timestamp {t:.3f} s is earlier than the last "
                                         f"keyframe's {self._last_timestamp:.3f} s (a session's clock only runs "
                                         "forward: to restart it, upload under a new session name)")
        translation = float(np.linalg.norm(T[:3, 3] - self._last_pose[:3, 3]))
        angle = view_angle_deg(self._last_pose, T)
        if cfg.keyframe_selection == "all":
            return self._keep(t, T, translation, "mode 'all': every frame is kept")
        if dt < cfg.min_dt:
            return self._decision(False, f"dt {dt:.2f} s < min_dt {cfg.min_dt:.2f} s")
        if translation >= self._tau_t:
            reason = f"translation {translation:.2f} m >= tau_t {self._tau_t:.2f} m"
            return self._keep(t, T, translation, reason)
        if angle >= cfg.tau_r_deg:
            return self._keep(t, T, translation, f"rotation {angle:.1f} deg >= {cfg.tau_r_deg:.1f} deg")
        return self._decision(False,
                              f"below thresholds: translation {translation:.2f} m, rotation {angle:.1f} deg")

    def observe_batch(self, median_depth_last_frame: float, sky_fraction: float = 0.0) -> None:
        """Adapt ``tau_t`` for the next batch from the last frame of the batch just built.

        median_depth_last_frame: median valid depth (m) of that frame; ``inf`` counts as open, NaN
        (no valid depth) leaves ``tau_t`` unchanged. sky_fraction: share of its pixels that are sky,
        in [0, 1]. Only ``adaptive`` mode changes ``tau_t``.
        """
        d = float(median_depth_last_frame)
        s = float(sky_fraction)
        if d < 0:
            raise InvalidInputError(f"median_depth_last_frame must be >= 0, got {d}")
        if not (0.0 <= s <= 1.0):
            raise InvalidInputError(f"sky_fraction must be in [0, 1], got {sky_fraction!r}")
        if self.config.keyframe_selection != "adaptive":
            return
        is_open = (not math.isnan(d) and d > self.config.tau_d) or s >= SKY_OPEN_FRACTION
        if is_open:
            self._tau_t = float(min(self._tau_t * TAU_T_GROWTH, self.config.tau_t_max))
        elif not math.isnan(d):
            self._tau_t = float(self.config.tau_t)

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        """JSON-serializable state (plain floats, ints and lists)."""
        return {
            "version": STATE_VERSION,
            "tau_t": self._tau_t,
            "last_timestamp": self._last_timestamp,
            "last_pose": None if self._last_pose is None else self._last_pose.reshape(-1).tolist(),
            "spacings": list(self._spacings),
            "n_candidates": self.n_candidates,
            "n_selected": self.n_selected,
        }

    @classmethod
    def from_state(cls, config: MapConfig, state: dict) -> KeyframeSelector:
        """Rebuild a selector from :meth:`state_dict` output. Raises ``InvalidInputError`` if malformed."""
        sel = cls(config)
        try:
            if int(state.get("version", STATE_VERSION)) != STATE_VERSION:
                raise InvalidInputError(
                    f"unsupported keyframe selector state version {state.get('version')!r}")
            tau_t = float(state["tau_t"])
            if not math.isfinite(tau_t):
                raise InvalidInputError(f"keyframe selector state tau_t must be finite, got {tau_t}")
            # a config change between uploads wins: clip to its range, base value outside adaptive mode
            if config.keyframe_selection == "adaptive":
                sel._tau_t = float(min(max(tau_t, config.tau_t), config.tau_t_max))
            ts = state.get("last_timestamp")
            pose = state.get("last_pose")
            if (ts is None) != (pose is None):
                raise InvalidInputError(
                    "keyframe selector state needs both last_timestamp and last_pose, or neither")
            if pose is not None and ts is not None:  # (both or neither, checked above)
                pose_arr = np.asarray(pose, np.float64).reshape(4, 4)
                sel._last_pose = validate_pose(pose_arr, name="state last_pose")
                sel._last_timestamp = float(ts)
            sel._spacings.extend(float(x) for x in state.get("spacings", []))
            sel.n_candidates = int(state.get("n_candidates", 0))
            sel.n_selected = int(state.get("n_selected", 0))
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, InvalidInputError):
                raise
            raise InvalidInputError(f"malformed keyframe selector state: {exc}") from exc
        return sel
