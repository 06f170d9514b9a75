"""Map-level jobs (method steps 8-9): submap-scale windows, trajectory updates, loop-closure edges.

Runs under a per-map lock (`{tenant}/{map_id}/optimize`) so map jobs of one map never overlap; every
run works from the current stored state (poses, scales, loop records), so it is idempotent and its
result does not depend on the order in which queued map jobs run.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable
from typing import Any

from scarf_service.engine.config import MapConfig
from scarf_service.engine.features import feature_plan, frame_features
from scarf_service.engine.loops import loop_link
from scarf_service.engine.matching.base import Matcher
from scarf_service.engine.resize import resize_image
from scarf_service.engine.submap_gate import metric_cost_provider
from scarf_service.engine.submap_scale import (
    SubmapLink,
    WindowKind,
    fresh_start,
    optimize_submap_scales,
    overlap_link,
    submap_priors,
    window_ids,
)
from scarf_service.engine.types import Submap
from scarf_service.jobs.features import KeyframeFeatures
from scarf_service.jobs.reads import MapReader, PoseOverrides
from scarf_service.storage.records import LoopState, MapState
from scarf_service.storage.repository import MapRepository

MatcherFactory = Callable[[str], Matcher]  # matcher name -> the process's matcher
LoopOutcome = tuple[int, LoopState, str | None, str]  # (loop index, new state, link key, reason)

log = logging.getLogger("scarf.map")


def _submap_of(state: MapState, keyframe_id: str) -> tuple[str, int] | None:
    """The done submap holding ``keyframe_id`` and its index there (the first where it is the anchor,
    else the latest one that contains it)."""
    best = None
    for sid in state.submap_order:
        rec = state.submaps[sid]
        if rec.state != "done" or keyframe_id not in rec.keyframe_ids:
            continue
        idx = rec.keyframe_ids.index(keyframe_id)
        if rec.anchor_keyframe_id == keyframe_id:
            return sid, idx
        best = (sid, idx)
    return best


def _resolve_loops(repo: MapRepository, reader: MapReader, matcher_for: MatcherFactory, tenant: str, map_id: str,
                   state: MapState, subs: dict[str, Submap], overrides: PoseOverrides,
                   config: MapConfig, features: KeyframeFeatures | None = None) -> list[LoopOutcome]:
    """Turn pending loop-closure pairs into stored loop links. Returns (index, state, link key, reason).
    The two frames are matched at their submaps' processing grid, with the features their submaps' builds
    extracted (``features``; extracted and kept there when missing)."""
    out: list[LoopOutcome] = []
    pending = [(i, lc) for i, lc in enumerate(state.loop_closures) if lc.state == "pending"]
    if not pending:
        return out
    matcher = matcher_for(config.matcher)
    for i, lc in pending:
        fa = _submap_of(state, lc.a)
        fb = _submap_of(state, lc.b)
        if fa is None or fb is None:
            continue  # a frame's submap is not built yet: retried at the next map job
        (sa, ia), (sb, ib) = fa, fb
        if sa == sb:
            out.append((i, "rejected", None, f"both frames are in submap {sa}"))
            continue
        rec_a = repo.get_keyframe(tenant, map_id, lc.a)
        rec_b = repo.get_keyframe(tenant, map_id, lc.b)
        fr_a = reader.load_frame(tenant, map_id, rec_a, overrides)
        fr_b = reader.load_frame(tenant, map_id, rec_b, overrides)
        feats = []
        for kf, fr, sub in ((lc.a, fr_a, subs[sa]), (lc.b, fr_b, subs[sb])):
            h, w = sub.pixel_index.shape[1:]
            image = resize_image(fr.image, (w, h))
            at, sig = feature_plan(matcher, (w, h), config.feature_resolution)
            cache = features.load(tenant, map_id, [kf], sig) if features is not None else {}
            known = dict(cache)
            (f,), _ = frame_features([kf], image[None], matcher, cache, extract=at)
            if features is not None:
                features.save(tenant, map_id, cache, sig, skip=list(known))
            feats.append((image, f))
        (img_a, f_a), (img_b, f_b) = feats
        link, why = loop_link(subs[sa], ia, subs[sb], ib, img_a, img_b, fr_a.T_world_cam,
                              fr_b.T_world_cam, matcher, scale_a=state.submaps[sa].scale,
                              scale_b=state.submaps[sb].scale, features_a=f_a, features_b=f_b)
        if link is None:
            out.append((i, "rejected", None, why))
            continue
        key = f"loop-{lc.a}-{lc.b}"
        repo.put_link(tenant, map_id, key, link.a, link.b, link.p_a, link.p_b, link.info)
        out.append((i, "linked", key, why))
    return out


def optimize_map(repo: MapRepository, reader: MapReader, matcher_for: MatcherFactory, tenant: str, map_id: str,
                 window: WindowKind, features: KeyframeFeatures | None = None) -> dict[str, Any]:
    """One map job: resolve pending loop closures, then optimize the submap scales of ``window``
    ("latest3" | "latest10" | "all") with overlap links along each session's chain plus all loop links.
    Returns the summary published as the ``map`` event."""
    config = MapConfig(**repo.get_map(tenant, map_id).config)
    with repo.storage.lock(f"{tenant}/{map_id}/optimize"):
        state = repo.get_state(tenant, map_id)
        overrides = repo.get_pose_overrides(tenant, map_id)
        done = [s for s in state.submap_order if state.submaps[s].state == "done"]
        subs = {s: reader.submap(tenant, map_id, s, state.submaps[s].version) for s in done}
        loops = _resolve_loops(repo, reader, matcher_for, tenant, map_id, state, subs, overrides, config, features)
        if loops:
            window = "all"
        links: list[SubmapLink] = []
        chains: dict[str, list[str]] = {}
        for s in done:
            chains.setdefault(state.submaps[s].session, []).append(s)
        ids = window_ids(done, window) if len(done) >= 2 else list(done)
        want = set(ids)
        for chain in chains.values():
            for a, b in itertools.pairwise(chain):
                if (a in want or b in want) and set(subs[a].keyframe_ids) & set(subs[b].keyframe_ids):
                    link = overlap_link(subs[a], subs[b], max_points=config.submap_overlap_points,
                                        solved_sigma=config.submap_link_solved_sigma,
                                        unsolved_sigma=config.submap_link_sigma)
                    if link is not None:
                        links.append(link)
        linked_keys = [lc.link_key for lc in state.loop_closures if lc.state == "linked" and lc.link_key]
        linked_keys += [k for _, st, k, _ in loops if st == "linked" and k]
        for key in dict.fromkeys(linked_keys):
            a, b, p_a, p_b, info = repo.get_link(tenant, map_id, key)
            if a in subs and b in subs:
                links.append(SubmapLink(a, b, p_a, p_b, kind="loop", info=info))
        poses = {s: reader.anchor_pose(tenant, map_id, subs[s], overrides) for s in done}
        scales = {s: state.submaps[s].scale for s in done}
        res = None
        if config.submap_scale_opt and links:
            priors = submap_priors(subs, config)
            start = fresh_start(scales, ids, priors) if config.submap_fresh_start else scales
            res = optimize_submap_scales(poses, start, links, window=ids, huber_k=config.huber_k,
                                         link_sigma=config.submap_link_sigma, prior_sigmas=priors,
                                         accept_gate=config.submap_accept_gate,
                                         metric_cost=metric_cost_provider(subs) if config.submap_metric_gate else None,
                                         prior_huber=config.submap_prior_huber,
                                         prior_huber_where=config.submap_prior_huber_where)
        with repo.map_lock(tenant, map_id):
            st = repo.get_state(tenant, map_id)
            for i, s_, link_key, why in loops:
                if i < len(st.loop_closures):
                    st.loop_closures[i].state = s_
                    st.loop_closures[i].link_key = link_key
                    st.loop_closures[i].reason = why
            if res is not None:
                # a solve that moved nothing (rejected, no links) keeps the current scales, not fresh_start's
                for s, v in (res.scales if res.optimized else {}).items():
                    if s in st.submaps and abs(st.submaps[s].scale - v) > 1e-12:
                        st.submaps[s].scale = float(v)
                st.scales_version += 1
                st.map_version += 1
            repo.put_state(tenant, map_id, st)
            version = st.map_version
    summary = {"map_version": version, "window": window, "links": len(links),
               "loops": [{"a": state.loop_closures[i].a, "b": state.loop_closures[i].b, "state": s_, "reason": w}
                         for i, s_, _, w in loops],
               "optimized": res.optimized if res else [], "reason": res.reason if res else "no links"}
    log.info("map optimized", extra={"map_id": map_id, "window": window, "links": len(links)})
    return summary

