// The tests' daemon: the one named by the environment (MOCAPD_ZMQ, MOCAPD_WS,
// MOCAPD_CONTROL: tests/clients/test_js_client.py starts a demo and sets them), else a
// `mocapd demo --view` started here on free loopback ports and stopped after the tests.
// MOCAPD_PYTHON names the Python with mocapd installed (default: the checkout's .venv).
import { spawn, execFile } from "node:child_process";
import { existsSync } from "node:fs";
import { createServer } from "node:net";
import { dirname, join, resolve } from "node:path";
import { fileURLToPath } from "node:url";
import { promisify } from "node:util";

const HERE = dirname(fileURLToPath(import.meta.url));
export const REPO = resolve(HERE, "..", "..", "..");
export const HELPER = join(HERE, "python_helper.py");
export const AGENT = "performer";

/** The Python interpreter that has mocapd. */
export function python() {
  if (process.env.MOCAPD_PYTHON) return process.env.MOCAPD_PYTHON;
  const venv = join(REPO, ".venv", "bin", "python");
  return existsSync(venv) ? venv : "python3";
}

/** Run the Python helper; its stdout parsed as JSON. */
export async function helper(...args) {
  const { stdout } = await promisify(execFile)(python(), [HELPER, ...args], {
    cwd: REPO, maxBuffer: 64 * 1024 * 1024, timeout: 120_000,
  });
  return JSON.parse(stdout);
}

function freePort() {
  return new Promise((resolvePort, reject) => {
    const server = createServer();
    server.once("error", reject);
    server.listen(0, "127.0.0.1", () => {
      const { port } = server.address();
      server.close(() => resolvePort(port));
    });
  });
}

/** Resolve when `predicate()` holds, polling; reject after `timeoutMs`. */
export async function waitFor(predicate, timeoutMs, what) {
  const deadline = Date.now() + timeoutMs;
  while (!predicate()) {
    if (Date.now() > deadline) throw new Error(`${what}: not within ${timeoutMs} ms`);
    await new Promise((r) => setTimeout(r, 20));
  }
}

/**
 * `{zmq, ws, control, stop()}` of the daemon the tests run against, with the bones
 * field switched on for the demo's agent.
 */
export async function startDemo() {
  if (process.env.MOCAPD_ZMQ) {
    if (process.env.MOCAPD_CONTROL) await helper("set-bones", process.env.MOCAPD_CONTROL, AGENT);
    return {
      zmq: process.env.MOCAPD_ZMQ, ws: process.env.MOCAPD_WS ?? null,
      control: process.env.MOCAPD_CONTROL ?? null, async stop() {},
    };
  }
  const [data, control] = [await freePort(), await freePort()];
  const child = spawn(python(), ["-m", "mocapd", "demo", "--view", "127.0.0.1:0",
    "--publish", `tcp://127.0.0.1:${data}`, "--control", `tcp://127.0.0.1:${control}`], {
    cwd: REPO, stdio: ["ignore", "pipe", "pipe"],
  });
  const lines = [];
  let exited = false;
  child.on("exit", () => { exited = true; });
  let rest = "";
  child.stdout.on("data", (chunk) => {
    rest += chunk.toString();
    const parts = rest.split("\n");
    rest = parts.pop();
    lines.push(...parts);
  });
  child.stderr.on("data", (chunk) => lines.push(...chunk.toString().split("\n")));
  const find = (text) => lines.find((line) => line.includes(text));
  const stop = async () => {
    if (exited) return;
    const done = new Promise((r) => child.once("exit", r));
    child.kill("SIGTERM");
    const timer = setTimeout(() => child.kill("SIGKILL"), 60_000);
    await done;
    clearTimeout(timer);
  };
  try {
    await waitFor(() => exited || (find("publishing on") && find("3D viewer on")), 120_000, "the demo's endpoints");
    if (exited) throw new Error(`the demo ended:\n${lines.join("\n")}`);
    const publish = find("publishing on").split("publishing on ")[1];
    const [zmq, controlPart] = publish.split(", control on ");
    const url = new URL(/3D viewer on (http:\/\/[^/\s]+)\//.exec(find("3D viewer on"))[1]);
    await helper("set-bones", controlPart.trim(), AGENT);
    return { zmq: zmq.trim(), ws: `ws://${url.host}/ws`, control: controlPart.trim(), stop };
  } catch (error) {
    await stop();
    throw error;
  }
}
