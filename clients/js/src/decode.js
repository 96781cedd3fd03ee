// Decoding of mocapd's data frames (docs/protocol.md, schema 1.x): topic, NUL, msgpack
// payload. One module for every transport (ZeroMQ in Node, the viewer's WebSocket bridge
// in a browser or in Node), browser-safe: it imports nothing but @msgpack/msgpack.
//
// Every check of the Python decoder (mocapd.protocol) is made here too: required fields,
// types, counts, array lengths, finite values, unit quaternions, index ranges, the major
// version, the name of the topic. A frame that breaks the schema raises ProtocolError
// naming the field; fields this client does not know are ignored (a newer minor version
// stays readable).
import { Decoder } from "@msgpack/msgpack";

export const SCHEMA_MAJOR = 1;
export const SCHEMA_MINOR = 1;
/** Longest topic in bytes ("skeleton." and a 64-character name). */
export const TOPIC_MAX_LENGTH = 73;
/** Largest frame accepted (as the Python subscriber). */
export const MAX_FRAME_SIZE = 16 * 1024 * 1024;
/** Largest node, DOF, sensor or bone count a message may declare. */
export const MAX_COUNT = 1 << 16;
/** A published quaternion may be off unit length by float32 rounding, not more. */
export const QUATERNION_NORM_TOLERANCE = 1e-3;
export const KINDS = Object.freeze(["posture", "skeleton", "sensors", "status"]);
const NAMED_KINDS = new Set(["posture", "skeleton", "sensors"]);
const NAME = /^[A-Za-z0-9_-]{1,64}$/;
const UINT64_MAX = (1n << 64n) - 1n;
const STAMPS = Object.freeze({
  sample_ns: "sampleNs", receive_ns: "receiveNs", decode_ns: "decodeNs",
  solve_ns: "solveNs", blend_ns: "blendNs", publish_ns: "publishNs",
  publish_wall_ns: "publishWallNs",
});

/** A frame that breaks the schema: `field` names the offending field (dotted path). */
export class ProtocolError extends Error {
  constructor(field, reason) {
    super(`${field}: ${reason}`);
    this.name = "ProtocolError";
    this.field = field;
    this.reason = reason;
  }
}

// 64-bit integers come as BigInt (stamps in ns exceed 2**53), the others as Number.
const msgpack = new Decoder({ useBigInt64: true });
const ascii = new TextDecoder("ascii", { fatal: true });
const LITTLE_ENDIAN = new Uint8Array(new Uint16Array([1]).buffer)[0] === 1;

/** Whether `name` may be an agent or device name on the wire ([A-Za-z0-9_-]{1,64}). */
export function isValidName(name) {
  return typeof name === "string" && NAME.test(name);
}

/** `[kind, name]` of a topic (`name` null for `status`); ProtocolError for another. */
export function parseTopic(topic) {
  if (topic === "status") return ["status", null];
  const dot = topic.indexOf(".");
  const kind = dot < 0 ? topic : topic.slice(0, dot);
  if (dot < 0 || !NAMED_KINDS.has(kind)) {
    throw new ProtocolError("topic", `unknown topic ${JSON.stringify(topic)}`);
  }
  const name = topic.slice(dot + 1);
  if (!isValidName(name)) throw new ProtocolError("topic", `${JSON.stringify(name)} is not a valid name`);
  return [kind, name];
}

/**
 * The subscription prefix (as a string: ZeroMQ filters by its bytes) of one topic, or of
 * every topic of `kind` without `name`: `subscription("posture", "alice")` is
 * `"posture.alice\0"`, `subscription("posture")` is `"posture."`.
 */
export function subscription(kind, name = null) {
  if (kind === "status") return "status\0";
  if (!NAMED_KINDS.has(kind)) throw new ProtocolError("topic", `unknown topic kind ${JSON.stringify(kind)}`);
  if (name === null || name === undefined) return `${kind}.`;
  if (!isValidName(name)) throw new ProtocolError("topic", `${JSON.stringify(name)} is not a valid name`);
  return `${kind}.${name}\0`;
}

/** `{topic, kind, name, payload}` (payload: the msgpack bytes) of a frame. */
export function splitFrame(frame) {
  const bytes = asBytes(frame);
  const end = bytes.subarray(0, TOPIC_MAX_LENGTH + 1).indexOf(0);
  if (end < 0) throw new ProtocolError("topic", "no NUL-terminated topic at the start of the frame");
  let topic;
  try {
    topic = ascii.decode(bytes.subarray(0, end));
  } catch {
    throw new ProtocolError("topic", "topic is not ASCII");
  }
  if (/[^\x20-\x7e]/.test(topic)) throw new ProtocolError("topic", "topic is not printable ASCII");
  const [kind, name] = parseTopic(topic);
  return { topic, kind, name, payload: bytes.subarray(end + 1) };
}

/** The map in `payload` (msgpack bytes); ProtocolError if it is not exactly one object. */
export function unpack(payload, field = "payload") {
  try {
    return msgpack.decode(payload);
  } catch (error) {
    throw new ProtocolError(field, `not a msgpack object (${error.message})`);
  }
}

/**
 * Parse and validate one frame (Uint8Array, ArrayBuffer or Node Buffer):
 * `{topic, kind, name, message}`, `message` a posture, skeleton, sensors or status object
 * (see decodePosture...). Any defect raises ProtocolError naming the field.
 */
export function decodeFrame(frame, maxSize = MAX_FRAME_SIZE) {
  const bytes = asBytes(frame);
  if (bytes.byteLength > maxSize) {
    throw new ProtocolError("frame", `${bytes.byteLength} bytes is over the limit of ${maxSize}`);
  }
  const { topic, kind, name, payload } = splitFrame(bytes);
  const message = DECODERS[kind](unpack(payload));
  const own = kind === "sensors" ? message.device : kind === "status" ? null : message.agent;
  if (own !== name) {
    const field = kind === "sensors" ? "device" : "agent";
    throw new ProtocolError(field, `${JSON.stringify(own)} does not match topic ${JSON.stringify(topic)}`);
  }
  return { topic, kind, name, message };
}

function asBytes(frame) {
  // A plain Uint8Array view also of a Node Buffer (whose slice() does not copy).
  if (frame instanceof Uint8Array && frame.constructor === Uint8Array) return frame;
  if (frame instanceof ArrayBuffer) return new Uint8Array(frame);
  if (ArrayBuffer.isView(frame)) return new Uint8Array(frame.buffer, frame.byteOffset, frame.byteLength);
  throw new ProtocolError("frame", `expected bytes, got ${typeof frame}`);
}

// ------------------------------------------------------------------------ field reader

/** Typed access to a decoded map; every failure is a ProtocolError naming the field. */
class Fields {
  constructor(data, path = "") {
    if (data === null || typeof data !== "object" || Array.isArray(data) || data instanceof Uint8Array) {
      throw new ProtocolError(path || "payload", `expected a map, got ${typeName(data)}`);
    }
    this.data = data;
    this.path = path;
  }

  name(key) { return this.path ? `${this.path}.${key}` : key; }

  has(key) { return Object.hasOwn(this.data, key) && this.data[key] !== null; }

  get(key, optional) {
    const value = Object.hasOwn(this.data, key) ? this.data[key] : undefined;
    if ((value === undefined || value === null) && !optional) {
      throw new ProtocolError(this.name(key), value === undefined ? "missing" : "is nil");
    }
    return value ?? null;
  }

  str(key, { optional = false } = {}) {
    const value = this.get(key, optional);
    if (value !== null && typeof value !== "string") {
      throw new ProtocolError(this.name(key), `expected str, got ${typeName(value)}`);
    }
    return value;
  }

  agentName(key) {
    const value = this.str(key);
    if (!isValidName(value)) {
      throw new ProtocolError(this.name(key), `${JSON.stringify(value)} is not a valid name ([A-Za-z0-9_-], 1 to 64 chars)`);
    }
    return value;
  }

  /** An integer as a Number (a BigInt beyond 2**53), range-checked. */
  int(key, { optional = false, min = 0, max = UINT64_MAX } = {}) {
    return checkInt(this.get(key, optional), this.name(key), min, max);
  }

  /** A 64-bit stamp as a BigInt. */
  bigint(key, { optional = false } = {}) {
    const value = this.int(key, { optional });
    return value === null ? null : BigInt(value);
  }

  float(key, { optional = false, min = null, max = null } = {}) {
    let value = this.get(key, optional);
    if (value === null) return null;
    if (typeof value === "bigint") value = Number(value);
    if (typeof value !== "number") throw new ProtocolError(this.name(key), `expected a number, got ${typeName(value)}`);
    if (!Number.isFinite(value)) throw new ProtocolError(this.name(key), "is NaN or infinite");
    if (min !== null && value < min) throw new ProtocolError(this.name(key), `${value} is below the minimum ${min}`);
    if (max !== null && value > max) throw new ProtocolError(this.name(key), `${value} is above the maximum ${max}`);
    return value;
  }

  list(key, { optional = false } = {}) {
    const value = this.get(key, optional);
    if (value !== null && !Array.isArray(value)) {
      throw new ProtocolError(this.name(key), `expected an array, got ${typeName(value)}`);
    }
    return value;
  }

  map(key, { optional = false } = {}) {
    const value = this.get(key, optional);
    return value === null ? null : new Fields(value, this.name(key));
  }

  maps(key, { optional = false } = {}) {
    return (this.list(key, { optional }) ?? []).map((item, i) => new Fields(item, `${this.name(key)}[${i}]`));
  }

  strList(key, length = null) {
    const values = this.list(key);
    if (length !== null && values.length !== length) {
      throw new ProtocolError(this.name(key), `expected ${length} entries, got ${values.length}`);
    }
    values.forEach((v, i) => {
      if (typeof v !== "string") throw new ProtocolError(`${this.name(key)}[${i}]`, `expected str, got ${typeName(v)}`);
    });
    return values;
  }

  /** An array of ints as an Int32Array, each within [min, max]. */
  intArray(key, length = null, min = null, max = null) {
    const values = this.list(key);
    if (length !== null && values.length !== length) {
      throw new ProtocolError(this.name(key), `expected ${length} entries, got ${values.length}`);
    }
    const out = new Int32Array(values.length);
    values.forEach((v, i) => {
      const field = `${this.name(key)}[${i}]`;
      if (!(typeof v === "number" && Number.isInteger(v)) && typeof v !== "bigint") {
        throw new ProtocolError(field, `expected int, got ${typeName(v)}`);
      }
      if ((min !== null && v < min) || (max !== null && v > max)) {
        throw new ProtocolError(field, `${v} is outside [${min}, ${max}]`);
      }
      out[i] = Number(v);
    });
    return out;
  }

  /** A float32 array (bin field) of `count` values as a Float32Array. */
  f32(key, count, { optional = false, finite = true } = {}) {
    const value = this.get(key, optional);
    if (value === null) return null;
    const out = f32(value, count, this.name(key));
    if (finite) requireFinite(out, this.name(key));
    return out;
  }

  countMap(key) {
    const sub = this.map(key, { optional: true });
    const out = {};
    if (sub === null) return out;
    for (const k of Object.keys(sub.data)) out[k] = sub.int(k);
    return out;
  }
}

function typeName(value) {
  if (value === null) return "nil";
  if (Array.isArray(value)) return "array";
  if (value instanceof Uint8Array) return "bin";
  return typeof value;
}

function checkInt(value, field, min = 0, max = UINT64_MAX) {
  if (value === null) return null;
  if (typeof value === "number" && !Number.isInteger(value)) {
    throw new ProtocolError(field, `expected int, got float`);
  }
  if (typeof value !== "number" && typeof value !== "bigint") {
    throw new ProtocolError(field, `expected int, got ${typeName(value)}`);
  }
  if (min !== null && value < min) throw new ProtocolError(field, `${value} is below the minimum ${min}`);
  if (max !== null && value > max) throw new ProtocolError(field, `${value} is above the maximum ${max}`);
  if (typeof value === "bigint" && value >= BigInt(Number.MIN_SAFE_INTEGER) && value <= BigInt(Number.MAX_SAFE_INTEGER)) {
    return Number(value);
  }
  return value;
}

/** The little-endian float32 values of a bin field as a Float32Array of `count` values. */
export function f32(bin, count, field = "bin") {
  if (!(bin instanceof Uint8Array)) throw new ProtocolError(field, `expected bin (float32 array), got ${typeName(bin)}`);
  if (bin.byteLength !== 4 * count) {
    throw new ProtocolError(field, `expected ${4 * count} bytes (float32 x ${count}), got ${bin.byteLength}`);
  }
  if (LITTLE_ENDIAN) return new Float32Array(Uint8Array.prototype.slice.call(bin).buffer);
  const view = new DataView(bin.buffer, bin.byteOffset, bin.byteLength);
  const out = new Float32Array(count);
  for (let i = 0; i < count; i++) out[i] = view.getFloat32(4 * i, true);
  return out;
}

function requireFinite(values, field) {
  for (let i = 0; i < values.length; i++) {
    if (!Number.isFinite(values[i])) throw new ProtocolError(field, "contains NaN or infinity");
  }
}

/** Every 4 values of `q` form a unit quaternion (within the tolerance); `mask` picks some. */
function requireUnit(q, field, mask = null) {
  for (let i = 0; i < q.length / 4; i++) {
    if (mask !== null && !mask[i]) continue;
    const [w, x, y, z] = q.subarray(4 * i, 4 * i + 4);
    if (!(Math.abs(Math.sqrt(w * w + x * x + y * y + z * z) - 1) <= QUATERNION_NORM_TOLERANCE)) {
      throw new ProtocolError(field, "quaternion is not of unit length");
    }
  }
}

function checkVersion(f) {
  const v = f.list("v");
  if (v.length !== 2 || v.some((x) => checkIntOrNull(x) === null || x < 0)) {
    throw new ProtocolError("v", `expected [major, minor] non-negative ints, got ${JSON.stringify(v, jsonSafe)}`);
  }
  if (Number(v[0]) !== SCHEMA_MAJOR) {
    throw new ProtocolError("v", `unsupported schema major version ${v[0]} (this client reads ${SCHEMA_MAJOR}.x)`);
  }
  return [Number(v[0]), Number(v[1])];
}

function checkIntOrNull(x) {
  return (typeof x === "number" && Number.isInteger(x)) || typeof x === "bigint" ? x : null;
}

function jsonSafe(_key, value) {
  return typeof value === "bigint" ? value.toString() : value;
}

function stamps(f) {
  const out = {};
  if (f === null) return out;
  for (const [wire, key] of Object.entries(STAMPS)) {
    const value = f.bigint(wire, { optional: true });
    if (value !== null) out[key] = value;
  }
  return out;
}

// ------------------------------------------------------------------------ messages

function actions(f) {
  return f.maps("actions", { optional: true }).map((a) => ({
    name: a.str("name"), kind: a.str("kind"), state: a.str("state"),
    weight: a.float("weight", { min: 0, max: 1 }),
  }));
}

/**
 * A posture (docs/protocol.md 4.1) from its payload map. Arrays are Float32Arrays:
 * `dof` (nDof), `gmPosition` (3, m), `gmQuaternion` (4, w x y z), `joints` (nNodes x 3,
 * row after row, or null), `bones` (nBones x 4, w x y z, or null) with `bonesRoot` (3)
 * and `boneIndices` (Int32Array, null: every bone of the skeleton's list in order).
 */
export function decodePosture(data) {
  const f = new Fields(data);
  const version = checkVersion(f);
  const nDof = f.int("n_dof", { max: MAX_COUNT });
  let nNodes = null;
  let joints = null;
  if (f.has("joints")) {
    nNodes = f.int("n_nodes", { max: MAX_COUNT });
    joints = f.f32("joints", 3 * nNodes);
  }
  const gmQuaternion = f.f32("gm_quaternion", 4);
  requireUnit(gmQuaternion, "gm_quaternion");
  const posture = {
    kind: "posture",
    version,
    agent: f.agentName("agent"),
    seq: f.int("seq"),
    skeletonVersion: f.int("skeleton_version"),
    nDof,
    dof: f.f32("dof", nDof),
    gmPosition: f.f32("gm_position", 3),
    gmQuaternion,
    nNodes,
    joints,
    actions: actions(f),
    stamps: stamps(f.map("stamps", { optional: true })),
    nBones: null,
    bones: null,
    bonesRoot: null,
    boneIndices: null,
    bonesRig: null,
  };
  if (f.has("bones")) {
    const n = f.int("n_bones", { max: MAX_COUNT });
    posture.nBones = n;
    posture.bones = f.f32("bones", 4 * n);
    requireUnit(posture.bones, "bones");
    posture.bonesRoot = f.f32("bones_root", 3);
    if (f.has("bone_indices")) {
      const indices = f.intArray("bone_indices", n, 0, MAX_COUNT);
      for (let i = 1; i < n; i++) {
        if (indices[i] <= indices[i - 1]) throw new ProtocolError("bone_indices", "expected increasing bone indices");
      }
      posture.boneIndices = indices;
    }
    posture.bonesRig = f.str("bones_rig", { optional: true });
  }
  return posture;
}

/**
 * A skeleton (docs/protocol.md 4.2) from its payload map. Node arrays have nNodes
 * entries (parents first), DOF arrays nDof; `offsets` is nNodes x 16 float32 (each a 4x4
 * row-major matrix), `dofAxes` nDof x 3, `dofLimits` nDof x 2; `bones` the bone tree
 * (`names`, `parents`, `offsets` nBones x 3, `nodes`, `rig`) or null.
 */
export function decodeSkeleton(data) {
  const f = new Fields(data);
  const version = checkVersion(f);
  const n = f.int("n_nodes", { max: MAX_COUNT });
  const d = f.int("n_dof", { max: MAX_COUNT });
  const parents = f.intArray("parents", n, -1, n - 1);
  let roots = 0;
  parents.forEach((p, i) => {
    if (p >= i) throw new ProtocolError(`parents[${i}]`, `parent ${p} does not precede node ${i}`);
    if (p === -1) roots += 1;
  });
  if (n && roots !== 1) throw new ProtocolError("parents", "expected exactly one root (parent -1)");
  const skeleton = {
    kind: "skeleton",
    version,
    agent: f.agentName("agent"),
    seq: f.int("seq"),
    skeletonVersion: f.int("skeleton_version"),
    skeletonName: f.str("skeleton_name"),
    nNodes: n,
    nDof: d,
    nodeNames: f.strList("node_names", n),
    parents,
    nodeTypes: f.intArray("node_types", n, 0, 3),
    nodeDof: f.intArray("node_dof", n, -1, d - 1),
    offsets: f.f32("offsets", 16 * n),
    gmNode: f.int("gm_node", { min: -1, max: n - 1 }),
    dofNames: f.strList("dof_names", d),
    dofNodes: f.intArray("dof_nodes", d, 0, n - 1),
    dofAxes: f.f32("dof_axes", 3 * d),
    dofLimits: f.f32("dof_limits", 2 * d),
    restDof: f.f32("rest_dof", d),
    joints: f.maps("joints", { optional: true }).map((j) => ({
      name: j.str("name"), dofs: j.intArray("dofs", null, 0, d - 1),
      node: j.int("node", { max: n - 1 }), bodyPart: j.str("body_part"),
    })),
    bodyParts: {},
    segments: {},
    geometries: f.maps("geometries", { optional: true }).map((g) => {
      const size = g.get("size", false);
      if (!(size instanceof Uint8Array) || size.byteLength % 4) {
        throw new ProtocolError(g.name("size"), "expected bin of float32 values");
      }
      return {
        name: g.str("name"), shape: g.str("shape"), node: g.int("node", { max: n - 1 }),
        size: g.f32("size", size.byteLength / 4), offset: g.f32("offset", 16),
      };
    }),
    bones: null,
  };
  const parts = f.map("body_parts", { optional: true });
  if (parts !== null) {
    for (const key of Object.keys(parts.data)) skeleton.bodyParts[key] = parts.intArray(key, null, 0, d - 1);
  }
  const segments = f.map("segments", { optional: true });
  if (segments !== null) {
    for (const key of Object.keys(segments.data)) skeleton.segments[key] = segments.int(key, { max: n - 1 });
  }
  if (f.has("bone_names")) {
    const nb = f.int("n_bones", { max: MAX_COUNT });
    const boneParents = f.intArray("bone_parents", nb, -1, nb - 1);
    boneParents.forEach((p, i) => {
      if (p >= i || (i === 0) !== (p === -1)) {
        throw new ProtocolError("bone_parents", "expected parents first, bone 0 the only root");
      }
    });
    skeleton.bones = {
      names: f.strList("bone_names", nb),
      parents: boneParents,
      offsets: f.f32("bone_offsets", 3 * nb),
      nodes: f.intArray("bone_nodes", nb, 0, n - 1),
      rig: f.str("bones_rig", { optional: true }),
    };
  }
  return skeleton;
}

/**
 * The readings of one device frame (docs/protocol.md 4.3), tracker frame: `orientations`
 * nSensors x 4 (w x y z), `positions` nSensors x 3 or null, `valid` booleans; readings of
 * invalid sensors are meaningless (may be NaN).
 */
export function decodeSensors(data) {
  const f = new Fields(data);
  const version = checkVersion(f);
  const n = f.int("n_sensors", { max: MAX_COUNT });
  const rawValid = f.get("valid", false);
  if (!(rawValid instanceof Uint8Array) || rawValid.byteLength !== n) {
    throw new ProtocolError("valid", `expected bin of ${n} bytes (one 0/1 byte per sensor)`);
  }
  if (rawValid.some((b) => b > 1)) throw new ProtocolError("valid", "bytes must be 0 or 1");
  const valid = Array.from(rawValid, (b) => b === 1);
  const orientations = f.f32("orientations", 4 * n, { finite: false });
  const positions = f.f32("positions", 3 * n, { optional: true, finite: false });
  for (let i = 0; i < n; i++) {
    if (!valid[i]) continue;
    requireFinite(orientations.subarray(4 * i, 4 * i + 4), "orientations");
    if (positions !== null) requireFinite(positions.subarray(3 * i, 3 * i + 3), "positions");
  }
  requireUnit(orientations, "orientations", valid);
  return {
    kind: "sensors",
    version,
    device: f.agentName("device"),
    seq: f.int("seq"),
    nSensors: n,
    orientations,
    positions,
    valid,
    deviceTime: f.float("device_time", { optional: true }),
    stamps: stamps(f.map("stamps", { optional: true })),
  };
}

/**
 * The periodic status (docs/protocol.md 4.4): `devices`, `agents` (with their actions),
 * `daemon` (uptimeS, loopRateHz, published, dropped, late). The optional maps this client
 * does not model (an agent's buffer, calibration, outputs; the daemon's control and
 * recordings counters) are passed on as they came, under their wire names in `extra`.
 */
export function decodeStatus(data) {
  const f = new Fields(data);
  const version = checkVersion(f);
  const daemon = f.map("daemon");
  return {
    kind: "status",
    version,
    seq: f.int("seq"),
    devices: f.maps("devices").map((d) => ({
      name: d.str("name"), model: d.str("model"), state: d.str("state"),
      rateHz: d.float("rate_hz", { min: 0 }), frames: d.int("frames"),
      faults: d.countMap("faults"),
      lastFrameAgeS: d.float("last_frame_age_s", { optional: true, min: 0 }),
    })),
    agents: f.maps("agents").map((a) => ({
      name: a.agentName("name"),
      actions: a.maps("actions").map((x) => ({
        name: x.str("name"), kind: x.str("kind"), state: x.str("state"),
        weight: x.float("weight", { min: 0, max: 1 }),
        priority: x.int("priority", { min: -(2 ** 31), max: 2 ** 31 - 1 }),
        mode: x.str("mode"),
      })),
      extra: pick(a.data, ["buffer", "calibration", "waiting_for_calibration", "outputs"]),
    })),
    daemon: {
      uptimeS: daemon.float("uptime_s", { min: 0 }),
      loopRateHz: daemon.float("loop_rate_hz", { min: 0 }),
      published: daemon.countMap("published"),
      dropped: daemon.int("dropped"),
      late: daemon.int("late"),
      extra: pick(daemon.data, ["control", "recordings"]),
    },
    stamps: stamps(f.map("stamps", { optional: true })),
  };
}

function pick(data, keys) {
  const out = {};
  for (const key of keys) if (Object.hasOwn(data, key) && data[key] !== null) out[key] = data[key];
  return out;
}

const DECODERS = Object.freeze({
  posture: decodePosture, skeleton: decodeSkeleton, sensors: decodeSensors, status: decodeStatus,
});
