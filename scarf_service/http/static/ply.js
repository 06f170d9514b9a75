// Binary little-endian PLY point clouds as GPU-ready vertex records: the file's records (ours: 19 bytes, x y z
// float32, red green blue uchar, confidence float32) are repacked once at load into 4-byte-aligned 20-byte records
// (x y z float32, r g b a uint8, confidence float32), so that WebGL reads them without conversion and each frame
// is one draw call over the buffer (no JavaScript per point per frame).

const TYPE_BYTES = {
  char: 1, int8: 1, uchar: 1, uint8: 1, short: 2, int16: 2, ushort: 2, uint16: 2,
  int: 4, int32: 4, uint: 4, uint32: 4, float: 4, float32: 4, double: 8, float64: 8,
};
const FLOAT32 = new Set(["float", "float32"]);
const UINT8 = new Set(["uchar", "uint8"]);
const END_HEADER = "end_header\n";
const MAX_HEADER_BYTES = 64 * 1024;
const SAMPLE_POINTS = 50000; // points read on the CPU for bounds and colour ranges

/** The header of a PLY file: vertex count, record stride and the byte offsets of the fields we draw. */
function parseHeader(bytes) {
  const text = new TextDecoder("latin1").decode(bytes.subarray(0, Math.min(bytes.length, MAX_HEADER_BYTES)));
  const end = text.indexOf(END_HEADER);
  if (!text.startsWith("ply\n") || end < 0) throw new Error("not a PLY file (no ply / end_header)");
  let format = null, element = null, count = 0, stride = 0;
  const props = {};
  for (const line of text.slice(0, end).split("\n")) {
    const tok = line.trim().split(/\s+/);
    if (tok[0] === "format") format = tok[1];
    else if (tok[0] === "element") {
      element = tok[1];
      if (element === "vertex") count = parseInt(tok[2], 10);
      else if (count === 0 && parseInt(tok[2], 10) > 0) throw new Error(`PLY element ${element} before vertex`);
    } else if (tok[0] === "property" && element === "vertex") {
      if (tok[1] === "list") throw new Error("PLY list properties in vertex records are not supported");
      const size = TYPE_BYTES[tok[1]];
      if (!size) throw new Error(`unknown PLY property type ${tok[1]}`);
      props[tok[2]] = { type: tok[1], offset: stride };
      stride += size;
    }
  }
  if (format !== "binary_little_endian") throw new Error(`PLY format ${format} is not supported (binary_little_endian only)`);
  for (const k of ["x", "y", "z"]) {
    if (!props[k] || !FLOAT32.has(props[k].type)) throw new Error(`PLY vertex property ${k} must be float32`);
  }
  const rgb = ["red", "green", "blue"].map((k) => props[k]);
  const hasRgb = rgb.every((p) => p && UINT8.has(p.type)) && rgb[1].offset === rgb[0].offset + 1
    && rgb[2].offset === rgb[0].offset + 2;
  const conf = props.confidence && FLOAT32.has(props.confidence.type) ? props.confidence.offset : -1;
  return {
    count, stride, dataStart: end + END_HEADER.length,
    offsets: { x: props.x.offset, y: props.y.offset, z: props.z.offset, rgb: hasRgb ? rgb[0].offset : -1, confidence: conf },
  };
}

export const RECORD_BYTES = 20; // the repacked record: x y z float32 (0), r g b a uint8 (12), confidence float32 (16)

/** The file's records repacked into RECORD_BYTES-byte aligned records (a loop at load, not per frame). */
function repack(bytes, header) {
  const { count, stride, offsets, dataStart } = header;
  const out = new ArrayBuffer(count * RECORD_BYTES);
  const u32 = new Uint32Array(out);
  const dv = new DataView(bytes.buffer, bytes.byteOffset + dataStart, count * stride);
  const { x, y, z, rgb, confidence } = offsets;
  const ONE = 0x3f800000; // the bits of 1.0f: the confidence of a file without one
  for (let i = 0, o = 0, w = 0; i < count; i++, o += stride, w += 5) {
    u32[w] = dv.getUint32(o + x, true);
    u32[w + 1] = dv.getUint32(o + y, true);
    u32[w + 2] = dv.getUint32(o + z, true);
    u32[w + 3] = rgb >= 0 ? (dv.getUint16(o + rgb, true) | (dv.getUint8(o + rgb + 2) << 16) | 0xff000000) >>> 0 : 0xffcccccc;
    u32[w + 4] = confidence >= 0 ? dv.getUint32(o + confidence, true) : ONE;
  }
  return new Uint8Array(out);
}

/** Every ``step``-th point (at most SAMPLE_POINTS) of repacked records: positions (3 per point), confidences. */
function samplePoints(records, count) {
  const f32 = new Float32Array(records.buffer, records.byteOffset, records.byteLength / 4);
  const step = Math.max(1, Math.ceil(count / SAMPLE_POINTS));
  const n = Math.ceil(count / step);
  const xyz = new Float32Array(3 * n), conf = new Float32Array(n);
  for (let j = 0; j < n; j++) {
    const w = 5 * j * step;
    xyz[3 * j] = f32[w]; xyz[3 * j + 1] = f32[w + 1]; xyz[3 * j + 2] = f32[w + 2];
    conf[j] = f32[w + 4];
  }
  return { xyz, conf };
}

/** The q-quantile (0..1) of an array of numbers (a sorted copy). */
export function quantile(values, q) {
  if (!values.length) return 0;
  const s = Float32Array.from(values).sort();
  return s[Math.min(s.length - 1, Math.max(0, Math.round(q * (s.length - 1))))];
}

/**
 * A PLY file (ArrayBuffer) as a cloud: {count, records (Uint8Array of RECORD_BYTES-byte records), sample, center,
 * radius}. Center and radius are of the 2nd..98th percentile box of the sample (outliers left out).
 */
export function parsePly(buffer) {
  const bytes = new Uint8Array(buffer);
  const header = parseHeader(bytes);
  const size = header.count * header.stride;
  if (header.dataStart + size > bytes.length) {
    throw new Error(`PLY file is truncated: ${bytes.length - header.dataStart} of ${size} data bytes`);
  }
  const records = repack(bytes, header);
  const sample = samplePoints(records, header.count);
  const center = [0, 0, 0];
  let r2 = 0;
  if (header.count) {
    for (let k = 0; k < 3; k++) {
      const axis = sample.xyz.filter((_, i) => i % 3 === k);
      const lo = quantile(axis, 0.02), hi = quantile(axis, 0.98);
      center[k] = 0.5 * (lo + hi);
      r2 += (0.5 * (hi - lo)) ** 2;
    }
  }
  return { count: header.count, records, sample, center, radius: Math.max(Math.sqrt(r2), 1e-3) };
}
