// The WebSocket transport: the viewer's bridge (`mocapd view`, `mocapd demo --view`,
// docs/viewer.md) sends each daemon frame unchanged as one binary message, and its own
// JSON as text messages. Works in a browser (the global WebSocket) and in Node (Node 22's
// global WebSocket, or the `ws` package, or any WebSocket class passed in).
// Reconnects by itself, 250 ms doubling to 4 s, as the viewer's page does.

/** The WebSocket class to use: the one given, the global one, else the `ws` package's. */
async function webSocketClass(given) {
  if (given) return given;
  if (typeof globalThis.WebSocket === "function") return globalThis.WebSocket;
  try {
    const module = await import("ws");
    return module.WebSocket ?? module.default;
  } catch {
    throw new Error("no WebSocket class: this Node has no global WebSocket (Node 22 has one); "
      + "install the `ws` package (npm install ws) or pass connect({ws, WebSocket})");
  }
}

/**
 * Open `url` (ws://host:port/ws); `onFrame(bytes)` for binary messages, `onBridge(json)`
 * for text ones, `onState(state)` with connecting / connected / reconnecting / closed.
 * Returns `{opened, close()}`: `opened` resolves once the first connection is open (and
 * rejects when it fails without `reconnect`).
 */
export async function openWebSocket(url, { onFrame, onBridge, onBadText, onState, WebSocket: given, reconnect = true }) {
  const WebSocketClass = await webSocketClass(given);
  let closed = false;
  let delay = 250;
  let socket = null;
  let timer = null;
  let firstOpen;
  const opened = new Promise((resolve, reject) => { firstOpen = { resolve, reject }; });
  let everOpened = false;

  const open = () => {
    onState(everOpened ? "reconnecting" : "connecting");
    const ws = new WebSocketClass(url);
    ws.binaryType = "arraybuffer";
    socket = ws;
    ws.onopen = () => {
      delay = 250;
      everOpened = true;
      onState("connected");
      firstOpen.resolve();
    };
    ws.onmessage = (event) => {
      if (typeof event.data === "string") {
        let json;
        try { json = JSON.parse(event.data); } catch { onBadText(event.data); return; }
        onBridge(json);
        return;
      }
      onFrame(new Uint8Array(event.data));
    };
    ws.onerror = () => {};
    ws.onclose = () => {
      if (closed) return;
      if (!everOpened && !reconnect) {
        firstOpen.reject(new Error(`cannot open ${url}`));
        return;
      }
      onState("reconnecting");
      timer = setTimeout(open, delay);
      delay = Math.min(delay * 2, 4000);
    };
  };
  open();
  const handle = {
    requestSkeleton() {}, // the bridge asks the daemon itself (docs/viewer.md)
    async close() {
      if (closed) return;
      closed = true;
      clearTimeout(timer);
      if (socket && socket.readyState <= 1) {
        await new Promise((resolve) => {
          socket.onclose = resolve;
          socket.close();
          setTimeout(resolve, 1000);
        });
      }
      onState("closed");
    },
  };
  handle.opened = opened;
  return handle;
}
