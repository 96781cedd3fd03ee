// Matrices of a posture and the forward kinematics of its bones (docs/protocol.md 4.1,
// "Bones"), as mocapd.protocol.forward_kinematics computes them:
//
//     world[0] = T(bones_root) @ R(bones[0])
//     world[i] = world[bone_parents[i]] @ T(bone_offsets[i]) @ R(bones[i])
//
// Matrices are 4x4 row-major Float64Arrays of 16 (element [r][c] at 4*r + c, column
// vectors: translation at 3, 7, 11), as on the wire.
import { ProtocolError } from "./decode.js";

/** The 3x3 rotation (row-major, 9 values) of a quaternion w, x, y, z (normalised first). */
export function quaternionMatrix(w, x, y, z) {
  const norm = Math.hypot(w, x, y, z);
  w /= norm; x /= norm; y /= norm; z /= norm;
  return [
    1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
    2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
    2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
  ];
}

/** The Global Motion node of a posture as a 4x4 matrix `[[R(gmQuaternion), gmPosition], [0 0 0 1]]`. */
export function gmMatrix(posture) {
  const [w, x, y, z] = posture.gmQuaternion;
  const r = quaternionMatrix(w, x, y, z);
  const p = posture.gmPosition;
  return Float64Array.of(r[0], r[1], r[2], p[0], r[3], r[4], r[5], p[1], r[6], r[7], r[8], p[2], 0, 0, 0, 1);
}

/**
 * The world frames (an array of 4x4 matrices) of the bones `posture` carries, in its
 * order, from the bone tree of `skeleton` (a decoded skeleton message). ProtocolError
 * when either lacks bones, when their rigs differ or a bone comes without its parent.
 */
export function boneTransforms(skeleton, posture) {
  const info = skeleton.bones;
  if (!info) throw new ProtocolError("bone_names", "the skeleton message lists no bones");
  if (!posture.bones) throw new ProtocolError("bones", "the posture carries no bones (set_bones, docs/protocol.md)");
  if ((posture.bonesRig ?? null) !== (info.rig ?? null)) {
    throw new ProtocolError("bones_rig", `the posture's bones are of ${posture.bonesRig ?? "the skeleton"}, `
      + `the skeleton message lists those of ${info.rig ?? "the skeleton"} (a newer one is due)`);
  }
  const nBones = info.names.length;
  const count = posture.bones.length / 4;
  const indices = posture.boneIndices ?? Int32Array.from({ length: nBones }, (_, i) => i);
  if (indices.length !== count || indices.some((b) => b >= nBones)) {
    throw new ProtocolError("bone_indices", `${count} bones do not fit the skeleton's ${nBones}`);
  }
  const where = new Int32Array(nBones).fill(-1);
  indices.forEach((bone, k) => { where[bone] = k; });
  const out = [];
  for (let k = 0; k < count; k++) {
    const bone = indices[k];
    const q = posture.bones.subarray(4 * k, 4 * k + 4);
    const r = quaternionMatrix(q[0], q[1], q[2], q[3]);
    const parent = info.parents[bone];
    const m = new Float64Array(16);
    m[15] = 1;
    if (parent < 0) {
      for (let i = 0; i < 3; i++) {
        for (let j = 0; j < 3; j++) m[4 * i + j] = r[3 * i + j];
        m[4 * i + 3] = posture.bonesRoot[i];
      }
    } else {
      const p = where[parent];
      if (p < 0 || p >= k) {
        throw new ProtocolError("bone_indices", `bone ${info.names[bone]} is sent without its parent ${info.names[parent]}`);
      }
      const pm = out[p];
      const o = info.offsets.subarray(3 * bone, 3 * bone + 3);
      for (let i = 0; i < 3; i++) {
        for (let j = 0; j < 3; j++) {
          m[4 * i + j] = pm[4 * i] * r[j] + pm[4 * i + 1] * r[3 + j] + pm[4 * i + 2] * r[6 + j];
        }
        m[4 * i + 3] = pm[4 * i] * o[0] + pm[4 * i + 1] * o[1] + pm[4 * i + 2] * o[2] + pm[4 * i + 3];
      }
    }
    out.push(m);
  }
  return out;
}

/**
 * World positions (metres; a Float64Array of count x 3) of the bones `posture` carries;
 * bone k is node `skeleton.bones.nodes[index k]`, so its position equals the posture's
 * `joints` of that node when the posture carries joints.
 */
export function forwardKinematics(skeleton, posture) {
  const frames = boneTransforms(skeleton, posture);
  const out = new Float64Array(3 * frames.length);
  frames.forEach((m, k) => { out[3 * k] = m[3]; out[3 * k + 1] = m[7]; out[3 * k + 2] = m[11]; });
  return out;
}
