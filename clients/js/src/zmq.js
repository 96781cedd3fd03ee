// The ZeroMQ transport (Node only): a SUB socket on the daemon's data endpoint
// (docs/protocol.md 2), from the `zeromq` package (v6, prebuilt binaries). Imported by
// the client only when `connect({zmq})` is asked for, so a browser never loads it.
import { Subscriber } from "zeromq";

import { MAX_FRAME_SIZE } from "./decode.js";

/**
 * Subscribe to `prefixes` on `endpoint`; `onFrame(bytes)` for each one-part message,
 * `onBadEnvelope(parts)` for a multipart one, `onTransportError(error)` if the socket
 * fails (then it is closed). Returns `{requestSkeleton(agent), close()}`.
 * ZeroMQ reconnects by itself when the daemon goes away and comes back.
 */
export async function openZmq(endpoint, prefixes, {
  onFrame, onBadEnvelope, onState, onTransportError, maxFrameSize = MAX_FRAME_SIZE,
}) {
  const socket = new Subscriber({
    maxMessageSize: maxFrameSize,
    receiveHighWaterMark: 100_000,
    linger: 0,
    ipv6: endpoint.includes("["),
  });
  socket.connect(endpoint);
  socket.subscribe(...prefixes);
  onState("connected");
  let closed = false;
  const loop = (async () => {
    try {
      for await (const parts of socket) {
        if (parts.length !== 1) onBadEnvelope(parts);
        else onFrame(parts[0]);
      }
    } catch (error) {
      if (!closed) {
        closed = true;
        onTransportError(error);
        onState("closed");
      }
    }
  })();
  return {
    /** The daemon's XPUB answers a new matching subscription with the agent's skeleton. */
    requestSkeleton(agent) {
      if (!closed) socket.subscribe(`skeleton.${agent}\0`);
    },
    async close() {
      if (closed) return;
      closed = true;
      socket.close();
      await loop.catch(() => {});
      onState("closed");
    },
  };
}
