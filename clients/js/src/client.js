// The client: one object whatever the transport (ZeroMQ in Node, the viewer's WebSocket
// bridge in a browser or Node), fed with the daemon's frames and decoded by decode.js.
// It keeps the latest skeleton, posture, sensors and status per topic, counts sequence
// gaps and restarts per topic and bad frames by field, and follows the caching rule of
// docs/protocol.md 4.2 (a posture of another skeleton version has no skeleton; one whose
// DOF count disagrees with the skeleton of its version is dropped and counted).
import { KINDS, ProtocolError, decodeFrame, isValidName, subscription } from "./decode.js";

const DEFAULT_TOPICS = Object.freeze(["posture", "skeleton", "status"]);
const SKELETON_RETRY_MS = 1000;

/** The event of a decoded message: `message`, `detail` (the same), `topic`, `raw`, `skeleton`. */
export class MocapEvent extends Event {
  constructor(type, message, meta = {}) {
    super(type);
    this.message = message;
    this.detail = message;
    this.topic = meta.topic ?? null;
    this.raw = meta.raw ?? null;
    this.skeleton = meta.skeleton ?? null;
  }
}

/** The subscription prefixes of `topics` (kinds or exact topics) for `agents` (null: all). */
export function prefixesFor(topics = DEFAULT_TOPICS, agents = null) {
  const out = [];
  for (const topic of topics) {
    if (topic.includes(".")) {
      const [kind, name] = [topic.slice(0, topic.indexOf(".")), topic.slice(topic.indexOf(".") + 1)];
      out.push(subscription(kind, name));
    } else if (!KINDS.includes(topic)) {
      throw new ProtocolError("topic", `unknown topic kind ${JSON.stringify(topic)} (known: ${KINDS.join(", ")})`);
    } else if (agents !== null && (topic === "posture" || topic === "skeleton")) {
      for (const agent of agents) out.push(subscription(topic, agent));
    } else {
      out.push(subscription(topic));
    }
  }
  return [...new Set(out)];
}

const encoder = new TextEncoder();

/**
 * A subscriber of mocapd's data stream. Events (`on(type, fn)` or addEventListener):
 * `posture`, `skeleton`, `sensors`, `status` (fn(message, event)), `message` (any of
 * them), `error` (fn(ProtocolError) for a bad frame, counted in `errors` and skipped;
 * another Error when the ZeroMQ socket fails),
 * `bridge` (the WebSocket bridge's JSON), `state` (connecting, connected, reconnecting,
 * closed).
 */
export class MocapClient extends EventTarget {
  /**
   * @param {object} options `agents`: names or null (every agent); `topics`: kinds
   *   (`posture`, `skeleton`, `sensors`, `status`) and/or exact topics (`sensors.flock`),
   *   default posture, skeleton and status.
   */
  constructor({ agents = null, topics = DEFAULT_TOPICS } = {}) {
    super();
    if (agents !== null) {
      for (const agent of agents) {
        if (!isValidName(agent)) throw new ProtocolError("agents", `${JSON.stringify(agent)} is not a valid name`);
      }
    }
    this.agents = agents === null ? null : [...agents];
    this.prefixes = prefixesFor(topics, this.agents);
    this._prefixBytes = this.prefixes.map((p) => encoder.encode(p));
    /** messages received by topic */
    this.received = {};
    /** sequence gaps (messages lost) by topic */
    this.gaps = {};
    /** publisher restarts seen (a seq not above the previous one) by topic */
    this.restarts = {};
    /** bad frames by field */
    this.errors = {};
    /** frames of topics not subscribed (a bridge sends everything) */
    this.ignored = 0;
    this.state = "closed";
    this.transport = null;
    this._skeletons = new Map();
    this._postures = new Map();
    this._sensors = new Map();
    this._status = null;
    this._bridge = null;
    this._lastSeq = new Map();
    this._skeletonAsked = new Map();
  }

  /**
   * Connect to `{zmq: "tcp://127.0.0.1:7701"}` (Node, the `zeromq` package) or
   * `{ws: "ws://127.0.0.1:8080/ws"}` (the viewer's bridge; `WebSocket`: a class to use
   * instead of the global one, `reconnect` default true, `timeoutMs` for the first
   * connection, default 10 s). Resolves to the client.
   */
  async connect({ zmq = null, ws = null, WebSocket = null, reconnect = true, timeoutMs = 10_000 } = {}) {
    if ((zmq === null) === (ws === null)) throw new TypeError("connect() takes exactly one of {zmq: endpoint} or {ws: url}");
    if (this.transport !== null) throw new Error("already connected: close() first");
    const handlers = {
      onFrame: (bytes) => this.handleFrame(bytes),
      onState: (state) => this._setState(state),
      onBadEnvelope: () => this._error(new ProtocolError("frame", "a multipart message (every data frame is one part)")),
      onBridge: (json) => { this._bridge = json; this._emit("bridge", json); },
      onBadText: () => this._error(new ProtocolError("bridge", "a text message that is not JSON")),
      onTransportError: (error) => this._emit("error", error),
    };
    if (zmq !== null) {
      const { openZmq } = await import("./zmq.js");
      this.transport = await openZmq(zmq, this.prefixes, handlers);
      return this;
    }
    const { openWebSocket } = await import("./websocket.js");
    const transport = await openWebSocket(ws, { ...handlers, WebSocket, reconnect });
    this.transport = transport;
    let timer;
    const timeout = new Promise((_, reject) => {
      timer = setTimeout(() => reject(new Error(`no connection to ${ws} within ${timeoutMs} ms`)), timeoutMs);
    });
    try {
      await Promise.race([transport.opened, timeout]);
    } catch (error) {
      this.transport = null;
      await transport.close();
      throw error;
    } finally {
      clearTimeout(timer);
    }
    return this;
  }

  /** Stop receiving (the latest messages stay readable). */
  async close() {
    const transport = this.transport;
    this.transport = null;
    if (transport !== null) await transport.close();
  }

  /** Call `fn(message, event)` for each event of `type`; returns a function that stops it. */
  on(type, fn) {
    const listener = (event) => fn(event.message, event);
    this.addEventListener(type, listener);
    return () => this.removeEventListener(type, listener);
  }

  /** Resolve with the first `type` message for which `predicate(message)` holds; reject after `timeoutMs`. */
  next(type, predicate = () => true, timeoutMs = 10_000) {
    return new Promise((resolve, reject) => {
      const timer = setTimeout(() => { stop(); reject(new Error(`no ${type} within ${timeoutMs} ms`)); }, timeoutMs);
      const stop = this.on(type, (message) => {
        if (!predicate(message)) return;
        clearTimeout(timer);
        stop();
        resolve(message);
      });
    });
  }

  /** The latest skeleton of `agent`, or null. */
  latestSkeleton(agent) { return this._skeletons.get(agent) ?? null; }

  /** The latest posture of `agent`, or null. */
  latestPosture(agent) { return this._postures.get(agent) ?? null; }

  /** The latest readings of `device`, or null. */
  latestSensors(device) { return this._sensors.get(device) ?? null; }

  /** The latest status, or null. */
  latestStatus() { return this._status; }

  /** The latest JSON of the WebSocket bridge (`hello`, then `bridge` once a second), or null. */
  latestBridge() { return this._bridge; }

  /**
   * The skeleton that interprets `posture`: the cached one of its agent when its version
   * is the posture's, else null (stale: a newer skeleton is on its way).
   */
  skeletonFor(posture) {
    const skeleton = this._skeletons.get(posture.agent);
    return skeleton && skeleton.skeletonVersion === posture.skeletonVersion ? skeleton : null;
  }

  /** The agents seen (skeleton or posture), sorted. */
  agentNames() {
    return [...new Set([...this._skeletons.keys(), ...this._postures.keys()])].sort();
  }

  /**
   * Decode one frame and dispatch it (what a transport calls; usable directly on frames
   * from elsewhere, e.g. a recording). Returns the message, or null when it was bad
   * (counted in `errors`, an `error` event) or not subscribed.
   */
  handleFrame(bytes) {
    if (!this._subscribed(bytes)) {
      this.ignored += 1;
      return null;
    }
    let decoded;
    try {
      decoded = decodeFrame(bytes);
    } catch (error) {
      if (!(error instanceof ProtocolError)) throw error;
      this._error(error);
      return null;
    }
    const { topic, kind, message } = decoded;
    this._sequence(topic, message.seq);
    let skeleton = null;
    if (kind === "skeleton") {
      this._skeletons.set(message.agent, message);
    } else if (kind === "posture") {
      skeleton = this.skeletonFor(message);
      if (skeleton !== null && skeleton.nDof !== message.nDof) {
        this._error(new ProtocolError("n_dof", `${message.nDof} DOF, the skeleton of version ${message.skeletonVersion} has ${skeleton.nDof}`));
        return null;
      }
      if (skeleton === null) this._askSkeleton(message.agent);
      this._postures.set(message.agent, message);
    } else if (kind === "sensors") {
      this._sensors.set(message.device, message);
    } else {
      this._status = message;
    }
    const meta = { topic, raw: bytes, skeleton };
    this._emit(kind, message, meta);
    this._emit("message", message, meta);
    return message;
  }

  _subscribed(bytes) {
    return this._prefixBytes.some((p) => p.length <= bytes.length && p.every((b, i) => bytes[i] === b));
  }

  _sequence(topic, sequence) {
    const seq = Number(sequence);
    this.received[topic] = (this.received[topic] ?? 0) + 1;
    const last = this._lastSeq.get(topic);
    if (last !== undefined) {
      if (seq > last + 1) this.gaps[topic] = (this.gaps[topic] ?? 0) + seq - last - 1;
      else if (seq <= last) this.restarts[topic] = (this.restarts[topic] ?? 0) + 1;
    }
    this._lastSeq.set(topic, seq);
  }

  _askSkeleton(agent) {
    const now = Date.now();
    if (now - (this._skeletonAsked.get(agent) ?? -Infinity) < SKELETON_RETRY_MS) return;
    this._skeletonAsked.set(agent, now);
    this.transport?.requestSkeleton(agent);
  }

  _error(error) {
    this.errors[error.field] = (this.errors[error.field] ?? 0) + 1;
    this._emit("error", error);
  }

  _setState(state) {
    this.state = state;
    this._emit("state", state);
  }

  _emit(type, message, meta) {
    this.dispatchEvent(new MocapEvent(type, message, meta));
  }
}

/** A new client connected to `options` (see MocapClient.connect; `agents`, `topics` too). */
export async function connect({ agents = null, topics = DEFAULT_TOPICS, ...options } = {}) {
  return new MocapClient({ agents, topics }).connect(options);
}
