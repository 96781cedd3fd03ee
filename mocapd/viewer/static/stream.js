// The bridge's WebSocket: text messages are the bridge's own (JSON), binary ones are the
// daemon's frames unchanged: topic, NUL, msgpack payload (docs/protocol.md, section 2).
// Reconnects by itself with a growing delay when the bridge goes away.
import { decode } from "@msgpack/msgpack";

const TOPIC_MAX = 74;  // the longest topic plus its NUL
const ascii = new TextDecoder("ascii");

/** The float32 values of a msgpack bin field (little-endian on the wire). */
export function f32(bin) {
  if (!(bin instanceof Uint8Array) || bin.byteLength % 4) return null;
  const view = new DataView(bin.buffer, bin.byteOffset, bin.byteLength);
  const out = new Float32Array(bin.byteLength / 4);
  for (let i = 0; i < out.length; i++) out[i] = view.getFloat32(4 * i, true);
  return out;
}

/** {topic, kind, name, payload} of one frame, or null when it is not one. */
export function parseFrame(bytes) {
  const end = bytes.subarray(0, TOPIC_MAX).indexOf(0);
  if (end < 0) return null;
  const topic = ascii.decode(bytes.subarray(0, end));
  const dot = topic.indexOf(".");
  const kind = dot < 0 ? topic : topic.slice(0, dot);
  const name = dot < 0 ? null : topic.slice(dot + 1);
  return { topic, kind, name, payload: decode(bytes.subarray(end + 1)) };
}

export class Stream {
  constructor(url, { onFrame, onBridge, onState }) {
    this.url = url;
    this.onFrame = onFrame;
    this.onBridge = onBridge;
    this.onState = onState;
    this.delay = 250;
    this.errors = 0;
    this.connects = 0;
    this.state = "connecting";
  }

  connect() {
    const ws = new WebSocket(this.url);
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    this.setState("connecting");
    ws.onopen = () => { this.delay = 250; this.connects += 1; this.setState("connected"); };
    ws.onmessage = (event) => {
      if (typeof event.data === "string") {
        try { this.onBridge(JSON.parse(event.data)); } catch (e) { this.errors += 1; }
        return;
      }
      let frame = null;
      try { frame = parseFrame(new Uint8Array(event.data)); } catch (e) { frame = null; }
      if (frame === null) { this.errors += 1; return; }
      this.onFrame(frame);
    };
    ws.onclose = () => {
      this.setState("reconnecting");
      setTimeout(() => this.connect(), this.delay);
      this.delay = Math.min(this.delay * 2, 4000);
    };
    ws.onerror = () => ws.close();
  }

  setState(state) {
    this.state = state;
    this.onState(state);
  }
}
