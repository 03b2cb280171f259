// swarmctl live view: frames from /web/stream (server-sent events), drawn on two canvases.
// The buttons call the REST API with the bearer token typed into the page.
"use strict";

const TRAIL_S = 20;      // plan-view trail length (wall seconds of frames)
const ALT_WINDOW_S = 60; // altitude strip window
const P_COLORS = ["#4fc3f7", "#81c784", "#ce93d8", "#4db6ac", "#9fa8da", "#aed581", "#80deea", "#b39ddb"];
const E_COLORS = ["#ff5252", "#ffab40", "#ff80ab", "#ffd740"];

const $ = (id) => document.getElementById(id);
const view = { frame: null, frames: 0, tracks: new Map(), key: null, fps: 0, lastRx: [] };
window.swarmView = view; // for a console (and the browser test)

// ------------------------------------------------------------------ stream
function connect() {
  const es = new EventSource("/web/stream");
  es.onopen = () => setConn(true);
  es.onerror = () => setConn(false);
  es.onmessage = (ev) => {
    let f;
    try { f = JSON.parse(ev.data); } catch (e) { return; }
    onFrame(f);
  };
}

function setConn(up) {
  const c = $("conn");
  c.classList.toggle("live", up);
  c.classList.toggle("down", !up);
  if (!up) c.textContent = "disconnected: retrying";
}

function onFrame(f) {
  const now = performance.now() / 1000;
  view.lastRx.push(now);
  while (view.lastRx.length && now - view.lastRx[0] > 3) view.lastRx.shift();
  view.fps = view.lastRx.length > 1 ? (view.lastRx.length - 1) / (now - view.lastRx[0]) : 0;
  // A new engagement (or scenario) starts its tracks afresh.
  const e = f.engagement;
  const key = (e.scenario || "") + "|" + (f.arena ? f.arena.scenario : "");
  const fresh = view.frame && ["idle", "finished"].includes(view.frame.engagement.state) &&
    e.state === "starting";
  if (key !== view.key || fresh) { view.tracks.clear(); view.key = key; }
  const t = f.t_unix_s;
  for (const v of f.vehicles) {
    if (!v.pos_enu_m) continue;
    let tr = view.tracks.get(v.sysid);
    if (!tr) { tr = []; view.tracks.set(v.sysid, tr); }
    const last = tr[tr.length - 1];
    if (!last || last[3] !== t) tr.push([v.pos_enu_m[0], v.pos_enu_m[1], v.pos_enu_m[2], t]);
    while (tr.length && t - tr[0][3] > ALT_WINDOW_S) tr.shift();
  }
  view.frame = f;
  view.frames += 1;
  render();
}

// ------------------------------------------------------------------ colours
function colorOf(v, f) {
  const list = v.role === "pursuer" ? f.vehicles.filter((x) => x.role === "pursuer")
                                    : f.vehicles.filter((x) => x.role !== "pursuer");
  const i = list.findIndex((x) => x.sysid === v.sysid);
  const pal = v.role === "pursuer" ? P_COLORS : E_COLORS;
  return pal[((i % pal.length) + pal.length) % pal.length];
}

// ------------------------------------------------------------------ render
function render() {
  const f = view.frame;
  if (!f) return;
  renderHeader(f);
  renderTable(f);
  renderLoop(f);
  renderEvents(f);
  drawPlan(f);
  drawAlt(f);
}

function renderHeader(f) {
  const e = f.engagement;
  $("scenario").textContent = e.scenario || (f.arena ? f.arena.scenario : "–");
  const st = $("state");
  st.textContent = e.state;
  st.className = "chip state " + e.state;
  $("clock").textContent = e.t_engagement_s == null ? "t –" : "t " + e.t_engagement_s.toFixed(1) + " s";
  $("policy").textContent = "policy " + (e.policy || f.policy.name);
  const o = $("outcome");
  if (e.outcome) {
    o.textContent = e.outcome.toUpperCase() + (e.reason ? ": " + e.reason : "");
    o.className = "chip outcome " + e.outcome;
  } else {
    o.className = "chip outcome hidden";
  }
  const c = $("conn");
  c.classList.add("live"); c.classList.remove("down");
  c.textContent = (f.live ? "live" : "no engagement") + " · " + view.fps.toFixed(1) + " fps";
}

function cell(text, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  if (cls) td.className = cls;
  return td;
}

function renderTable(f) {
  const body = document.querySelector("#vehicles tbody");
  const rows = [];
  for (const v of f.vehicles) {
    const tr = document.createElement("tr");
    tr.dataset.sysid = v.sysid;
    tr.dataset.role = v.role;
    if (v.role === "pursuer" ? !v.in_team : !v.active) tr.className = "out";
    const id = document.createElement("td");
    const sw = document.createElement("span");
    sw.className = "swatch";
    sw.style.background = colorOf(v, f);
    id.append(sw, String(v.sysid));
    tr.append(id);
    tr.append(cell(v.role === "pursuer" ? "pursuer" : (v.active ? "target" : "target ✕")));
    tr.append(cell(v.mode ?? "–", v.released ? "bad" : ""));
    const age = v.hb_age_s;
    tr.append(cell(age == null ? "–" : age.toFixed(1), age == null || age > 3 ? "bad" : age > 1.5 ? "warn" : ""));
    const member = v.role !== "pursuer" ? "–" : (v.member || (v.released ? "released" : v.in_team ? "active" : "out"));
    const team = cell(member, v.role === "pursuer" && !v.in_team ? (v.released ? "bad" : "warn") : "");
    if (v.member_reason) team.title = v.member_reason;
    tr.append(team);
    tr.append(cell(v.role === "pursuer" ? v.setpoint_hz.toFixed(1) : "–", "num"));
    const p = v.pos_enu_m;
    for (let k = 0; k < 3; k++) tr.append(cell(p ? p[k].toFixed(0) : "–", "num pos"));
    const s = v.vel_enu_m_s ? Math.hypot(...v.vel_enu_m_s) : null;
    tr.append(cell(s == null ? "–" : s.toFixed(1), "num"));
    rows.push(tr);
  }
  body.replaceChildren(...rows);
}

function renderLoop(f) {
  const l = f.loop;
  if (!l) { $("loop").textContent = "no controller yet"; return; }
  const p99 = l.latency_ms_p99 == null ? "–" : l.latency_ms_p99.toFixed(2);
  $("loop").textContent =
    `tick ${l.tick_hz.toFixed(1)} Hz of ${l.rate_hz.toFixed(0)} · p99 ${p99} ms · ` +
    `misses ${l.deadline_misses} · overruns ${l.overruns} · fallback ticks ${l.policy_errors} · ` +
    `setpoints ${l.setpoints_hz.toFixed(0)}/s` + (l.speedup === "max" ? " · lockstep (max speed)" : l.speedup !== 1 ? ` · speedup ${l.speedup}x` : "");
}

function renderEvents(f) {
  const ol = $("events");
  const atBottom = ol.scrollHeight - ol.scrollTop - ol.clientHeight < 4;
  const items = f.events.map((ev) => {
    const li = document.createElement("li");
    const t = document.createElement("span"); t.className = "t"; t.textContent = ev.t_s.toFixed(1) + " s";
    const k = document.createElement("span"); k.className = "k " + ev.kind; k.textContent = ev.kind;
    li.append(t, k, (ev.sysid != null ? "[" + ev.sysid + "] " : "") + ev.text);
    return li;
  });
  ol.replaceChildren(...items);
  if (atBottom) ol.scrollTop = ol.scrollHeight;
}

function fitCanvas(c) {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(c.clientWidth * dpr));
  const h = Math.max(1, Math.round(c.clientHeight * dpr));
  if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
  const g = c.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  return [g, c.clientWidth, c.clientHeight];
}

function niceStep(x) {
  const p = Math.pow(10, Math.floor(Math.log10(x)));
  for (const m of [1, 2, 2.5, 5, 10]) if (m * p >= x) return m * p;
  return 10 * p;
}

function drawPlan(f) {
  const c = $("plan");
  const [g, w, h] = fitCanvas(c);
  g.clearRect(0, 0, w, h);
  g.fillStyle = "#0b1015"; g.fillRect(0, 0, w, h);
  const a = f.arena;
  if (!a) return;
  // The view: the arena, widened to keep every vehicle in sight.
  let R = a.radius_m * 1.08;
  for (const v of f.vehicles) if (v.pos_enu_m) R = Math.max(R, 1.05 * Math.hypot(v.pos_enu_m[0], v.pos_enu_m[1]));
  const s = Math.min(w, h) / (2 * R);
  const cx = w / 2, cy = h / 2;
  const X = (e) => cx + e * s, Y = (n) => cy - n * s;

  // Range rings and axes.
  const ring = niceStep(a.radius_m / 4);
  g.lineWidth = 1;
  g.strokeStyle = "#1c2730"; g.fillStyle = "#4a5a67"; g.font = "11px system-ui, sans-serif";
  for (let r = ring; r < R * 1.5; r += ring) {
    g.beginPath(); g.arc(cx, cy, r * s, 0, 2 * Math.PI); g.stroke();
    g.fillText(r + " m", cx + r * s * Math.SQRT1_2 + 3, cy - r * s * Math.SQRT1_2 - 3);
  }
  g.beginPath(); g.moveTo(0, cy); g.lineTo(w, cy); g.moveTo(cx, 0); g.lineTo(cx, h); g.stroke();
  g.fillStyle = "#7d8b97"; g.font = "bold 12px system-ui, sans-serif";
  g.fillText("N", cx + 5, 14); g.fillText("E", w - 14, cy - 5);

  // Arena wall and the safety fence.
  g.strokeStyle = "#8fa1b0"; g.lineWidth = 1.6;
  g.beginPath(); g.arc(cx, cy, a.radius_m * s, 0, 2 * Math.PI); g.stroke();
  if (a.fence_radius_m) {
    g.strokeStyle = "#ffb300"; g.setLineDash([7, 5]); g.lineWidth = 1.3;
    g.beginPath(); g.arc(cx, cy, a.fence_radius_m * s, 0, 2 * Math.PI); g.stroke();
    g.setLineDash([]);
  }

  // Trails.
  const tNow = f.t_unix_s;
  for (const v of f.vehicles) {
    const tr = view.tracks.get(v.sysid);
    if (!tr || tr.length < 2) continue;
    g.strokeStyle = colorOf(v, f); g.lineWidth = 1.5;
    for (let i = 1; i < tr.length; i++) {
      const age = tNow - tr[i][3];
      if (age > TRAIL_S) continue;
      g.globalAlpha = 0.85 * (1 - age / TRAIL_S);
      g.beginPath(); g.moveTo(X(tr[i - 1][0]), Y(tr[i - 1][1])); g.lineTo(X(tr[i][0]), Y(tr[i][1])); g.stroke();
    }
    g.globalAlpha = 1;
  }

  // Vehicles; the capture radius around every target still to catch.
  let drawn = 0;
  for (const v of f.vehicles) {
    const p = v.pos_enu_m;
    if (!p) continue;
    const x = X(p[0]), y = Y(p[1]);
    const col = colorOf(v, f);
    g.lineWidth = 1.5;
    if (v.role !== "pursuer") {
      if (v.active) {
        g.strokeStyle = col; g.setLineDash([3, 3]);
        g.beginPath(); g.arc(x, y, Math.max(a.capture_radius_m * s, 3), 0, 2 * Math.PI); g.stroke();
        g.setLineDash([]);
      }
      g.fillStyle = v.active ? col : "#5f6b75";
      g.beginPath(); g.moveTo(x, y - 7); g.lineTo(x + 7, y); g.lineTo(x, y + 7); g.lineTo(x - 7, y); g.closePath(); g.fill();
      if (!v.active) { g.strokeStyle = "#d7dee5"; g.beginPath(); g.moveTo(x - 5, y - 5); g.lineTo(x + 5, y + 5); g.moveTo(x + 5, y - 5); g.lineTo(x - 5, y + 5); g.stroke(); }
    } else {
      const vel = v.vel_enu_m_s || [0, 1, 0];
      const hdg = Math.atan2(vel[0], vel[1]); // from north, clockwise
      g.save(); g.translate(x, y); g.rotate(hdg);
      g.beginPath(); g.moveTo(0, -9); g.lineTo(6, 6); g.lineTo(0, 3); g.lineTo(-6, 6); g.closePath();
      if (v.in_team && !v.released) { g.fillStyle = col; g.fill(); } else { g.strokeStyle = col; g.stroke(); }
      g.restore();
    }
    g.fillStyle = "#d7dee5"; g.font = "11px system-ui, sans-serif";
    g.fillText(String(v.sysid), x + 9, y - 7);
    drawn += 1;
  }
  c.dataset.vehicles = String(drawn);

  // Scale bar (bottom left) and legend (top right).
  const target = (w / 5) / s;
  const L = niceStep(target);
  const px = L * s, bx = 14, by = h - 16;
  g.strokeStyle = "#d7dee5"; g.lineWidth = 2;
  g.beginPath(); g.moveTo(bx, by - 5); g.lineTo(bx, by); g.lineTo(bx + px, by); g.lineTo(bx + px, by - 5); g.stroke();
  g.fillStyle = "#d7dee5"; g.font = "12px system-ui, sans-serif";
  g.fillText(L >= 1000 ? (L / 1000) + " km" : L + " m", bx + px / 2 - 14, by - 8);
  legend(g, w, a);
}

function legend(g, w, a) {
  const items = [
    ["tri", P_COLORS[0], "pursuer (hollow: out of team)"],
    ["dia", E_COLORS[0], "target, capture radius " + a.capture_radius_m + " m"],
    ["line", "#8fa1b0", "arena " + a.radius_m + " m"],
  ];
  if (a.fence_radius_m) items.push(["dash", "#ffb300", "fence " + a.fence_radius_m + " m"]);
  const x0 = w - 232, y0 = 10, lh = 17;
  g.fillStyle = "rgba(15,20,25,0.85)"; g.strokeStyle = "#26313b"; g.lineWidth = 1;
  g.fillRect(x0, y0, 222, items.length * lh + 10); g.strokeRect(x0, y0, 222, items.length * lh + 10);
  g.font = "11px system-ui, sans-serif";
  items.forEach(([kind, col, text], i) => {
    const x = x0 + 14, y = y0 + 14 + i * lh;
    g.fillStyle = col; g.strokeStyle = col; g.lineWidth = 1.5;
    if (kind === "tri") { g.beginPath(); g.moveTo(x, y - 6); g.lineTo(x + 5, y + 5); g.lineTo(x - 5, y + 5); g.closePath(); g.fill(); }
    if (kind === "dia") { g.beginPath(); g.moveTo(x, y - 6); g.lineTo(x + 6, y); g.lineTo(x, y + 6); g.lineTo(x - 6, y); g.closePath(); g.fill(); }
    if (kind === "line" || kind === "dash") {
      if (kind === "dash") g.setLineDash([5, 3]);
      g.beginPath(); g.moveTo(x - 7, y); g.lineTo(x + 7, y); g.stroke(); g.setLineDash([]);
    }
    g.fillStyle = "#c4ced7"; g.fillText(text, x + 14, y + 4);
  });
}

function drawAlt(f) {
  const c = $("alt");
  const [g, w, h] = fitCanvas(c);
  g.clearRect(0, 0, w, h);
  g.fillStyle = "#0b1015"; g.fillRect(0, 0, w, h);
  const a = f.arena;
  if (!a) return;
  const lo = Math.max(0, a.alt_min_m - 10), hi = a.alt_max_m + 10;
  const padL = 40, padR = 36, padT = 6, padB = 16;
  const Y = (u) => padT + (h - padT - padB) * (1 - (u - lo) / (hi - lo));
  const tNow = f.t_unix_s;
  const X = (t) => padL + (w - padL - padR) * (1 - (tNow - t) / ALT_WINDOW_S);
  g.font = "10px system-ui, sans-serif"; g.lineWidth = 1;
  const step = niceStep((hi - lo) / 4);
  for (let u = Math.ceil(lo / step) * step; u <= hi; u += step) {
    g.strokeStyle = "#1c2730"; g.beginPath(); g.moveTo(padL, Y(u)); g.lineTo(w - padR, Y(u)); g.stroke();
    g.fillStyle = "#6b7984"; g.fillText(u + " m", 4, Y(u) + 3);
  }
  for (let s = 0; s <= ALT_WINDOW_S; s += 15) {
    g.fillStyle = "#6b7984"; g.fillText(s === 0 ? "now" : "-" + s + " s", X(tNow - s) - 10, h - 3);
  }
  g.strokeStyle = "#8fa1b0"; g.lineWidth = 1.4;
  for (const u of [a.alt_min_m, a.alt_max_m]) { g.beginPath(); g.moveTo(padL, Y(u)); g.lineTo(w - padR, Y(u)); g.stroke(); }
  if (a.fence_alt_m) {
    g.strokeStyle = "#ffb300"; g.setLineDash([6, 4]);
    for (const u of a.fence_alt_m) { g.beginPath(); g.moveTo(padL, Y(u)); g.lineTo(w - padR, Y(u)); g.stroke(); }
    g.setLineDash([]);
  }
  for (const v of f.vehicles) {
    const tr = view.tracks.get(v.sysid);
    if (!tr || !tr.length) continue;
    const col = colorOf(v, f);
    g.strokeStyle = col; g.lineWidth = 1.4; g.beginPath();
    tr.forEach((p, i) => { const x = X(p[3]), y = Y(p[2]); if (i) g.lineTo(x, y); else g.moveTo(x, y); });
    g.stroke();
    const last = tr[tr.length - 1];
    g.fillStyle = col; g.beginPath(); g.arc(X(last[3]), Y(last[2]), 3, 0, 2 * Math.PI); g.fill();
    g.fillText(String(v.sysid), w - padR + 4, Y(last[2]) + 3);
  }
}

window.addEventListener("resize", render);

// ------------------------------------------------------------------ the buttons
function say(text, ok) {
  const m = $("msg");
  m.textContent = text;
  m.className = "msg " + (ok ? "ok" : "err");
}

async function call(method, path, body, contentType) {
  const headers = {};
  const token = $("token").value.trim();
  if (token) headers["authorization"] = "Bearer " + token;
  if (contentType) headers["content-type"] = contentType;
  let r;
  try {
    r = await fetch(path, { method, headers, body });
  } catch (e) {
    say(method + " " + path + ": " + e, false);
    return null;
  }
  let data = null;
  try { data = await r.json(); } catch (e) { /* no body */ }
  if (!r.ok) {
    const why = data && data.reason ? data.reason : r.statusText;
    say(`${method} ${path}: ${r.status} ${why}`, false);
    return null;
  }
  return data;
}

$("btn-start").onclick = async () => {
  const body = { seed: Number($("start-seed").value || 0) };
  const sc = $("start-scenario").value.trim();
  if (sc) body.scenario = sc;
  const d = await call("POST", "/engagements", JSON.stringify(body), "application/json");
  if (d) say("engagement " + d.state + ": " + (d.scenario || ""), true);
};
$("btn-stop").onclick = async () => {
  const d = await call("POST", "/engagements/current/stop");
  if (d) say("stopped: " + (d.outcome || d.state) + (d.reason ? " (" + d.reason + ")" : ""), true);
};
$("btn-upload").onclick = async () => {
  const file = $("policy-file").files[0];
  if (!file) { say("choose a checkpoint file first", false); return; }
  const d = await call("PUT", "/policy", file, "application/octet-stream");
  if (d) say("policy " + d.name + " (" + d.id.slice(0, 12) + ") flies from the next tick", true);
};
$("btn-rollback").onclick = async () => {
  const d = await call("POST", "/policy/rollback");
  if (d) say("rolled back to " + d.name + " (" + d.id.slice(0, 12) + ")", true);
};

connect();
