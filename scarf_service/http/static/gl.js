// WebGL2 drawing for the viewer: small vector and 4x4 matrix helpers (column-major, as GL reads them), one
// program for point clouds (the PLY records as uploaded, decoded in the vertex shader) and one for lines.

import { RECORD_BYTES } from "/viewer/ply.js";

export const vec3 = {
  add: (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]],
  sub: (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]],
  scale: (a, s) => [a[0] * s, a[1] * s, a[2] * s],
  dot: (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2],
  cross: (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]],
  norm: (a) => Math.hypot(a[0], a[1], a[2]),
  normalize(a) { const n = vec3.norm(a) || 1; return [a[0] / n, a[1] / n, a[2] / n]; },
};

export const mat4 = {
  /** Perspective projection: vertical field of view ``fovy`` (radians), aspect w/h, clip distances. */
  perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0]);
  },
  /** The view matrix (world to camera, GL axes: x right, y up, looking down -z) of an eye looking at target. */
  lookAt(eye, target, up) {
    const f = vec3.normalize(vec3.sub(target, eye));
    const s = vec3.normalize(vec3.cross(f, up));
    const u = vec3.cross(s, f);
    return new Float32Array([s[0], u[0], -f[0], 0, s[1], u[1], -f[1], 0, s[2], u[2], -f[2], 0,
      -vec3.dot(s, eye), -vec3.dot(u, eye), vec3.dot(f, eye), 1]);
  },
  /** a * b. */
  multiply(a, b) {
    const out = new Float32Array(16);
    for (let c = 0; c < 4; c++) {
      for (let r = 0; r < 4; r++) {
        out[4 * c + r] = a[r] * b[4 * c] + a[4 + r] * b[4 * c + 1] + a[8 + r] * b[4 * c + 2] + a[12 + r] * b[4 * c + 3];
      }
    }
    return out;
  },
};

/** Rotation matrix rows (3x3, row-major array of 3 rows) of a unit quaternion [qx, qy, qz, qw]. */
export function quatToRows(q) {
  const [x, y, z, w] = q;
  return [
    [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
  ];
}

// Point records as ply.js repacks them (RECORD_BYTES = 20): x y z float32, r g b a uint8, confidence float32.
const POINT_VS = `#version 300 es
layout(location = 0) in vec3 aPos;
layout(location = 1) in vec3 aRgb;
layout(location = 2) in float aConf;
uniform mat4 uMvp;
uniform int uMode;      // 0 rgb, 1 confidence, 2 height, 3 flat colour
uniform vec3 uFlat;
uniform vec3 uUp;
uniform vec2 uConfRange;
uniform vec2 uHeightRange;
uniform float uSize;
out vec3 vColor;
vec3 ramp(float t) {  // dark blue - cyan - yellow - red
  t = clamp(t, 0.0, 1.0);
  vec3 a = mix(vec3(0.15, 0.1, 0.55), vec3(0.1, 0.75, 0.85), smoothstep(0.0, 0.4, t));
  vec3 b = mix(vec3(0.95, 0.9, 0.25), vec3(0.85, 0.15, 0.1), smoothstep(0.7, 1.0, t));
  return mix(a, b, smoothstep(0.35, 0.7, t));
}
void main() {
  gl_Position = uMvp * vec4(aPos, 1.0);
  gl_PointSize = uSize;
  if (uMode == 0) vColor = aRgb;
  else if (uMode == 1) vColor = ramp((aConf - uConfRange.x) / max(uConfRange.y - uConfRange.x, 1e-9));
  else if (uMode == 2) vColor = ramp((dot(aPos, uUp) - uHeightRange.x) / max(uHeightRange.y - uHeightRange.x, 1e-9));
  else vColor = uFlat;
}`;
const POINT_FS = `#version 300 es
precision mediump float;
in vec3 vColor;
out vec4 outColor;
void main() { outColor = vec4(vColor, 1.0); }`;
const LINE_VS = `#version 300 es
layout(location = 0) in vec3 aPos;
layout(location = 1) in vec3 aColor;
uniform mat4 uMvp;
out vec3 vColor;
void main() { gl_Position = uMvp * vec4(aPos, 1.0); vColor = aColor; }`;

export const COLOR_MODES = { rgb: 0, confidence: 1, height: 2, flat: 3 };
const MAX_STRIDE_BYTES = 255; // WebGL's largest vertex attribute stride
const PROXY_POINTS = 200000; // a cloud too large to thin enough by striding gets a copy of every k-th point

/** Every ``step``-th record of ``cloud`` copied into a new cloud (at load, over the copy's records only). */
function everyNth(cloud, step) {
  const n = Math.floor(cloud.count / step), s = RECORD_BYTES;
  const records = new Uint8Array(n * s);
  for (let j = 0; j < n; j++) records.set(cloud.records.subarray(j * step * s, j * step * s + s), j * s);
  return { ...cloud, count: n, records };
}

function compile(gl, vs, fs) {
  const prog = gl.createProgram();
  for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
    const sh = gl.createShader(type);
    gl.shaderSource(sh, src);
    gl.compileShader(sh);
    if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) throw new Error(`shader: ${gl.getShaderInfoLog(sh)}`);
    gl.attachShader(prog, sh);
  }
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(`program: ${gl.getProgramInfoLog(prog)}`);
  const uniforms = {};
  for (let i = 0; i < gl.getProgramParameter(prog, gl.ACTIVE_UNIFORMS); i++) {
    const name = gl.getActiveUniform(prog, i).name;
    uniforms[name] = gl.getUniformLocation(prog, name);
  }
  return { prog, uniforms };
}

/** One uploaded point cloud: a GPU buffer of ply.js's repacked records. */
export class PointBuffer {
  constructor(gl, cloud) {
    this.gl = gl;
    this.count = cloud.count;
    this.buffer = gl.createBuffer();
    this.vao = gl.createVertexArray();
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffer);
    gl.bufferData(gl.ARRAY_BUFFER, cloud.records, gl.STATIC_DRAW);
    gl.bindBuffer(gl.ARRAY_BUFFER, null);
    this.boundStep = 0;
    const factor = Math.ceil(cloud.count / PROXY_POINTS);
    this.proxy = factor > this.maxStep() ? new PointBuffer(gl, everyNth(cloud, factor)) : null;
    this.proxyFactor = factor;
  }

  /** The buffer and its stride step that draw about every ``step``-th point (the proxy past the stride limit). */
  choose(step) {
    if (step <= this.maxStep() || !this.proxy) return [this, Math.min(step, this.maxStep())];
    return [this.proxy, Math.max(1, Math.min(this.proxy.maxStep(), Math.round(step / this.proxyFactor)))];
  }

  /** The largest ``step`` for drawing every step-th point (bounded by WebGL's stride limit). */
  maxStep() { return Math.max(1, Math.floor(MAX_STRIDE_BYTES / RECORD_BYTES)); }

  /** Bind the vertex array reading every ``step``-th record; returns how many points that draws. */
  bind(step) {
    const gl = this.gl;
    gl.bindVertexArray(this.vao);
    if (this.boundStep !== step) { // the attribute layout changes only when the step does
      const s = RECORD_BYTES * step;
      gl.bindBuffer(gl.ARRAY_BUFFER, this.buffer);
      gl.enableVertexAttribArray(0);
      gl.vertexAttribPointer(0, 3, gl.FLOAT, false, s, 0);
      gl.enableVertexAttribArray(1);
      gl.vertexAttribPointer(1, 4, gl.UNSIGNED_BYTE, true, s, 12); // RGBA8: a vertex format every backend has
      gl.enableVertexAttribArray(2);
      gl.vertexAttribPointer(2, 1, gl.FLOAT, false, s, 16);
      this.boundStep = step;
    }
    return Math.floor((this.count + step - 1) / step);
  }

  dispose() {
    this.gl.deleteBuffer(this.buffer);
    this.gl.deleteVertexArray(this.vao);
    if (this.proxy) this.proxy.dispose();
  }
}

/** Line segments (trajectory, frusta): positions and colours interleaved, float32 x y z r g b per vertex. */
export class LineBuffer {
  constructor(gl) {
    this.gl = gl;
    this.count = 0;
    this.buffer = gl.createBuffer();
    this.vao = gl.createVertexArray();
    gl.bindVertexArray(this.vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffer);
    gl.enableVertexAttribArray(0);
    gl.vertexAttribPointer(0, 3, gl.FLOAT, false, 24, 0);
    gl.enableVertexAttribArray(1);
    gl.vertexAttribPointer(1, 3, gl.FLOAT, false, 24, 12);
    gl.bindVertexArray(null);
  }

  set(vertices) {
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffer);
    gl.bufferData(gl.ARRAY_BUFFER, vertices, gl.DYNAMIC_DRAW);
    this.count = vertices.length / 6;
  }
}

export class Renderer {
  constructor(canvas) {
    const gl = canvas.getContext("webgl2", { antialias: false, powerPreference: "high-performance" });
    if (!gl) throw new Error("this browser has no WebGL2");
    this.gl = gl;
    this.canvas = canvas;
    this.points = compile(gl, POINT_VS, POINT_FS);
    this.lines = compile(gl, LINE_VS, POINT_FS);
    gl.enable(gl.DEPTH_TEST);
    gl.clearColor(17 / 255, 17 / 255, 17 / 255, 1);
  }

  /** Match the drawing buffer to the canvas's size on screen; returns the aspect ratio. */
  resize() {
    const c = this.canvas, dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(c.clientWidth * dpr)), h = Math.max(1, Math.round(c.clientHeight * dpr));
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
    this.gl.viewport(0, 0, w, h);
    return w / h;
  }

  clear() { this.gl.clear(this.gl.COLOR_BUFFER_BIT | this.gl.DEPTH_BUFFER_BIT); }

  /**
   * Draw point buffers, one draw call each: ``draws`` = [{buffer, flat: [r, g, b] or null}], ``style`` =
   * {mode, up, confRange, heightRange, size}, every ``step``-th point. Returns the points drawn.
   */
  drawPoints(mvp, draws, style, step) {
    const gl = this.gl, u = this.points.uniforms;
    gl.useProgram(this.points.prog);
    gl.uniformMatrix4fv(u.uMvp, false, mvp);
    gl.uniform3fv(u.uUp, style.up);
    gl.uniform2fv(u.uConfRange, style.confRange);
    gl.uniform2fv(u.uHeightRange, style.heightRange);
    gl.uniform1f(u.uSize, style.size);
    let drawn = 0;
    for (const d of draws) {
      const [buffer, k] = d.buffer.choose(step);
      const n = buffer.bind(k);
      gl.uniform1i(u.uMode, d.flat ? COLOR_MODES.flat : style.mode);
      gl.uniform3fv(u.uFlat, d.flat || [1, 1, 1]);
      gl.drawArrays(gl.POINTS, 0, n);
      drawn += n;
    }
    gl.bindVertexArray(null);
    return drawn;
  }

  /** Draw a LineBuffer (one draw call); returns the vertices drawn. */
  drawLines(mvp, lines) {
    if (!lines.count) return 0;
    const gl = this.gl;
    gl.useProgram(this.lines.prog);
    gl.uniformMatrix4fv(this.lines.uniforms.uMvp, false, mvp);
    gl.bindVertexArray(lines.vao);
    gl.drawArrays(gl.LINES, 0, lines.count);
    gl.bindVertexArray(null);
    return lines.count;
  }

  /** Wait until the GPU has finished the frame (a 1-pixel read), for frame-time measurements. */
  finish() {
    const px = new Uint8Array(4);
    this.gl.readPixels(0, 0, 1, 1, this.gl.RGBA, this.gl.UNSIGNED_BYTE, px);
  }
}
