// The scarf map viewer: the map list, one map's fused point cloud (or its submaps), the trajectory and the
// keyframe frusta, kept current by the map's event stream. WebGL2 through gl.js; nothing is fetched from
// anywhere but this server.

import { LineBuffer, PointBuffer, Renderer, mat4, quatToRows, vec3 } from "/viewer/gl.js";
import { parsePly, quantile } from "/viewer/ply.js";
import { EventStream } from "/viewer/sse.js";

const $ = (id) => document.getElementById(id);

const FOV_Y = 50 * Math.PI / 180;
const PITCH_LIMIT = 89 * Math.PI / 180; // the orbit never passes over the pole (no flip)
const ORBIT_RAD_PER_PX = 0.006;
const ZOOM_PER_WHEEL_UNIT = 0.0015;
const COARSE_VOXEL_M = 0.08; // the first load of a map: a quick overview, then the chosen detail
const MOVING_POINTS = 1500000; // while the view moves, every k-th point so that at most this many are drawn
const MAX_MOVING_STEP = 1024;
const MOVING_FRAME_MS = [15, 40]; // ... and k doubles while frames come slower than 40 ms apart, halves below 15
const SETTLE_MS = 200; // the full cloud is drawn again this long after the last input
const REFETCH_DEBOUNCE_MS = 250; // events within this long share one re-fetch
const MAP_LIST_REFRESH_MS = 10000;
const STATE_COLORS = {
  pending: [0.55, 0.55, 0.55], processing: [0.95, 0.7, 0.15], done: [0.25, 0.85, 0.5], failed: [1, 0.3, 0.3],
  batching: [0.45, 0.7, 1.0], // a selected keyframe whose batch is still filling (no submap yet)
};
const TRAJECTORY_COLOR = [1, 0.35, 0.85];
const FRUSTUM_ASPECT = 4 / 3;

const state = {
  mapId: null, status: null, submaps: [], trajectory: null, stream: null, streamState: "idle",
  cloud: null, // {buffer, sample, center, radius, version, voxel, etag}
  submapClouds: new Map(), // submap id -> {buffer, etag, sample}
  lines: null, lineInfo: { trajectoryVertices: 0, frusta: 0 },
  up: [0, -1, 0], upFromTrajectory: false, confRange: [0, 1], heightRange: [0, 1],
  fitted: false, userMoved: false,
  counters: { events: 0, eventTypes: {}, lastEventId: null, plyDownloads: 0, plyNotModified: 0, plyRequests: 0,
    submapDownloads: 0, trajectoryLoads: 0, mapListLoads: 0, frames: 0 },
  lastFrame: { ms: 0, pointsDrawn: 0, lineVertices: 0, step: 1 },
  errors: [],
};

function reportError(where, e) {
  const msg = `${where}: ${e && e.message ? e.message : e}`;
  state.errors.push(msg);
  console.error(msg);
  $("error").textContent = msg;
}

function headers() {
  const k = $("key").value.trim();
  return k ? { Authorization: `Bearer ${k}` } : {};
}

async function getJson(path) {
  const r = await fetch(path, { headers: headers(), cache: "no-store" });
  if (!r.ok) throw new Error(`${path}: HTTP ${r.status}`);
  return { body: await r.json(), res: r };
}

// -- camera --------------------------------------------------------------------------------------------

class OrbitCamera {
  constructor() {
    this.target = [0, 0, 0];
    this.distance = 5;
    this.yaw = 0;
    this.pitch = 0.6;
    this.setUp([0, -1, 0]);
  }

  /** The world's up axis; the orbit's yaw turns about it and its pitch is measured from its plane. */
  setUp(up) {
    this.up = vec3.normalize(up);
    const helper = Math.abs(this.up[0]) < 0.9 ? [1, 0, 0] : [0, 0, 1];
    this.e1 = vec3.normalize(vec3.cross(this.up, helper));
    this.e2 = vec3.cross(this.up, this.e1);
  }

  /** Unit vector from the target to the eye. */
  back() {
    const cp = Math.cos(this.pitch);
    return vec3.add(vec3.add(vec3.scale(this.e1, cp * Math.cos(this.yaw)), vec3.scale(this.e2, cp * Math.sin(this.yaw))),
      vec3.scale(this.up, Math.sin(this.pitch)));
  }

  eye() { return vec3.add(this.target, vec3.scale(this.back(), this.distance)); }

  /** Look at ``center`` from far enough to frame ``radius``, from behind a camera looking along ``forward``. */
  frame(center, radius, forward) {
    this.target = center.slice();
    this.distance = 1.2 * radius / Math.sin(FOV_Y / 2);
    if (forward) {
      const f = vec3.scale(forward, -1);
      this.yaw = Math.atan2(vec3.dot(f, this.e2), vec3.dot(f, this.e1));
    }
    this.pitch = 0.6;
  }

  orbit(dx, dy) {
    this.yaw -= dx * ORBIT_RAD_PER_PX;
    this.pitch = Math.max(-PITCH_LIMIT, Math.min(PITCH_LIMIT, this.pitch + dy * ORBIT_RAD_PER_PX));
  }

  /** Move the target in the view plane so that what is at the target's depth follows the pointer. */
  pan(dx, dy, viewportHeightPx) {
    const f = vec3.scale(this.back(), -1);
    const right = vec3.normalize(vec3.cross(f, this.up));
    const screenUp = vec3.cross(right, f);
    const metresPerPx = 2 * this.distance * Math.tan(FOV_Y / 2) / Math.max(1, viewportHeightPx);
    this.target = vec3.add(this.target, vec3.add(vec3.scale(right, -dx * metresPerPx), vec3.scale(screenUp, dy * metresPerPx)));
  }

  zoom(factor) { this.distance = Math.max(1e-3, Math.min(1e5, this.distance * factor)); }

  mvp(aspect, sceneRadius) {
    const near = Math.max(1e-3, this.distance * 0.01);
    const far = this.distance + 20 * Math.max(sceneRadius, this.distance);
    return mat4.multiply(mat4.perspective(FOV_Y, aspect, near, far), mat4.lookAt(this.eye(), this.target, this.up));
  }

  pose() {
    return { target: this.target.slice(), eye: this.eye(), yaw: this.yaw, pitch: this.pitch, distance: this.distance };
  }
}

// -- drawing -------------------------------------------------------------------------------------------

let renderer = null;
const camera = new OrbitCamera();
let renderQueued = false, lastInput = 0, settleTimer = null;
let adaptiveStep = 1, lastMovingFrameAt = 0;

function requestRender() {
  if (renderQueued || !renderer) return;
  renderQueued = true;
  requestAnimationFrame((now) => {
    renderQueued = false;
    adaptStep(now);
    render();
  });
}

/** While the view moves, frames that come slowly thin the cloud further (up to the stride limit). */
function adaptStep(now) {
  const moving = performance.now() - lastInput < SETTLE_MS;
  if (!moving) { lastMovingFrameAt = 0; return; }
  const interval = lastMovingFrameAt ? now - lastMovingFrameAt : 0;
  lastMovingFrameAt = now;
  if (interval > MOVING_FRAME_MS[1]) adaptiveStep = Math.min(MAX_MOVING_STEP, adaptiveStep * 2);
  else if (interval && interval < MOVING_FRAME_MS[0]) adaptiveStep = Math.max(1, adaptiveStep / 2);
}

function inputHappened() {
  lastInput = performance.now();
  state.userMoved = true;
  clearTimeout(settleTimer);
  settleTimer = setTimeout(requestRender, SETTLE_MS + 10);
  requestRender();
}

function pointDraws() {
  const mode = $("color").value;
  if (mode === "submap") {
    return state.submaps.map((s, i) => ({ cloud: state.submapClouds.get(s.submap_id), flat: submapColor(i) }))
      .filter((d) => d.cloud).map((d) => ({ buffer: d.cloud.buffer, flat: d.flat }));
  }
  return state.cloud ? [{ buffer: state.cloud.buffer, flat: null }] : [];
}

function sceneRadius() {
  return state.cloud ? state.cloud.radius : trajectoryExtent().radius;
}

/** Draws the frame; ``step`` > 1 draws every step-th point (set while the view moves). */
function render(forceStep) {
  const t0 = performance.now();
  const aspect = renderer.resize();
  renderer.clear();
  const mvp = camera.mvp(aspect, sceneRadius());
  const draws = $("showPoints").checked ? pointDraws() : [];
  const total = draws.reduce((n, d) => n + d.buffer.count, 0);
  const moving = performance.now() - lastInput < SETTLE_MS;
  const step = forceStep || (moving ? Math.max(adaptiveStep, Math.ceil(total / MOVING_POINTS)) : 1);
  const mode = { rgb: 0, confidence: 1, height: 2, submap: 0 }[$("color").value];
  const style = { mode, up: state.up, confRange: state.confRange, heightRange: state.heightRange,
    size: Number($("pointSize").value) * (window.devicePixelRatio || 1) };
  const pointsDrawn = renderer.drawPoints(mvp, draws, style, step);
  const lineVertices = $("showTrajectory").checked && state.lines ? renderer.drawLines(mvp, state.lines) : 0;
  state.counters.frames += 1;
  state.lastFrame = { ms: performance.now() - t0, pointsDrawn, lineVertices, step };
  $("hud").textContent = hudText(pointsDrawn, total);
}

function hudText(drawn, total) {
  const parts = [];
  if (state.mapId) parts.push(state.mapId);
  if (total) parts.push(drawn === total ? `${total.toLocaleString()} points` : `${drawn.toLocaleString()} of ${total.toLocaleString()} points`);
  if (state.cloud) parts.push(`map v${state.cloud.version}${state.cloud.voxel ? ` · voxel ${state.cloud.voxel} m` : ""}`);
  parts.push(`events: ${state.streamState}`);
  return parts.join(" · ");
}

function submapColor(i) {
  const h = (i * 137.508) % 360 / 60, c = 0.75, x = c * (1 - Math.abs(h % 2 - 1)), m = 0.2;
  const [r, g, b] = [[c, x, 0], [x, c, 0], [0, c, x], [0, x, c], [x, 0, c], [c, 0, x]][Math.floor(h) % 6];
  return [r + m, g + m, b + m];
}

// -- colour ranges and the up axis ------------------------------------------------------------------------

function samples() {
  const mode = $("color").value;
  if (mode === "submap" || !state.cloud) {
    return [...state.submapClouds.values()].map((c) => c.sample).concat(state.cloud ? [state.cloud.sample] : []);
  }
  return [state.cloud.sample];
}

function updateRanges() {
  const ss = samples();
  const conf = [], heights = [];
  for (const s of ss) {
    for (let i = 0; i < s.conf.length; i++) {
      conf.push(s.conf[i]);
      heights.push(state.up[0] * s.xyz[3 * i] + state.up[1] * s.xyz[3 * i + 1] + state.up[2] * s.xyz[3 * i + 2]);
    }
  }
  if (conf.length) {
    state.confRange = [quantile(conf, 0.02), quantile(conf, 0.98)];
    state.heightRange = [quantile(heights, 0.02), quantile(heights, 0.98)];
  }
}

/** The world's up axis from the keyframes: the mean of their cameras' -y axes (OpenCV: y points down). */
function upFromPoses(poses) {
  let up = [0, 0, 0];
  for (const p of poses) {
    const R = quatToRows(p.orientation_xyzw);
    up = vec3.sub(up, [R[0][1], R[1][1], R[2][1]]);
  }
  return poses.length && vec3.norm(up) > 0.3 * poses.length ? vec3.normalize(up) : null;
}

function trajectoryExtent() {
  const poses = state.trajectory ? state.trajectory.poses : [];
  if (!poses.length) return { center: [0, 0, 0], radius: 1 };
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (const p of poses) for (let k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], p.position[k]); hi[k] = Math.max(hi[k], p.position[k]); }
  return { center: vec3.scale(vec3.add(lo, hi), 0.5), radius: Math.max(0.5, 0.5 * vec3.norm(vec3.sub(hi, lo))) };
}

function fitView() {
  const poses = state.trajectory ? state.trajectory.poses : [];
  const forward = poses.length ? (() => { const R = quatToRows(poses[0].orientation_xyzw); return [R[0][2], R[1][2], R[2][2]]; })() : null;
  if (state.cloud) camera.frame(state.cloud.center, state.cloud.radius, forward);
  else { const e = trajectoryExtent(); camera.frame(e.center, e.radius, forward); }
  requestRender();
}

// -- trajectory and frusta ---------------------------------------------------------------------------------

function buildLines() {
  const poses = state.trajectory ? state.trajectory.poses : [];
  const stateOf = new Map();
  for (const s of state.submaps) for (const k of s.keyframe_ids) stateOf.set(k, s.state);
  const size = 0.06 * Math.max(0.2, sceneRadius());
  const v = [];
  const push = (p, c) => v.push(p[0], p[1], p[2], c[0], c[1], c[2]);
  const bySession = new Map();
  for (const p of poses) {
    if (!bySession.has(p.session)) bySession.set(p.session, []);
    bySession.get(p.session).push(p);
  }
  for (const list of bySession.values()) {
    for (let i = 1; i < list.length; i++) { push(list[i - 1].position, TRAJECTORY_COLOR); push(list[i].position, TRAJECTORY_COLOR); }
  }
  const trajectoryVertices = v.length / 6;
  let frusta = 0;
  const hx = 0.5 * size * FRUSTUM_ASPECT, hy = 0.5 * size;
  for (const p of poses) {
    if (!p.selected) continue;
    const color = STATE_COLORS[stateOf.get(p.keyframe_id) || "batching"];
    const R = quatToRows(p.orientation_xyzw), t = p.position;
    const toWorld = (c) => [0, 1, 2].map((r) => R[r][0] * c[0] + R[r][1] * c[1] + R[r][2] * c[2] + t[r]);
    const corners = [[-hx, -hy, size], [hx, -hy, size], [hx, hy, size], [-hx, hy, size]].map(toWorld);
    for (let i = 0; i < 4; i++) {
      push(t, color); push(corners[i], color);
      push(corners[i], color); push(corners[(i + 1) % 4], color);
    }
    push(corners[0], color); push(toWorld([0, -2 * hy, size]), color); // a tick on the image's top edge
    push(corners[1], color); push(toWorld([0, -2 * hy, size]), color);
    frusta += 1;
  }
  if (!state.lines) state.lines = new LineBuffer(renderer.gl);
  state.lines.set(new Float32Array(v));
  state.lineInfo = { trajectoryVertices, frusta };
  requestRender();
}

// -- data: one map -----------------------------------------------------------------------------------------

function debounced(fn) {
  let timer = null, running = false, again = false;
  const run = async () => {
    timer = null;
    if (running) { again = true; return; }
    running = true;
    try { await fn(); } catch (e) { reportError(fn.name, e); } finally {
      running = false;
      if (again) { again = false; schedule(); }
    }
  };
  const schedule = () => { if (!timer) timer = setTimeout(run, REFETCH_DEBOUNCE_MS); };
  schedule.now = run;
  return schedule;
}

function mapPath(suffix) { return `/v1/maps/${encodeURIComponent(state.mapId)}${suffix}`; }

function detailVoxel() { return Number($("detail").value); }

/** The fused map at ``voxel``: a conditional GET (If-None-Match) when that voxel size is the one shown. */
async function fetchFused(voxel, version) {
  const id = state.mapId;
  const h = headers();
  if (state.cloud && state.cloud.voxel === voxel && state.cloud.etag) h["If-None-Match"] = state.cloud.etag;
  state.counters.plyRequests += 1;
  const r = await fetch(mapPath(`/map.ply?voxel_size=${voxel}`), { headers: h, cache: "no-store" });
  if (id !== state.mapId) return;
  const etag = r.headers.get("ETag");
  const served = /-v(\d+)-vox/.exec(etag || ""); // the ETag names the version the server has
  if (r.status === 304) {
    state.counters.plyNotModified += 1;
    state.cloud.version = Math.max(state.cloud.version, served ? Number(served[1]) : version);
    renderStatus();
    return;
  }
  if (!r.ok) throw new Error(`map.ply: HTTP ${r.status}`);
  const cloud = parsePly(await r.arrayBuffer());
  if (id !== state.mapId) return;
  state.counters.plyDownloads += 1;
  if (state.cloud) state.cloud.buffer.dispose();
  state.cloud = { buffer: new PointBuffer(renderer.gl, cloud), sample: cloud.sample, center: cloud.center,
    radius: cloud.radius, version: served ? Number(served[1]) : version, voxel, etag };
  updateRanges();
  if (!state.fitted || !state.userMoved) { fitView(); state.fitted = true; }
  buildLines(); // the frusta's size follows the scene's
  renderStatus();
  requestRender();
}

const refreshFused = debounced(async function refreshFused() {
  const st = state.status;
  if (!st || st.map_version === 0) return; // no submap done yet: nothing to fetch (and no 404 to log)
  const voxel = detailVoxel(), version = st.map_version;
  if (state.cloud && state.cloud.version >= version && state.cloud.voxel === voxel) return; // unchanged
  if (!state.cloud && (voxel === 0 || voxel < COARSE_VOXEL_M)) await fetchFused(COARSE_VOXEL_M, version);
  await fetchFused(voxel, version);
});

const refreshTrajectory = debounced(async function refreshTrajectory() {
  const id = state.mapId;
  const { body } = await getJson(mapPath("/trajectory"));
  if (id !== state.mapId) return;
  state.counters.trajectoryLoads += 1;
  state.trajectory = body;
  const up = upFromPoses(body.poses);
  if (up && !state.upFromTrajectory) {
    state.up = up;
    state.upFromTrajectory = true;
    camera.setUp(up);
    updateRanges();
  }
  if (!state.fitted && body.poses.length) fitView();
  buildLines();
});

const refreshSubmaps = debounced(async function refreshSubmaps() {
  const id = state.mapId;
  const { body } = await getJson(mapPath("/submaps"));
  if (id !== state.mapId) return;
  state.submaps = body;
  countSubmaps();
  renderSubmapList();
  buildLines();
  if ($("color").value === "submap") await syncSubmapClouds();
});

/** Colour by submap: each done submap's own points, re-fetched only when its ETag changed. */
async function syncSubmapClouds() {
  const id = state.mapId;
  const keep = new Set(state.submaps.map((s) => s.submap_id));
  for (const [sid, c] of state.submapClouds) if (!keep.has(sid)) { c.buffer.dispose(); state.submapClouds.delete(sid); }
  for (const s of state.submaps) {
    if (s.state !== "done" || s.point_count === 0) continue;
    const have = state.submapClouds.get(s.submap_id);
    const h = headers();
    if (have) h["If-None-Match"] = have.etag;
    const r = await fetch(mapPath(`/submaps/${encodeURIComponent(s.submap_id)}/points.ply`), { headers: h, cache: "no-store" });
    if (id !== state.mapId) return;
    if (r.status === 304) continue;
    if (!r.ok) throw new Error(`${s.submap_id} points.ply: HTTP ${r.status}`);
    const etag = r.headers.get("ETag");
    const cloud = parsePly(await r.arrayBuffer());
    if (id !== state.mapId) return;
    if (have) have.buffer.dispose();
    state.submapClouds.set(s.submap_id, { buffer: new PointBuffer(renderer.gl, cloud), etag, sample: cloud.sample });
    state.counters.submapDownloads += 1;
  }
  updateRanges();
  requestRender();
}

/** The status's submap counts from the submap list (the list is newer than the stream's first event). */
function countSubmaps() {
  const st = state.status;
  if (!st) return;
  const n = { total: state.submaps.length, pending: 0, processing: 0, done: 0, failed: 0 };
  for (const s of state.submaps) n[s.state] += 1;
  if (n.total >= st.submaps.total) st.submaps = n;
  renderStatus();
}

const refreshStatus = debounced(async function refreshStatus() {
  const id = state.mapId;
  const { body } = await getJson(mapPath(""));
  if (id === state.mapId) onStatus(body);
});

function onStatus(st) {
  state.status = st;
  renderStatus();
  refreshFused();
}

const refreshMapList = debounced(async function refreshMapList() { await loadMapList(); });

function onEvent(type, data, id) {
  state.counters.events += 1;
  state.counters.eventTypes[type] = (state.counters.eventTypes[type] || 0) + 1;
  if (id !== null) state.counters.lastEventId = Number(id);
  const st = state.status;
  if (type === "map") {
    if (data.submaps && data.keyframes) { // the stream's first event: the whole MapStatus
      onStatus(data);
      refreshTrajectory();
      refreshSubmaps();
      return;
    }
    if (st && typeof data.map_version === "number") st.map_version = Math.max(st.map_version, data.map_version);
    refreshFused();
    refreshMapList();
  } else if (type === "submap") {
    refreshMapList();
    const s = state.submaps.find((x) => x.submap_id === data.submap_id);
    if (s) { s.state = data.state; countSubmaps(); buildLines(); renderSubmapList(); }
    refreshSubmaps();
  } else if (type === "keyframe") {
    if (st) { st.keyframes.received += 1; st.keyframes.selected += data.selected ? 1 : 0; }
    refreshTrajectory();
    if (data.submap_id) refreshSubmaps();
  } else if (type === "trajectory") {
    if (st) st.trajectory_version = data.trajectory_version;
    refreshTrajectory();
    refreshSubmaps();
    refreshStatus(); // the submaps moved with their anchors: the fused map has a new version
  } else if (type === "error") {
    $("error").textContent = `processing error${data.submap_id ? ` (${data.submap_id})` : ""}: ${data.error}`;
  }
  renderStatus();
}

function selectMap(id) {
  if (state.stream) state.stream.close();
  if (state.cloud) state.cloud.buffer.dispose();
  for (const c of state.submapClouds.values()) c.buffer.dispose();
  Object.assign(state, { mapId: id, status: null, submaps: [], trajectory: null, cloud: null, fitted: false,
    userMoved: false, upFromTrajectory: false, submapClouds: new Map() });
  state.up = [0, -1, 0];
  camera.setUp(state.up);
  if (state.lines) state.lines.set(new Float32Array(0));
  $("error").textContent = "";
  const url = new URL(location.href);
  url.searchParams.set("map", id);
  history.replaceState(null, "", url);
  renderMapList();
  renderStatus();
  renderSubmapList();
  state.stream = new EventStream(mapPath("/events"), headers(), onEvent, (s) => { state.streamState = s; renderStatus(); requestRender(); });
  requestRender();
}

// -- side panel -----------------------------------------------------------------------------------------------

let maps = [];

async function loadMapList() {
  const all = [];
  let cursor = null;
  do {
    const r = await fetch(`/v1/maps?limit=200${cursor ? `&cursor=${encodeURIComponent(cursor)}` : ""}`, { headers: headers(), cache: "no-store" });
    if (!r.ok) { $("maps").textContent = `cannot list maps (HTTP ${r.status})`; return; }
    all.push(...await r.json());
    cursor = r.headers.get("X-Next-Cursor");
  } while (cursor);
  maps = all;
  state.counters.mapListLoads += 1;
  renderMapList();
  if (!state.mapId) {
    const want = new URLSearchParams(location.search).get("map");
    const pick = maps.find((m) => m.map_id === want) || maps[maps.length - 1];
    if (pick) selectMap(pick.map_id);
  }
}

function renderMapList() {
  const box = $("maps");
  box.replaceChildren();
  if (!maps.length) { box.textContent = "no maps yet"; return; }
  for (const m of maps) {
    const d = document.createElement("div");
    d.className = m.map_id === state.mapId ? "map sel" : "map";
    d.textContent = `${m.name || m.map_id} · ${m.submaps.done}/${m.submaps.total} submaps${m.idle ? "" : " · mapping"}`;
    d.title = m.map_id;
    d.onclick = () => selectMap(m.map_id);
    box.appendChild(d);
  }
}

function renderStatus() {
  const st = state.status;
  if (!st) { $("status").textContent = state.mapId ? `${state.mapId}\nevents: ${state.streamState}` : ""; return; }
  $("status").textContent = [
    `${st.name || ""} ${st.map_id}`,
    `keyframes ${st.keyframes.received} received, ${st.keyframes.selected} selected`,
    `submaps ${st.submaps.done} done, ${st.submaps.processing} processing, ${st.submaps.pending} pending, ${st.submaps.failed} failed`,
    `map version ${st.map_version}${state.cloud ? ` (shown: v${state.cloud.version})` : ""}`,
    `events: ${state.streamState}`,
  ].join("\n");
}

function renderSubmapList() {
  const box = $("submaps");
  box.replaceChildren();
  state.submaps.forEach((s, i) => {
    const d = document.createElement("div");
    const dot = document.createElement("span");
    dot.className = `dot ${s.state}`;
    const c = submapColor(i).map((x) => Math.round(255 * x));
    const chip = document.createElement("span");
    chip.className = "chip";
    chip.style.background = `rgb(${c.join(",")})`;
    d.append(dot, chip, `${s.submap_id} · ${s.state} · ${s.point_count.toLocaleString()} pts`);
    d.title = s.error || s.keyframe_ids.join(", ");
    box.appendChild(d);
  });
}

async function download() {
  if (!state.mapId) return;
  const voxel = detailVoxel();
  const url = mapPath(`/map.ply?voxel_size=${voxel}`);
  const a = document.createElement("a");
  a.download = `${state.mapId}.ply`;
  const h = headers();
  if (!h.Authorization) {
    a.href = url; // the browser streams it to disk
    a.click();
    return;
  }
  const r = await fetch(url, { headers: h, cache: "no-store" });
  if (!r.ok) throw new Error(`download: HTTP ${r.status}`);
  a.href = URL.createObjectURL(await r.blob());
  a.click();
  setTimeout(() => URL.revokeObjectURL(a.href), 60000);
}

// -- input ------------------------------------------------------------------------------------------------------

function installControls(canvas) {
  let drag = null;
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.button === 1 || e.shiftKey || e.ctrlKey };
    canvas.setPointerCapture(e.pointerId);
    e.preventDefault();
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) camera.pan(dx, dy, canvas.clientHeight);
    else camera.orbit(dx, dy);
    inputHappened();
  });
  const end = () => { drag = null; };
  canvas.addEventListener("pointerup", end);
  canvas.addEventListener("pointercancel", end);
  canvas.addEventListener("wheel", (e) => {
    camera.zoom(Math.exp(e.deltaY * ZOOM_PER_WHEEL_UNIT));
    inputHappened();
    e.preventDefault();
  }, { passive: false });
  canvas.addEventListener("dblclick", () => { fitView(); state.userMoved = false; });
  window.addEventListener("keydown", (e) => {
    if (e.target instanceof HTMLInputElement) return;
    if (e.key === "r" || e.key === "R") { fitView(); state.userMoved = false; }
  });
  window.addEventListener("resize", requestRender);
}

// -- start ------------------------------------------------------------------------------------------------------

function start() {
  window.addEventListener("error", (e) => state.errors.push(String(e.message)));
  window.addEventListener("unhandledrejection", (e) => state.errors.push(String(e.reason)));
  const canvas = $("view");
  try {
    renderer = new Renderer(canvas);
  } catch (e) {
    reportError("WebGL", e);
    return;
  }
  canvas.addEventListener("webglcontextlost", (e) => { e.preventDefault(); reportError("WebGL", "the context was lost; reload the page"); });
  installControls(canvas);
  for (const id of ["showPoints", "showTrajectory", "pointSize"]) $(id).addEventListener("input", requestRender);
  $("color").addEventListener("change", () => {
    if ($("color").value === "submap") syncSubmapClouds().catch((e) => reportError("submaps", e));
    updateRanges();
    requestRender();
  });
  $("detail").addEventListener("change", () => refreshFused());
  $("download").addEventListener("click", () => download().catch((e) => reportError("download", e)));
  $("refreshMaps").addEventListener("click", () => loadMapList().catch((e) => reportError("maps", e)));
  $("key").addEventListener("change", () => {
    state.mapId = null;
    if (state.stream) state.stream.close();
    loadMapList().catch((e) => reportError("maps", e));
  });
  loadMapList().catch((e) => reportError("maps", e));
  setInterval(() => { if (!document.hidden) loadMapList().catch((e) => reportError("maps", e)); }, MAP_LIST_REFRESH_MS);
  requestRender();
}

/** Open a local PLY file (dropped on the page, or given by a test) in place of the server's map. */
function showPly(buffer) {
  const cloud = parsePly(buffer);
  if (state.cloud) state.cloud.buffer.dispose();
  state.cloud = { buffer: new PointBuffer(renderer.gl, cloud), sample: cloud.sample, center: cloud.center,
    radius: cloud.radius, version: 0, voxel: null, etag: null };
  updateRanges();
  fitView();
  state.fitted = true;
  return cloud.count;
}

document.addEventListener("dragover", (e) => e.preventDefault());
document.addEventListener("drop", async (e) => {
  e.preventDefault();
  const f = e.dataTransfer.files[0];
  if (!f) return;
  if (state.stream) state.stream.close();
  state.mapId = null;
  try { showPly(await f.arrayBuffer()); } catch (err) { reportError(f.name, err); }
});

// What the page's tests (and a curious person at the console) read and drive.
window.scarfViewer = {
  state: () => ({
    mapId: state.mapId,
    points: state.cloud ? state.cloud.buffer.count : 0,
    submapBuffers: state.submapClouds.size,
    shownVersion: state.cloud ? state.cloud.version : null,
    shownVoxel: state.cloud ? state.cloud.voxel : null,
    statusVersion: state.status ? state.status.map_version : null,
    submaps: Object.fromEntries(state.submaps.map((s) => [s.submap_id, s.state])),
    trajectoryPoses: state.trajectory ? state.trajectory.poses.length : 0,
    trajectoryVertices: state.lineInfo.trajectoryVertices,
    frusta: state.lineInfo.frusta,
    up: state.up,
    camera: camera.pose(),
    stream: state.streamState,
    counters: JSON.parse(JSON.stringify(state.counters)),
    lastFrame: { ...state.lastFrame },
    colorMode: $("color").value,
    errors: state.errors.slice(),
  }),
  /** A conditional re-fetch of the shown fused map (answered 304 when it has not changed). */
  revalidate: () => (state.cloud && state.status ? fetchFused(state.cloud.voxel, state.status.map_version) : Promise.resolve()),
  showPly,
  /** Mean milliseconds per frame over ``frames`` frames, each waited for on the GPU; ``step`` as while moving. */
  benchmark(frames, step) {
    renderer.finish();
    const t0 = performance.now();
    for (let i = 0; i < frames; i++) { camera.orbit(1, 0); render(step || 1); renderer.finish(); }
    return (performance.now() - t0) / frames;
  },
  render: () => render(),
};

start();
