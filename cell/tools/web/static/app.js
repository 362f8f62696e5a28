// The operator's page: renders each snapshot the server pushes (server-sent events) and sends the commands.
"use strict";

const CSRF = document.querySelector('meta[name="csrf-token"]').content;
const FRAME_EVERY_MS = 1500;  // at most one new picture this often, however fast pokes land
const $ = (id) => document.getElementById(id);

const STATE_TEXT = {
  running: "RUNNING", paused: "PAUSED", protective_stop: "PROTECTIVE STOP", camera: "CAMERA SILENT",
  disk_full: "DISK FULL", awaiting_reset: "AWAITING RESET", starting: "STARTING", stopped: "STOPPED",
  offline: "NO CELL",
};

function mm(m) { return m === null || m === undefined ? "–" : (1000 * m).toFixed(1); }
function pct(x) { return x === null || x === undefined ? "–" : (100 * x).toFixed(0) + " %"; }
function num(x, d = 0) { return x === null || x === undefined ? "–" : Number(x).toLocaleString("en", { maximumFractionDigits: d }); }
function hms(s) {
  s = Math.max(0, Math.floor(s || 0));
  return `${Math.floor(s / 3600)}h ${String(Math.floor(s / 60) % 60).padStart(2, "0")}m`;
}
function text(id, value) { const el = $(id); if (el.textContent !== String(value)) el.textContent = value; }
function cell(tr, value, cls) {
  const td = document.createElement("td");
  td.textContent = value;
  if (cls) td.className = cls;
  tr.appendChild(td);
}

function renderState(s) {
  $("state-panel").dataset.kind = s.kind;
  text("state", STATE_TEXT[s.kind] || String(s.state).toUpperCase());
  text("reason", s.reason || (s.kind === "running" ? "picking" : ""));
  text("cell-id", s.cell_id || "");
  for (const b of document.querySelectorAll("button.cmd[data-cmd]")) b.classList.remove("suggest");
  const next = { running: ["pause"], awaiting_reset: ["confirm-reset"] }[s.kind] || (s.state === "paused" ? ["resume"] : []);
  for (const c of next) document.querySelector(`button[data-cmd="${c}"]`).classList.add("suggest");
  if (s.kind === "offline") {
    for (const id of ["picks", "success", "pph", "pph-cell", "guided", "bins"]) text(id, "–");
    for (const id of ["records", "success-n", "uptime", "spp", "overshoots", "episode", "training"]) text(id, "");
    return;
  }
  text("picks", num(s.picks));
  text("records", `${num(s.records)} in store` + (s.queued ? ` (+${s.queued} queued)` : ""));
  text("success", pct(s.success_rate));
  text("success-n", `of ${num(s.picks)} this run`);
  text("pph", num(s.picks_per_hour));
  text("uptime", `up ${hms(s.uptime_s)}`);
  text("pph-cell", s.seconds_per_pick_cell === null ? "–" : num(s.picks_per_cell_hour));
  text("spp", s.seconds_per_pick_cell === null ? "no picks yet" : `${s.seconds_per_pick_cell.toFixed(1)} s / pick`);
  text("guided", pct(s.guided_share));
  text("overshoots", `${num(s.guided)} guided, ${num(s.overshoots)} overshoot${s.overshoots === 1 ? "" : "s"}`);
  text("bins", `${s.pick_bin} → ${s.place_bin}`);
  text("episode", `episode ${s.episode}, ${s.swaps} swaps`);
  const r = s.retrain || {};
  text("training", (r.running ? "training now · " : "") + (r.model_version ? `in use: ${r.model_version}` : "no model yet"));
}

function renderPokes(pokes) {
  const body = $("pokes").tBodies[0];
  body.replaceChildren();
  for (const p of pokes) {
    const tr = document.createElement("tr");
    cell(tr, p.id);
    cell(tr, p.bin);
    cell(tr, p.y ? "seal" : "fail", p.y ? "ok" : "fail");
    cell(tr, String(p.reason).replace("_", " "));
    cell(tr, mm(p.label_z_cam), "n");
    cell(tr, mm(p.sensor_z_cam), "n");
    cell(tr, mm(p.model_z_cam), "n");
    cell(tr, mm(p.model_sigma), "n");
    body.appendChild(tr);
  }
  if (!pokes.length) {
    const tr = document.createElement("tr");
    cell(tr, "no pokes yet", "empty");
    tr.firstChild.colSpan = 8;
    body.appendChild(tr);
  }
}

function renderModels(models) {
  const body = $("models").tBodies[0];
  body.replaceChildren();
  for (const m of models) {
    const tr = document.createElement("tr");
    cell(tr, m.version);
    cell(tr, num(m.n), "n");
    const ci = m.ci_mm ? ` [${m.ci_mm[0].toFixed(1)}, ${m.ci_mm[1].toFixed(1)}]` : "";
    cell(tr, m.rmse_mm === null ? "–" : m.rmse_mm.toFixed(1) + ci, "n");
    cell(tr, m.sensor_rmse_mm === null ? "–" : m.sensor_rmse_mm.toFixed(1), "n");
    cell(tr, m.promoted ? "yes" : "no", m.promoted ? "ok" : "muted");
    tr.title = m.reason || "";
    body.appendChild(tr);
  }
  if (!models.length) {
    const tr = document.createElement("tr");
    cell(tr, "no retrain yet", "empty");
    tr.firstChild.colSpan = 5;
    body.appendChild(tr);
  }
}

function renderAlerts(alerts, snap) {
  const ul = $("alerts");
  ul.replaceChildren();
  const items = [...alerts];
  if (snap.store_error) items.unshift({ severity: "warning", text: snap.store_error, t: snap.t });
  for (const a of items) {
    const li = document.createElement("li");
    li.className = a.severity;
    const t = document.createElement("time");
    t.textContent = a.t ? new Date(a.t * 1000).toLocaleTimeString("en-GB") : "";
    li.append(t, document.createTextNode(a.text));
    ul.appendChild(li);
  }
  if (!items.length) {
    const li = document.createElement("li");
    li.className = "empty";
    li.textContent = "none";
    ul.appendChild(li);
  }
}

let frameShown = null, frameAt = 0, framePending = null;
function renderFrame(id, pokes) {
  if (id === null || id === undefined) return;
  framePending = id;
  const now = Date.now();
  if (id === frameShown || now - frameAt < FRAME_EVERY_MS) return;
  frameShown = id;
  frameAt = now;
  $("frame").src = `/api/frame.png?id=${id}`;
  const p = pokes[0];
  text("frame-info", p ? `record ${id} · bin ${p.bin} · episode ${p.episode}` : `record ${id}`);
}
setInterval(() => { if (framePending !== frameShown) renderFrame(framePending, lastSnap ? lastSnap.pokes : []); }, 500);

let lastSnap = null;
function render(snap) {
  lastSnap = snap;
  renderState(snap.status);
  renderPokes(snap.pokes);
  renderModels(snap.models);
  renderAlerts(snap.alerts, snap);
  renderFrame(snap.frame_id, snap.pokes);
}

function connect() {
  const es = new EventSource("/api/events");
  es.addEventListener("snapshot", (ev) => {
    $("link").dataset.live = "1";
    text("link-text", "live");
    render(JSON.parse(ev.data));
  });
  es.onerror = () => { $("link").dataset.live = "0"; text("link-text", "reconnecting"); };
}

// ------------------------------------------------------------------------------------------- commands
function ask(question) {
  const dlg = $("confirm");
  text("confirm-text", question);
  return new Promise((resolve) => {
    dlg.addEventListener("close", () => resolve(dlg.returnValue === "ok"), { once: true });
    dlg.returnValue = "";
    dlg.showModal();
  });
}

function showResult(ok, message) {
  const el = $("result");
  el.className = "result " + (ok ? "ok" : "refused");
  el.textContent = message;
}

async function send(cmd) {
  let reply;
  try {
    const res = await fetch(`/api/command/${cmd}`, { method: "POST", headers: { "X-CSRF-Token": CSRF }, credentials: "same-origin" });
    reply = await res.json();
  } catch (err) {
    showResult(false, `${cmd}: the page could not reach cell web (${err})`);
    return;
  }
  showResult(reply.ok, reply.ok ? `${cmd}: ${reply.message}` : reply.error);
}

for (const b of document.querySelectorAll("button.cmd[data-cmd]")) {
  b.addEventListener("click", async () => {
    if (await ask(b.dataset.ask)) await send(b.dataset.cmd);
  });
}

setInterval(() => text("clock", new Date().toLocaleTimeString("en-GB")), 1000);
connect();
