// Sensor readings (sensors.<device>, docs/protocol.md 4.3) as small axes, in the
// tracker's own frame (the daemon publishes them untransformed), in a view of their own.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { f32 } from "./stream.js";

export class SensorView {
  constructor(canvas) {
    this.canvas = canvas;
    this.devices = new Map();
    this.renderer = null;
    this.framed = false;
  }

  init() {
    this.renderer = new THREE.WebGLRenderer({ canvas: this.canvas, antialias: true });
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    this.renderer.setClearColor(0x1d2127);
    this.scene = new THREE.Scene();
    this.scene.add(new THREE.AxesHelper(0.3));  // the tracker (transmitter) frame
    this.camera = new THREE.PerspectiveCamera(45, this.canvas.width / this.canvas.height, 0.01, 100);
    this.camera.position.set(1.5, 1.2, 1.5);
    this.controls = new OrbitControls(this.camera, this.canvas);
  }

  update(device, p) {
    if (!this.renderer) this.init();
    let entry = this.devices.get(device);
    if (!entry || entry.axes.length !== p.n_sensors) {
      if (entry) this.scene.remove(entry.group);
      const group = new THREE.Group();
      const axes = [];
      for (let i = 0; i < p.n_sensors; i++) {
        const a = new THREE.AxesHelper(0.08);
        group.add(a);
        axes.push(a);
      }
      group.position.x = 0.5 * this.devices.size;  // several devices side by side
      this.scene.add(group);
      entry = { group, axes, message: null };
      this.devices.set(device, entry);
    }
    const q = f32(p.orientations);
    const pos = p.positions ? f32(p.positions) : null;
    const valid = p.valid;
    for (let i = 0; i < p.n_sensors; i++) {
      const a = entry.axes[i];
      a.visible = valid[i] === 1;
      if (!a.visible) continue;
      a.quaternion.set(q[4 * i + 1], q[4 * i + 2], q[4 * i + 3], q[4 * i]);
      if (pos) a.position.set(pos[3 * i], pos[3 * i + 1], pos[3 * i + 2]);
      else a.position.set(0.2 * (i % 4), 0, 0.2 * Math.floor(i / 4));  // orientation only
    }
    entry.message = p;
    if (!this.framed) this.frame();
  }

  frame() {
    const box = new THREE.Box3().setFromObject(this.scene);
    if (box.isEmpty()) return;
    const centre = box.getCenter(new THREE.Vector3());
    const size = Math.max(box.getSize(new THREE.Vector3()).length(), 0.5);
    this.controls.target.copy(centre);
    this.camera.position.copy(centre).add(new THREE.Vector3(0.8, 0.6, 0.8).multiplyScalar(size));
    this.camera.lookAt(centre);
    this.framed = true;
  }

  render() {
    if (!this.renderer) return;
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
  }

  /** What is drawn of a device: the seq of its last reading and per sensor its axes'
   * visibility, position [x, y, z] and orientation [w, x, y, z] in the tracker frame. */
  drawn(device) {
    const e = this.devices.get(device);
    if (!e || !e.message) return null;
    return { seq: e.message.seq, axes: e.axes.map((a) => ({ visible: a.visible,
      position: [a.position.x, a.position.y, a.position.z],
      quaternion: [a.quaternion.w, a.quaternion.x, a.quaternion.y, a.quaternion.z] })) };
  }

  summary() {
    return [...this.devices.entries()].map(([name, e]) => {
      const valid = e.message ? [...e.message.valid].filter((v) => v === 1).length : 0;
      return `${name}: ${valid}/${e.axes.length} sensors valid`;
    }).join("; ");
  }
}
