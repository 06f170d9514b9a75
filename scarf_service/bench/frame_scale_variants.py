"""Research formulations of frame-scale optimization, measured against the production residual.

``engine.frame_scale`` solves with the depth-relative residual (``RELATIVE``). The alternatives studied on
the way there plug into the same solver as a ``ResidualModel`` (``FrameScaleOptions.residual``), with
``X_i = pi^-1(u_i, D_i(u_i); K_i)``, ``A = R_i X_i``, ``B = R_j X_j`` and ``dt = t_i - t_j``:

- ``WORLD3D`` (the paper): ``r = s_i A - s_j B + dt`` in metres. With equal scales and depth noise ``n``
  it is ``(1 - s) dt + s n``: noise comparable to the baseline pulls ``s`` toward 0 (measured:
  ``tests/engine/test_frame_scale.py``, ``bench.stages.compare_formulations``).
- ``LOGDEPTH``: log-depth consistency after transfer, both ways:
  ``log z_j(s_i X_i transferred into j) - log(s_j d_j)`` and the same from j into i.

Neither uses the per-pair translation offsets (for the paper's metres they would absorb the baseline term,
its only defence against collapse).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from scarf_service.engine.frame_scale import (
    RELATIVE,
    FrameScaleOptions,
    MatchSet,
    ResidualModel,
    match_scales,
    world_residuals,
)
from scarf_service.errors import InvalidInputError

MIN_TRANSFER_Z = 1e-3  # metres; transferred depths below this are clamped (logdepth)


def world3d_residuals(ms: MatchSet, a: np.ndarray, jacobians: bool = True
                      ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The paper's residual ``(3, M)`` (m, world) at log-scales ``a`` (N,), and its derivatives with respect
    to a_I and a_J (each ``(3, M)``) when ``jacobians``."""
    if not jacobians:
        return world_residuals(ms, a), None, None
    sI, sJ = match_scales(ms, a)
    sA = sI * ms.A
    sB = sJ * ms.B
    r = sA - sB
    r += ms.dt
    return r, sA, -sB


def logdepth_residuals(ms: MatchSet, a: np.ndarray, jacobians: bool = True
                       ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Log-depth consistency ``(2, M)`` at log-scales ``a`` (N,): row 0 the z-depth of frame I's scaled point
    in frame J against J's scaled depth, row 1 the reverse (log ratios); with ``jacobians`` the derivatives
    with respect to a_I and a_J (each ``(2, M)``)."""
    sI, sJ = match_scales(ms, a)
    aI = np.einsum("km,km->m", ms.zJ, ms.A)  # optical axis of J . R_I X_I
    bI = np.einsum("km,km->m", ms.zJ, ms.dt)
    aJ = np.einsum("km,km->m", ms.zI, ms.B)
    bJ = -np.einsum("km,km->m", ms.zI, ms.dt)
    zIJ = np.maximum(sI * aI + bI, MIN_TRANSFER_Z)
    zJI = np.maximum(sJ * aJ + bJ, MIN_TRANSFER_Z)
    r = np.stack([np.log(zIJ / (sJ * ms.dJ)), np.log(zJI / (sI * ms.dI))])
    if not jacobians:
        return r, None, None
    gI = sI * aI / zIJ
    gJ = sJ * aJ / zJI
    minus = -np.ones_like(gI)
    return r, np.stack([gI, minus]), np.stack([minus, gJ])


WORLD3D = ResidualModel("world3d", "m", 0.05, False, world3d_residuals)
LOGDEPTH = ResidualModel("logdepth", "log", 0.02, False, logdepth_residuals)
#: Every formulation by name (the production one included).
FORMULATIONS: dict[str, ResidualModel] = {m.name: m for m in (RELATIVE, WORLD3D, LOGDEPTH)}


def residual_model(name: str) -> ResidualModel:
    """The formulation called ``name`` ("relative", "world3d", "logdepth")."""
    if name not in FORMULATIONS:
        raise InvalidInputError(f"formulation must be one of {list(FORMULATIONS)}, got {name!r}")
    return FORMULATIONS[name]


def frame_scale_options(formulation: str = "relative", *, mean_anchor: bool = False, **kw: Any
                        ) -> FrameScaleOptions:
    """``FrameScaleOptions`` for ``formulation`` with the benchmarks' keyword names: ``mean_anchor=True``
    means ``anchor="mean"``; the rest are ``FrameScaleOptions`` fields."""
    if mean_anchor:
        if kw.get("anchor") is not None:
            raise InvalidInputError("give either anchor (one frame) or mean_anchor (all frames), not both")
        kw["anchor"] = "mean"
    return FrameScaleOptions(residual=residual_model(formulation), **kw)
