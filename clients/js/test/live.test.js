// The client against a running demo (testing/demo.js): over ZeroMQ and through the
// viewer's WebSocket bridge, checked against what Python's mocapd.protocol decodes from
// the very same frames. Every wait has a deadline; nothing depends on timing.
import assert from "node:assert/strict";
import { mkdtemp, rm, writeFile } from "node:fs/promises";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { after, before, describe, it } from "node:test";

import { MocapClient, connect, decodeFrame, forwardKinematics } from "../src/index.js";
import { AGENT, helper, startDemo, waitFor } from "../testing/demo.js";

const DEADLINE = 60_000;
let demo;
let folder;

before(async () => {
  demo = await startDemo();
  folder = await mkdtemp(join(tmpdir(), "mocapd-js-"));
});

after(async () => {
  await demo?.stop();
  if (folder) await rm(folder, { recursive: true, force: true });
});

/** The postures that follow, each with its raw frame, until `count` carried bones. */
function collect(client, count) {
  const seen = [];
  return new Promise((resolve, reject) => {
    const timer = setTimeout(() => { stop(); reject(new Error(`${seen.length} postures within ${DEADLINE} ms`)); }, DEADLINE);
    const stop = client.on("posture", (posture, event) => {
      seen.push({ posture, raw: Uint8Array.from(event.raw), skeleton: event.skeleton });
      if (seen.length >= count && posture.bones !== null && event.skeleton !== null) {
        clearTimeout(timer);
        stop();
        resolve(seen);
      }
    });
  });
}

function increasing(postures) {
  for (let i = 1; i < postures.length; i++) {
    assert.ok(postures[i].posture.seq > postures[i - 1].posture.seq,
      `seq ${postures[i].posture.seq} after ${postures[i - 1].posture.seq}`);
  }
}

describe("over ZeroMQ", () => {
  let client;
  before(async () => {
    client = await connect({ zmq: demo.zmq, topics: ["posture", "skeleton", "sensors", "status"] });
  });
  after(async () => { await client?.close(); });

  it("gets the skeleton as a late joiner and postures that fit it", async () => {
    const skeleton = client.latestSkeleton(AGENT) ?? await client.next("skeleton", (s) => s.agent === AGENT, DEADLINE);
    assert.equal(skeleton.agent, AGENT);
    assert.equal(skeleton.skeletonName, "humanoid");
    assert.equal(skeleton.dofNames.length, skeleton.nDof);
    assert.equal(skeleton.nodeNames.length, skeleton.nNodes);
    assert.equal(skeleton.offsets.length, 16 * skeleton.nNodes);
    assert.ok(skeleton.bones !== null && skeleton.bones.names[0] === "global_motion");
    const postures = await collect(client, 30);
    assert.deepEqual(client.agentNames(), [AGENT]);
    for (const { posture, skeleton: interpreting } of postures) {
      assert.equal(posture.agent, AGENT);
      assert.equal(posture.dof.length, posture.nDof);
      if (interpreting !== null) {
        assert.equal(interpreting.skeletonVersion, posture.skeletonVersion);
        assert.equal(posture.nDof, interpreting.nDof);
      }
    }
    increasing(postures);
    assert.deepEqual(client.errors, {});
    assert.equal(client.restarts[`posture.${AGENT}`] ?? 0, 0);
  });

  it("decodes a posture and a skeleton as Python's mocapd.protocol does", async () => {
    const postures = await collect(client, 1);
    const { posture, raw, skeleton } = postures.at(-1);
    const framePath = join(folder, `posture-${posture.seq}.bin`);
    await writeFile(framePath, raw);
    const skeletonFrame = await new Promise((resolve, reject) => {
      const timer = setTimeout(() => reject(new Error("no skeleton frame")), DEADLINE);
      const stop = client.on("skeleton", (s, event) => {
        if (s.skeletonVersion !== posture.skeletonVersion) return;
        clearTimeout(timer);
        stop();
        resolve(Uint8Array.from(event.raw));
      });
      client.transport.requestSkeleton(AGENT); // the XPUB answers with the skeleton
    });
    const skeletonPath = join(folder, "skeleton.bin");
    await writeFile(skeletonPath, skeletonFrame);
    const python = await helper("decode", framePath, skeletonPath);
    const expected = python.message;
    assert.equal(python.topic, `posture.${AGENT}`);
    assert.equal(String(posture.seq), expected.seq);
    assert.equal(String(posture.skeletonVersion), expected.skeleton_version);
    assert.deepEqual(Array.from(posture.dof), expected.dof);
    assert.deepEqual(Array.from(posture.gmPosition), expected.gm_position);
    assert.deepEqual(Array.from(posture.gmQuaternion), expected.gm_quaternion);
    assert.deepEqual(Array.from(posture.joints), expected.joints);
    assert.deepEqual(Array.from(posture.bones), expected.bones);
    assert.deepEqual(Array.from(posture.bonesRoot), expected.bones_root);
    assert.deepEqual(posture.actions, expected.actions.map((a) => ({ ...a })));
    for (const [wire, key] of [["publish_ns", "publishNs"], ["publish_wall_ns", "publishWallNs"], ["receive_ns", "receiveNs"]]) {
      if (expected.stamps[wire] !== null) assert.equal(String(posture.stamps[key]), expected.stamps[wire]);
    }
    // The bones rebuilt here are where Python's forward_kinematics puts them.
    const mine = forwardKinematics(decodeFrame(skeletonFrame).message, posture);
    assert.equal(mine.length, python.forward_kinematics.length);
    mine.forEach((v, i) => assert.ok(Math.abs(v - python.forward_kinematics[i]) < 1e-9, `coordinate ${i}`));
    // ... and where the daemon's joints are (float32 rounding).
    const nodes = skeleton.bones.nodes;
    nodes.forEach((node, k) => {
      for (let i = 0; i < 3; i++) {
        assert.ok(Math.abs(mine[3 * k + i] - posture.joints[3 * node + i]) < 1e-5, `bone ${k}`);
      }
    });
  });

  it("gets the status and the sensor readings", async () => {
    const status = await client.next("status", () => true, DEADLINE);
    assert.ok(status.devices.some((d) => d.name === "flock" && d.frames > 0));
    const agent = status.agents.find((a) => a.name === AGENT);
    assert.ok(agent && agent.actions.length > 0);
    assert.ok(status.daemon.uptimeS > 0);
    assert.equal(typeof status.stamps.publishNs, "bigint");
    assert.equal(client.latestStatus(), status);
    const sensors = await client.next("sensors", () => true, DEADLINE);
    assert.equal(sensors.device, "flock");
    assert.equal(sensors.orientations.length, 4 * sensors.nSensors);
    assert.equal(sensors.valid.length, sensors.nSensors);
  });
});

describe("through the viewer's WebSocket bridge", () => {
  it("gets the cached skeleton first, then postures byte for byte as over ZeroMQ", async (t) => {
    if (!demo.ws) { t.skip("no bridge (MOCAPD_WS unset)"); return; }
    const direct = new MocapClient({ agents: [AGENT] });
    const byZmq = new Map();
    direct.on("posture", (p, event) => byZmq.set(p.seq, Uint8Array.from(event.raw)));
    await direct.connect({ zmq: demo.zmq });
    const bridged = new MocapClient({ agents: [AGENT] });
    const order = [];
    bridged.on("message", (m) => order.push(m.kind));
    const byWs = [];
    bridged.on("posture", (p, event) => byWs.push({ posture: p, raw: Uint8Array.from(event.raw), skeleton: event.skeleton }));
    try {
      await bridged.connect({ ws: demo.ws, timeoutMs: DEADLINE });
      await waitFor(() => byWs.filter((x) => byZmq.has(x.posture.seq)).length >= 10, DEADLINE, "postures over both");
      assert.equal(order[0], "skeleton"); // the bridge sends its cached skeleton first
      assert.ok(bridged.latestSkeleton(AGENT).bones !== null);
      assert.ok(["hello", "bridge"].includes(bridged.latestBridge()?.type), "the bridge's JSON");
      increasing(byWs);
      let compared = 0;
      for (const { posture, raw, skeleton } of byWs) {
        assert.ok(skeleton === null || skeleton.nDof === posture.nDof);
        if (!byZmq.has(posture.seq)) continue;
        assert.deepEqual(raw, byZmq.get(posture.seq), `posture ${posture.seq}`);
        compared += 1;
      }
      assert.ok(compared >= 10);
      assert.deepEqual(bridged.errors, {});
    } finally {
      await bridged.close();
      await direct.close();
    }
    assert.equal(bridged.state, "closed");
  });
});
