// One agent drawn from its skeleton message (docs/protocol.md 4.2) and moved by its
// postures (4.1) with the protocol's forward kinematics: for each node, parents first,
// local = offset (the static parent-to-node transform), times R(axis, dof) for a one-DOF
// node, or times the Global Motion matrix [R(q), p] for the GM node; global = global of
// the parent times local. Each node is a three.js Object3D with that local matrix, so
// what is drawn is exactly that product.
import * as THREE from "three";
import { f32 } from "./stream.js";

const COLOURS = [0x8fb8de, 0xe0a872, 0x9ed49a, 0xd99ad4, 0xe3d37a, 0x7fd3d0];

function rowMajor(values, offset = 0) {
  const m = new THREE.Matrix4();
  const v = values;
  const o = offset;
  m.set(v[o], v[o + 1], v[o + 2], v[o + 3], v[o + 4], v[o + 5], v[o + 6], v[o + 7],
        v[o + 8], v[o + 9], v[o + 10], v[o + 11], v[o + 12], v[o + 13], v[o + 14], v[o + 15]);
  return m;
}

function shapeGeometry(shape, size) {
  switch (shape) {
    case "sphere": return new THREE.SphereGeometry(size[0], 20, 14);
    case "box": return new THREE.BoxGeometry(size[0], size[1], size[2]);
    case "capsule": return new THREE.CapsuleGeometry(size[0], size[1], 6, 14);
    case "cylinder": return new THREE.CylinderGeometry(size[0], size[0], size[1], 18);
    default: return null;
  }
}

export class AgentView {
  constructor(scene, message, index) {
    this.name = message.agent;
    this.scene = scene;
    this.colour = COLOURS[index % COLOURS.length];
    this.build(message);
    this.lastPostureAt = null;
    this.appliedSeq = null;
    this.postures = 0;
    this.gaps = 0;
    this.lastSeq = null;
    this.actions = [];
    this.stamps = [];
    this.jointDeviation = null;
    this.versionMismatch = 0;
  }

  build(m) {
    if (this.group) this.dispose();
    this.skeleton = m;
    this.version = m.skeleton_version;
    const n = m.n_nodes;
    this.parents = m.parents;
    this.nodeTypes = m.node_types;
    this.nodeDof = m.node_dof;
    this.gmNode = m.gm_node;
    const offsets = f32(m.offsets);
    const axes = f32(m.dof_axes);
    this.offsets = [];
    this.axes = [];
    for (let i = 0; i < n; i++) this.offsets.push(rowMajor(offsets, 16 * i));
    for (let d = 0; d < m.n_dof; d++) {
      this.axes.push(new THREE.Vector3(axes[3 * d], axes[3 * d + 1], axes[3 * d + 2]).normalize());
    }
    this.group = new THREE.Group();
    this.group.name = `agent:${this.name}`;
    this.nodes = [];
    for (let i = 0; i < n; i++) {
      const node = new THREE.Object3D();
      node.name = m.node_names[i];
      node.matrixAutoUpdate = false;
      node.matrix.copy(this.offsets[i]);
      (this.parents[i] < 0 ? this.group : this.nodes[this.parents[i]]).add(node);
      this.nodes.push(node);
    }
    const material = new THREE.MeshStandardMaterial({ color: this.colour, roughness: 0.6,
                                                       metalness: 0.05 });
    this.material = material;
    for (const g of m.geometries || []) {
      const geometry = shapeGeometry(g.shape, f32(g.size));
      if (geometry === null) continue;
      const mesh = new THREE.Mesh(geometry, material);
      mesh.name = `geometry:${g.name}`;
      mesh.matrixAutoUpdate = false;
      mesh.matrix.copy(rowMajor(f32(g.offset)));
      this.nodes[g.node].add(mesh);
    }
    // Joints: a dot at the last node of each named joint (every one-DOF node if none).
    this.jointNodes = new Map();
    for (const j of m.joints || []) this.jointNodes.set(j.name, j.node);
    const dots = this.jointNodes.size ? [...new Set(this.jointNodes.values())]
      : this.nodeTypes.map((t, i) => (t === 1 ? i : -1)).filter((i) => i >= 0);
    const dotGeometry = new THREE.SphereGeometry(0.012, 10, 8);
    const dotMaterial = new THREE.MeshBasicMaterial({ color: 0xffffff });
    for (const i of dots) this.nodes[i].add(new THREE.Mesh(dotGeometry, dotMaterial));
    // Sticks from each node to its parent (what a skeleton without shapes shows).
    const sticks = new THREE.BufferGeometry();
    this.stickPositions = new Float32Array(6 * n);
    sticks.setAttribute("position", new THREE.BufferAttribute(this.stickPositions, 3));
    this.sticks = new THREE.LineSegments(sticks, new THREE.LineBasicMaterial({ color: 0xd0d8e0 }));
    this.sticks.frustumCulled = false;
    this.scene.add(this.sticks);
    this.scene.add(this.group);
    this.segments = m.segments || {};
    this.group.visible = false;  // until its first posture
    this.sticks.visible = false;
  }

  dispose() {
    this.scene.remove(this.group);
    this.scene.remove(this.sticks);
    this.group.traverse((o) => { if (o.geometry) o.geometry.dispose(); });
    this.sticks.geometry.dispose();
  }

  /** The node index of a joint, segment or node name (-1 if none). */
  nodeIndex(name) {
    if (this.jointNodes.has(name)) return this.jointNodes.get(name);
    if (name in this.segments) return this.segments[name];
    return this.skeleton.node_names.indexOf(name);
  }

  /** Apply one posture payload; false when it belongs to another skeleton version. */
  apply(p) {
    if (p.skeleton_version !== this.version || p.n_dof !== this.skeleton.n_dof) {
      this.versionMismatch += 1;
      return false;
    }
    const dof = f32(p.dof);
    const pos = f32(p.gm_position);
    const q = f32(p.gm_quaternion);
    const gm = new THREE.Matrix4().compose(new THREE.Vector3(pos[0], pos[1], pos[2]),
      new THREE.Quaternion(q[1], q[2], q[3], q[0]).normalize(), new THREE.Vector3(1, 1, 1));
    const rot = new THREE.Matrix4();
    for (let i = 0; i < this.nodes.length; i++) {
      const local = this.nodes[i].matrix.copy(this.offsets[i]);
      if (i === this.gmNode) {
        local.multiply(gm);
      } else if (this.nodeTypes[i] === 1 && this.nodeDof[i] >= 0) {
        const d = this.nodeDof[i];
        local.multiply(rot.makeRotationAxis(this.axes[d], dof[d]));
      }
    }
    this.group.updateMatrixWorld(true);
    const world = this.nodes.map((node) => new THREE.Vector3().setFromMatrixPosition(node.matrixWorld));
    for (let i = 0; i < world.length; i++) {
      const a = world[i];
      const b = this.parents[i] < 0 ? a : world[this.parents[i]];
      this.stickPositions.set([a.x, a.y, a.z, b.x, b.y, b.z], 6 * i);
    }
    this.sticks.geometry.attributes.position.needsUpdate = true;
    this.sticks.geometry.computeBoundingSphere();
    // The posture's own joint positions, when it carries them, against the page's FK.
    const joints = p.joints ? f32(p.joints) : null;
    if (joints && joints.length === 3 * world.length) {
      let worst = 0;
      for (let i = 0; i < world.length; i++) {
        const w = world[i];
        worst = Math.max(worst, Math.hypot(w.x - joints[3 * i], w.y - joints[3 * i + 1],
                                           w.z - joints[3 * i + 2]));
      }
      this.jointDeviation = worst;
    }
    this.world = world;
    this.appliedSeq = p.seq;
    this.group.visible = true;
    this.sticks.visible = true;
    return true;
  }

  /** Note a received posture (rates, gaps, actions, stamps), applied or not. */
  received(p, now) {
    if (this.lastSeq !== null && p.seq > this.lastSeq + 1) this.gaps += p.seq - this.lastSeq - 1;
    this.lastSeq = p.seq;
    this.lastPostureAt = now;
    this.postures += 1;
    this.actions = (p.actions || []).map((a) => ({ name: a.name, kind: a.kind, state: a.state,
                                                   weight: a.weight }));
    const s = p.stamps || {};
    this.stamps.push({ t: now, s, wallAgeMs: s.publish_wall_ns === undefined ? null
      : Date.now() - Number(s.publish_wall_ns) / 1e6 });
    while (this.stamps.length && this.stamps[0].t < now - 1000) this.stamps.shift();
  }

  setStale(stale) {
    this.material.transparent = stale;
    this.material.opacity = stale ? 0.35 : 1.0;
  }
}
