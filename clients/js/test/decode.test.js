// The decoder and the client without a daemon: frames made here, valid and broken.
import assert from "node:assert/strict";
import { readFile } from "node:fs/promises";
import { createServer } from "node:net";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";
import { describe, it } from "node:test";

import { encode } from "@msgpack/msgpack";
import { WebSocketServer } from "ws";

import {
  MocapClient, ProtocolError, decodeFrame, forwardKinematics, gmMatrix, prefixesFor, subscription,
} from "../src/index.js";

const SRC = join(dirname(fileURLToPath(import.meta.url)), "..", "src");

function bin(values) {
  return new Uint8Array(Float32Array.from(values).buffer);
}

function frame(topic, payload) {
  const body = encode(payload, { useBigInt64: true });
  const out = new Uint8Array(topic.length + 1 + body.length);
  out.set(new TextEncoder().encode(topic), 0);
  out.set(body, topic.length + 1);
  return out;
}

function posture(overrides = {}) {
  return {
    v: [1, 1], seq: 7, agent: "alice", skeleton_version: 1, n_dof: 3,
    dof: bin([0.1, -0.2, 0.3]), gm_position: bin([0, 1, 0]), gm_quaternion: bin([1, 0, 0, 0]),
    actions: [{ name: "live", kind: "live-mocap", state: "active", weight: 1.0 }],
    stamps: { publish_ns: 5n, publish_wall_ns: 1798052953231253425n },
    ...overrides,
  };
}

/** A chain of three nodes, the root the GM node, each bone one node. */
function skeleton(overrides = {}) {
  const identity = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1];
  return {
    v: [1, 1], seq: 1, agent: "alice", skeleton_version: 1, skeleton_name: "chain",
    n_nodes: 3, n_dof: 3, node_names: ["gm", "a", "b"], parents: [-1, 0, 1],
    node_types: [2, 1, 1], node_dof: [-1, 0, 1], offsets: bin([...identity, ...identity, ...identity]),
    gm_node: 0, dof_names: ["x", "y", "z"], dof_nodes: [1, 2, 2],
    dof_axes: bin([0, 0, 1, 0, 0, 1, 1, 0, 0]), dof_limits: bin([-1, 1, -1, 1, -1, 1]),
    rest_dof: bin([0, 0, 0]),
    n_bones: 3, bone_names: ["gm", "a", "b"], bone_parents: [-1, 0, 1],
    bone_offsets: bin([0, 1, 0, 0, 0.5, 0, 0, 0.25, 0]), bone_nodes: [0, 1, 2],
    ...overrides,
  };
}

function refused(payload, field, topic = "posture.alice") {
  assert.throws(() => decodeFrame(frame(topic, payload)), (error) => {
    assert.ok(error instanceof ProtocolError, String(error));
    assert.equal(error.field, field, error.message);
    return true;
  });
}

describe("decodeFrame", () => {
  it("reads a posture: float32 arrays, actions, 64-bit stamps exact", () => {
    const { topic, kind, name, message } = decodeFrame(frame("posture.alice", posture()));
    assert.deepEqual([topic, kind, name], ["posture.alice", "posture", "alice"]);
    assert.deepEqual(Array.from(message.dof), Array.from(Float32Array.from([0.1, -0.2, 0.3])));
    assert.equal(message.stamps.publishWallNs, 1798052953231253425n);
    assert.equal(message.actions[0].kind, "live-mocap");
    assert.equal(message.bones, null);
    assert.deepEqual(Array.from(gmMatrix(message)), [1, 0, 0, 0, 0, 1, 0, 1, 0, 0, 1, 0, 0, 0, 0, 1]);
  });

  it("ignores fields it does not know (a newer minor version)", () => {
    const message = decodeFrame(frame("posture.alice", posture({ v: [1, 9], future: { x: 1 } }))).message;
    assert.deepEqual(message.version, [1, 9]);
  });

  it("refuses what breaks the schema, naming the field", () => {
    refused(posture({ v: [2, 0] }), "v");
    refused(posture({ dof: bin([0.1, 0.2]) }), "dof");
    refused(posture({ dof: bin([0.1, NaN, 0.3]) }), "dof");
    refused(posture({ gm_quaternion: bin([1, 1, 0, 0]) }), "gm_quaternion");
    refused(posture({ seq: -1 }), "seq");
    refused(posture({ seq: 1.5 }), "seq");
    refused(posture({ agent: undefined }), "agent");
    refused(posture({ agent: "bob" }), "agent"); // not the topic's name
    refused(posture({ actions: [{ name: "a", kind: "k", state: "active", weight: 2 }] }), "actions[0].weight");
    refused(posture({ bones: bin([1, 0, 0, 0]), n_bones: 1 }), "bones_root");
    refused(posture({ bones: bin([2, 0, 0, 0]), n_bones: 1, bones_root: bin([0, 0, 0]) }), "bones");
    refused(posture(), "topic", "posture.al.ice");
    refused(posture(), "topic", "pose.alice");
    refused(skeleton({ parents: [-1, 2, 1] }), "parents[1]", "skeleton.alice");
    refused(skeleton({ dof_nodes: [1, 2, 3] }), "dof_nodes[2]", "skeleton.alice");
    refused(skeleton({ bone_parents: [-1, -1, 1] }), "bone_parents", "skeleton.alice");
    assert.throws(() => decodeFrame(new Uint8Array([1, 2, 3])), ProtocolError);
    const truncated = frame("posture.alice", posture());
    assert.throws(() => decodeFrame(truncated.subarray(0, truncated.length - 3)), (e) => e.field === "payload");
  });

  it("rebuilds bone positions from the bones field", () => {
    const sk = decodeFrame(frame("skeleton.alice", skeleton())).message;
    const half = Math.SQRT1_2;
    // bone a turned 90 degrees about z: its child b, 0.25 up in a's frame, goes to -x
    const p = decodeFrame(frame("posture.alice", posture({
      n_bones: 3, bones: bin([1, 0, 0, 0, half, 0, 0, half, 1, 0, 0, 0]), bones_root: bin([0, 1, 0]),
    }))).message;
    const fk = forwardKinematics(sk, p);
    const expected = [0, 1, 0, 0, 1.5, 0, -0.25, 1.5, 0];
    fk.forEach((v, i) => assert.ok(Math.abs(v - expected[i]) < 1e-6, `${i}: ${v}`));
    const subset = decodeFrame(frame("posture.alice", posture({
      n_bones: 2, bones: bin([1, 0, 0, 0, 1, 0, 0, 0]), bones_root: bin([0, 0, 0]), bone_indices: [0, 2],
    }))).message;
    assert.throws(() => forwardKinematics(sk, subset), (e) => e.field === "bone_indices");
    const rig = decodeFrame(frame("posture.alice", posture({
      n_bones: 1, bones: bin([1, 0, 0, 0]), bones_root: bin([0, 0, 0]), bones_rig: "mixamo",
    }))).message;
    assert.throws(() => forwardKinematics(sk, rig), (e) => e.field === "bones_rig");
  });
});

describe("MocapClient without a transport", () => {
  it("counts bad frames, gaps and restarts and keeps going", () => {
    const client = new MocapClient();
    const errors = [];
    client.on("error", (e) => errors.push(e.field));
    client.handleFrame(frame("skeleton.alice", skeleton()));
    for (const seq of [1, 2, 5]) client.handleFrame(frame("posture.alice", posture({ seq })));
    assert.equal(client.handleFrame(frame("posture.alice", posture({ seq: 6, dof: bin([1]) }))), null);
    client.handleFrame(frame("posture.alice", posture({ seq: 1 })));
    // a posture whose DOF count disagrees with the skeleton of its version is dropped
    assert.equal(client.handleFrame(frame("posture.alice", posture({ seq: 2, n_dof: 1, dof: bin([0]) }))), null);
    assert.deepEqual(errors, ["dof", "n_dof"]);
    assert.deepEqual(client.errors, { dof: 1, n_dof: 1 });
    assert.equal(client.gaps["posture.alice"], 2);
    assert.equal(client.restarts["posture.alice"], 1);
    assert.equal(client.latestPosture("alice").seq, 1);
    assert.equal(client.latestSkeleton("alice").nDof, 3);
    // a posture of another skeleton version has no skeleton to interpret it
    const stale = client.handleFrame(frame("posture.alice", posture({ seq: 3, skeleton_version: 2 })));
    assert.equal(client.skeletonFor(stale), null);
  });

  it("subscribes by the protocol's prefixes and drops what it did not ask for", () => {
    assert.equal(subscription("posture", "alice"), "posture.alice\0");
    assert.deepEqual(prefixesFor(["posture", "status", "sensors.flock"], ["alice"]),
      ["posture.alice\0", "status\0", "sensors.flock\0"]);
    assert.throws(() => prefixesFor(["postures"]), ProtocolError);
    const client = new MocapClient({ agents: ["alice"], topics: ["posture"] });
    assert.equal(client.handleFrame(frame("posture.alice2", posture({ agent: "alice2" }))), null);
    assert.equal(client.ignored, 1);
    assert.ok(client.handleFrame(frame("posture.alice", posture())));
  });

  it("loads in a browser: the shared modules import no Node module and not zeromq", async () => {
    for (const file of ["index.js", "client.js", "decode.js", "kinematics.js", "websocket.js"]) {
      const text = await readFile(join(SRC, file), "utf8");
      const imports = [...text.matchAll(/^\s*(?:import|export)\s[^;]*?from\s+"([^"]+)"/gm)].map((m) => m[1]);
      for (const name of imports) {
        assert.ok(name.startsWith("./") || name === "@msgpack/msgpack", `${file} imports ${name}`);
      }
    }
  });
});

function freePort() {
  return new Promise((resolve) => {
    const server = createServer().listen(0, "127.0.0.1", () => {
      const { port } = server.address();
      server.close(() => resolve(port));
    });
  });
}

describe("connect", () => {
  it("takes exactly one transport", async () => {
    await assert.rejects(new MocapClient().connect({}), TypeError);
    await assert.rejects(new MocapClient().connect({ zmq: "tcp://127.0.0.1:1", ws: "ws://127.0.0.1:1/ws" }), TypeError);
  });

  it("says so when no bridge answers, and stops trying", async () => {
    const url = `ws://127.0.0.1:${await freePort()}/ws`;
    const once = new MocapClient();
    await assert.rejects(once.connect({ ws: url, reconnect: false }), /cannot open/);
    const retrying = new MocapClient();
    const states = [];
    retrying.on("state", (s) => states.push(s));
    await assert.rejects(retrying.connect({ ws: url, timeoutMs: 700 }), /no connection to .* within 700 ms/);
    assert.equal(retrying.state, "closed");
    assert.equal(retrying.transport, null);
    assert.ok(states.includes("connecting"));
  });
});

/** A stand-in bridge on `port`: each connection gets hello, the skeleton, then postures. */
function fakeBridge(port, firstSeq) {
  const server = new WebSocketServer({ host: "127.0.0.1", port });
  let seq = firstSeq;
  server.on("connection", (socket) => {
    socket.send(JSON.stringify({ type: "hello", endpoint: "tcp://127.0.0.1:7701", version: "test" }));
    socket.send(frame("skeleton.alice", skeleton()));
    const timer = setInterval(() => socket.send(frame("posture.alice", posture({ seq: seq++ }))), 10);
    socket.on("close", () => clearInterval(timer));
  });
  return new Promise((resolve) => server.on("listening", () => resolve(server)));
}

function closeServer(server) {
  for (const socket of server.clients) socket.terminate();
  return new Promise((resolve) => server.close(resolve));
}

describe("the WebSocket transport", () => {
  it("reconnects by itself when the bridge goes away and comes back", async () => {
    const port = await freePort();
    let server = await fakeBridge(port, 1);
    const client = new MocapClient({ agents: ["alice"] });
    const states = [];
    client.on("state", (s) => states.push(s));
    try {
      await client.connect({ ws: `ws://127.0.0.1:${port}/ws` });
      await client.next("posture", (p) => p.seq >= 3, 10_000);
      assert.equal(client.latestBridge().type, "hello");
      await closeServer(server);
      await client.next("state", (s) => s === "reconnecting", 10_000);
      server = await fakeBridge(port, 1000);
      const after = await client.next("posture", (p) => p.seq >= 1001, 20_000);
      assert.equal(client.skeletonFor(after).agent, "alice");
      assert.ok(client.received["skeleton.alice"] >= 2); // the skeleton again, first
      assert.deepEqual(client.errors, {});
      assert.ok(states.filter((s) => s === "connected").length >= 2, states.join(" "));
    } finally {
      await client.close();
      await closeServer(server);
    }
  });
});
