// mocapd viewer: the daemon's agents live in 3D (docs/viewer.md).
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { AgentView } from "./agent.js";
import { renderAgents, renderConnection, renderDaemon, renderDevices, renderLatency,
         stageLatencies } from "./panel.js";
import { SensorView } from "./sensors.js";
import { Stream } from "./stream.js";

const NO_DATA_MS = 1000;
const PANEL_MS = 250;

const viewer = {
  agents: new Map(),
  pending: new Map(),
  frames: 0,
  rendered: 0,
  withoutSkeleton: 0,
  status: null,
  bridge: null,
  hello: null,
  lastPostureAt: null,
  noData: true,
  webgl: null,
  renderMs: null,
};

const view = document.getElementById("view");
const banner = document.getElementById("banner");
const sensorView = new SensorView(document.getElementById("sensors"));

let renderer = null;
let scene = null;
let camera = null;
let controls = null;

function initScene() {
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true });
  } catch (error) {
    viewer.webgl = String(error);
    return;
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(0x1d2127);
  view.prepend(renderer.domElement);
  scene = new THREE.Scene();
  scene.add(new THREE.HemisphereLight(0xffffff, 0x404850, 2.0));
  const sun = new THREE.DirectionalLight(0xffffff, 1.5);
  sun.position.set(2, 4, 3);
  scene.add(sun);
  const grid = new THREE.GridHelper(10, 20, 0x5a6270, 0x3a414c);
  scene.add(grid);
  const axes = new THREE.AxesHelper(1.0);  // world X red, Y (up) green, Z blue
  axes.position.y = 0.001;
  scene.add(axes);
  camera = new THREE.PerspectiveCamera(45, 1, 0.05, 200);
  camera.position.set(2.6, 1.9, 3.4);
  controls = new OrbitControls(camera, renderer.domElement);
  controls.target.set(0, 0.9, 0);
  controls.update();
  new ResizeObserver(resize).observe(view);
  resize();
}

function resize() {
  if (!renderer) return;
  const w = Math.max(view.clientWidth, 1);
  const h = Math.max(view.clientHeight, 1);
  renderer.setSize(w, h, false);
  renderer.domElement.style.width = "100%";
  renderer.domElement.style.height = "100%";
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
}

function onFrame(frame) {
  const now = performance.now();
  viewer.frames += 1;
  const p = frame.payload;
  if (frame.kind === "skeleton") {
    const agent = viewer.agents.get(frame.name);
    if (!agent) {
      if (scene) viewer.agents.set(frame.name, new AgentView(scene, p, viewer.agents.size));
    } else if (agent.version !== p.skeleton_version) {
      agent.build(p);
    }
  } else if (frame.kind === "posture") {
    const agent = viewer.agents.get(frame.name);
    if (!agent) { viewer.withoutSkeleton += 1; return; }
    agent.received(p, now);
    viewer.pending.set(frame.name, p);
    viewer.lastPostureAt = now;
  } else if (frame.kind === "status") {
    viewer.status = p;
  } else if (frame.kind === "sensors") {
    document.getElementById("sensors-section").hidden = false;
    if (scene) sensorView.update(frame.name, p);
  }
}

function onBridge(message) {
  if (message.type === "hello") viewer.hello = message;
  else if (message.type === "bridge") viewer.bridge = message;
}

function onState() {
  updateBanner();
}

function updateBanner() {
  const now = performance.now();
  viewer.noData = viewer.lastPostureAt === null || now - viewer.lastPostureAt > NO_DATA_MS;
  let text = null;
  if (viewer.webgl) text = `WebGL unavailable: ${viewer.webgl}`;
  else if (stream.state !== "connected") text = "bridge unreachable: reconnecting…";
  else if (viewer.noData) text = viewer.agents.size ? "no data" : "no data: waiting for the daemon";
  banner.hidden = text === null;
  if (text !== null) banner.textContent = text;
}

function animate() {
  requestAnimationFrame(animate);
  for (const [name, p] of viewer.pending) viewer.agents.get(name)?.apply(p);
  viewer.pending.clear();
  const now = performance.now();
  for (const agent of viewer.agents.values()) {
    agent.setStale(agent.lastPostureAt === null || now - agent.lastPostureAt > NO_DATA_MS);
  }
  if (!renderer) return;
  const t0 = performance.now();
  controls.update();
  renderer.render(scene, camera);
  sensorView.render();
  viewer.renderMs = performance.now() - t0;
  viewer.rendered += 1;
}

function refreshPanel() {
  updateBanner();
  const now = performance.now();
  renderConnection(document.getElementById("connection"), { ...viewer, stream });
  renderDevices(document.getElementById("devices"), viewer.status);
  renderAgents(document.getElementById("agents"), viewer.agents, now);
  renderLatency(document.getElementById("latency"), viewer.agents);
  renderDaemon(document.getElementById("daemon"), viewer.status);
  const text = document.getElementById("sensors-text");
  text.textContent = sensorView.summary();
}

const wsUrl = new URL("ws", window.location.href);
wsUrl.protocol = wsUrl.protocol === "https:" ? "wss:" : "ws:";
const stream = new Stream(wsUrl.href, { onFrame, onBridge, onState });

// The hook tests (and curious users, in the console) read the page through.
window.mocapdViewer = {
  get frames() { return viewer.frames; },
  get rendered() { return viewer.rendered; },
  get renderMs() { return viewer.renderMs; },
  get state() { return stream.state; },
  get noData() { return viewer.noData; },
  get connects() { return stream.connects; },
  agents: () => [...viewer.agents.keys()],
  /** World position [x, y, z] of a joint, segment or node as drawn (null if unknown). */
  jointWorldPosition(agent, joint) {
    const a = viewer.agents.get(agent);
    const i = a ? a.nodeIndex(joint) : -1;
    if (i < 0 || !a.world) return null;
    const v = new THREE.Vector3().setFromMatrixPosition(a.nodes[i].matrixWorld);
    return [v.x, v.y, v.z];
  },
  /** Sequence number of the posture drawn last. */
  postureSeq: (agent) => viewer.agents.get(agent)?.appliedSeq ?? null,
  /** Largest distance between the page's FK and the joints the posture carried (m). */
  jointDeviation: (agent) => viewer.agents.get(agent)?.jointDeviation ?? null,
  /** The actions of the latest posture: [{name, kind, state, weight}]. */
  actions: (agent) => viewer.agents.get(agent)?.actions ?? null,
  latency: (agent) => (viewer.agents.has(agent) ? stageLatencies(viewer.agents.get(agent)) : null),
  devices: () => (viewer.status ? viewer.status.devices.map((d) => ({ name: d.name,
    state: d.state, rate_hz: d.rate_hz, faults: d.faults })) : []),
  sensors: () => sensorView.summary(),
  /** A device's sensor axes as drawn: {seq, axes: [{visible, position, quaternion}]}. */
  sensorAxes: (device) => sensorView.drawn(device),
  panelText: () => document.getElementById("panel").innerText,
  bannerText: () => (banner.hidden ? null : banner.textContent),
};

initScene();
stream.connect();
setInterval(refreshPanel, PANEL_MS);
requestAnimationFrame(animate);
