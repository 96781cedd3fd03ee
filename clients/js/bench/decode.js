// How long decodeFrame takes (every check included) for the humanoid's postures:
// 128 DOF alone, then with the joints of its 142 nodes and its 69 bones.
// node bench/decode.js [iterations]
import { encode } from "@msgpack/msgpack";

import { decodeFrame } from "../src/index.js";

const iterations = Number(process.argv[2] ?? 20_000);

function bin(count, fill) {
  return new Uint8Array(Float32Array.from({ length: count }, (_, i) => fill(i)).buffer);
}

function frame(payload) {
  const topic = new TextEncoder().encode("posture.performer\0");
  const body = encode(payload, { useBigInt64: true });
  const out = new Uint8Array(topic.length + body.length);
  out.set(topic, 0);
  out.set(body, topic.length);
  return out;
}

const base = {
  v: [1, 1], seq: 1, agent: "performer", skeleton_version: 1, n_dof: 128,
  dof: bin(128, (i) => 0.01 * i), gm_position: bin(3, () => 0.5), gm_quaternion: bin(4, (i) => (i ? 0 : 1)),
  actions: [{ name: "live", kind: "live-mocap", state: "active", weight: 1.0 },
    { name: "breath", kind: "breathing", state: "active", weight: 1.0 }],
  stamps: { sample_ns: 1n << 40n, receive_ns: 1n << 40n, publish_ns: 1n << 41n, publish_wall_ns: 1798052953231253425n },
};
const cases = {
  "128 DOF": base,
  "+ 142 joints, 69 bones": {
    ...base, n_nodes: 142, joints: bin(426, (i) => 0.001 * i),
    n_bones: 69, bones: bin(276, (i) => (i % 4 ? 0 : 1)), bones_root: bin(3, () => 0),
  },
};
for (const [name, payload] of Object.entries(cases)) {
  const bytes = frame(payload);
  for (let i = 0; i < 2000; i++) decodeFrame(bytes);
  const start = process.hrtime.bigint();
  for (let i = 0; i < iterations; i++) decodeFrame(bytes);
  const us = Number(process.hrtime.bigint() - start) / iterations / 1000;
  console.log(`${name} (${bytes.length} B): ${us.toFixed(1)} us per frame, ${Math.round(1e6 / us)} frames/s`);
}
