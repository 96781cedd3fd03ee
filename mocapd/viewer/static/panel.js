// The side panel: connection, devices (status topic), agents with their actions and live
// weights (postures), per-stage latency (posture stamps), daemon counters.

const STAGES = [
  ["receive → decode", "receive_ns", "decode_ns"],
  ["decode → solve", "decode_ns", "solve_ns"],
  ["solve → blend", "solve_ns", "blend_ns"],
  ["blend → publish", "blend_ns", "publish_ns"],
  ["receive → publish", "receive_ns", "publish_ns"],
];

function esc(text) {
  return String(text).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;",
                                                    '"': "&quot;" }[c]));
}

function median(values) {
  if (!values.length) return null;
  const s = [...values].sort((a, b) => a - b);
  return s[Math.floor(s.length / 2)];
}

const fmt = (v, digits = 2) => (v === null || v === undefined ? "-" : v.toFixed(digits));

export function renderConnection(el, viewer) {
  const state = viewer.noData && viewer.stream.state === "connected" ? "no data" : viewer.stream.state;
  const cls = state === "connected" ? "ok" : state === "no data" ? "warn" : "bad";
  const b = viewer.bridge || {};
  el.innerHTML = `<div><span class="${cls}">${esc(state)}</span>`
    + ` <span class="muted">daemon ${esc(b.endpoint || viewer.hello?.endpoint || "?")}</span></div>`
    + `<div class="muted">frames ${viewer.frames}, bad ${viewer.stream.errors
      + (b.errors ? Object.values(b.errors).reduce((a, c) => a + c, 0) : 0)}`
    + `, dropped while this page was busy ${b.superseded ?? 0}</div>`;
}

export function renderDevices(el, status) {
  if (!status) return;
  if (!status.devices.length) { el.innerHTML = '<span class="muted">no device</span>'; return; }
  el.classList.remove("muted");
  el.innerHTML = "<table>" + status.devices.map((d) => {
    const cls = d.state === "streaming" ? "ok" : "warn";
    const faults = Object.entries(d.faults || {}).filter(([, n]) => n > 0)
      .map(([k, n]) => `${esc(k)} ${n}`).join(", ");
    return `<tr><td>${esc(d.name)} <span class="muted">${esc(d.model)}</span></td>`
      + `<td class="${cls}">${esc(d.state)}</td>`
      + `<td class="num">${fmt(d.rate_hz, 0)}/s</td></tr>`
      + `<tr><td colspan="3" class="muted">${d.frames} frames; faults: ${faults || "none"}</td></tr>`;
  }).join("") + "</table>";
}

export function renderAgents(el, agents, now) {
  if (!agents.size) return;
  el.classList.remove("muted");
  el.innerHTML = [...agents.values()].map((a) => {
    const stale = a.lastPostureAt === null || now - a.lastPostureAt > 1000;
    const rate = a.stamps.length;
    const head = `<div class="name">${esc(a.name)} <span class="muted">${esc(a.skeleton.skeleton_name)}`
      + ` v${a.version}, ${a.skeleton.n_dof} DOF</span>`
      + (stale ? ' <span class="warn">no data</span>'
        : ` <span class="muted">${rate} postures/s, gaps ${a.gaps}</span>`) + "</div>";
    const actions = a.actions.map((x) => `<div class="action ${esc(x.state)}" data-action="${esc(x.name)}">`
      + `<span>${esc(x.name)} <span class="muted">${esc(x.kind)} ${esc(x.state)}</span></span>`
      + `<div class="bar"><div style="width:${(100 * x.weight).toFixed(1)}%"></div></div>`
      + `<span class="num">${x.weight.toFixed(2)}</span></div>`).join("");
    return `<div class="agent" data-agent="${esc(a.name)}">${head}`
      + (actions || '<div class="muted">no action running</div>') + "</div>";
  }).join("");
}

export function stageLatencies(agent) {
  const out = {};
  for (const [label, start, end] of STAGES) {
    const v = agent.stamps.map((e) => e.s).filter((s) => s[start] !== undefined && s[end] !== undefined)
      .map((s) => (Number(s[end]) - Number(s[start])) / 1e6);
    out[label] = median(v);
  }
  out["age at this page (wall clock)"] = median(agent.stamps.map((e) => e.wallAgeMs)
    .filter((v) => v !== null));
  return out;
}

export function renderLatency(el, agents) {
  if (!agents.size) return;
  el.classList.remove("muted");
  el.innerHTML = [...agents.values()].map((a) => {
    const rows = Object.entries(stageLatencies(a))
      .map(([label, v]) => `<tr><td>${esc(label)}</td><td class="num">${fmt(v, 3)}</td></tr>`);
    return `<div class="name">${esc(a.name)}</div><table>${rows.join("")}</table>`;
  }).join("");
}

export function renderDaemon(el, status) {
  if (!status) return;
  el.classList.remove("muted");
  const d = status.daemon || {};
  el.innerHTML = `loop ${fmt(d.loop_rate_hz, 1)}/s, up ${fmt(d.uptime_s, 0)} s, `
    + `dropped ${d.dropped ?? "-"}, late ${d.late ?? "-"}`;
}
