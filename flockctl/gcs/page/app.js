// flockctl ground station page: plain JavaScript and canvas, no library, nothing fetched
// from anywhere but the ground station itself. State arrives on /api/ws (polling /api/state
// if WebSockets fail); commands go to POST /api/command, a vehicle's Land / RTL (over its own
// MAVLink link, after a confirmation) to POST /api/vehicle/command. Every text from the swarm
// is put in the page with textContent, never as HTML.
"use strict";

const TOKEN = new URLSearchParams(location.search).get("token");
const HEADERS = TOKEN ? { "Authorization": "Bearer " + TOKEN } : {};
const COLORS = {
  IDLE: "#8a96a3", ARMING: "#c8a2ff", TAKEOFF: "#b48cff", READY: "#6fb7ff", FLOCKING: "#4fd17a",
  HOLD: "#ffc857", LANDING: "#ff9f43", LANDED: "#7d8a99", FAULT: "#ff4d4d", RTL: "#ff7ab8",
};
const SERIES_S = 120;

const flock = window.__flock = {
  state: null, updates: 0, latencies: [], lastSeq: {}, selected: new Set(), trails: {},
  series: { t: [], gamma: [], sep: [], disp: [], nb: [] }, rateTimes: [], errors: 0,
  // the go-to goal being chosen (drawn dashed until confirmed or cancelled); picking: the next
  // map click sets it
  pendingGoal: null, picking: false,
  // the timeline's marks by id (GET /api/timeline fills a gap; each state brings the newest)
  timeline: new Map(), timelineFetching: false,
};
// the command waiting for the operator's confirmation (#confirm): {kind, text}
let pendingConfirm = null;
// auto: the view follows the flock until the operator zooms or pans (double-click: follow again)
const view = { cx: 0, cy: 0, scale: 8, auto: true, drag: null };
const $ = (id) => document.getElementById(id);

// ------------------------------------------------------------------------- data in
function apply(s) {
  flock.state = s;
  flock.updates += 1;
  const nowMs = Date.now();
  flock.rateTimes.push(nowMs);
  while (flock.rateTimes.length && nowMs - flock.rateTimes[0] > 2000) flock.rateTimes.shift();
  const trailS = (s.frame && s.frame.trail_s) || 20;
  for (const a of s.agents) {
    if (a.seq !== flock.lastSeq[a.id] && a.t_s) {
      flock.lastSeq[a.id] = a.seq;
      flock.latencies.push(nowMs / 1000 - a.t_s);
      if (flock.latencies.length > 5000) flock.latencies.splice(0, 1000);
    }
    const tr = flock.trails[a.id] || (flock.trails[a.id] = []);
    const last = tr[tr.length - 1];
    if (!a.left && (!last || s.t_unix_s - last[0] >= 0.2)) tr.push([s.t_unix_s, a.pos_enu_m[0], a.pos_enu_m[1]]);
    while (tr.length && s.t_unix_s - tr[0][0] > trailS) tr.shift();
  }
  const m = s.metrics || {};
  const ser = flock.series;
  if (!ser.t.length || s.t_unix_s - ser.t[ser.t.length - 1] >= 0.2) {
    ser.t.push(s.t_unix_s); ser.gamma.push(m.gamma ?? null); ser.sep.push(m.min_separation_m ?? null);
    ser.disp.push(m.velocity_dispersion_m_s ?? null); ser.nb.push(m.neighbors_mean ?? null);
    while (ser.t.length && s.t_unix_s - ser.t[0] > SERIES_S) for (const k in ser) ser[k].shift();
  }
  mergeTimeline(s.timeline || []);
  renderHeader(s); renderTable(s); renderVehicles(s); renderAlerts(s); renderCommands(s); renderReplay(s);
  scheduleDraw();
}

// ------------------------------------------------------------------------- timeline
function mergeTimeline(marks) {
  const tl = flock.timeline;
  let last = 0;
  for (const id of tl.keys()) last = Math.max(last, id);
  if (marks.length && marks[marks.length - 1].id < last) { tl.clear(); last = 0; } // a replay went back
  if (marks.length && marks[0].id > last + 1 && !flock.timelineFetching) {
    // marks we never saw (the page opened late, or many came at once): fetch them
    flock.timelineFetching = true;
    fetch("api/timeline?after=" + last, { headers: HEADERS }).then((r) => r.json())
      .then((j) => { for (const m of j.marks) tl.set(m.id, m); scheduleDraw(); })
      .catch(() => {}).finally(() => { flock.timelineFetching = false; });
  }
  for (const m of marks) tl.set(m.id, m);
  if (tl.size > 5000) for (const id of [...tl.keys()].slice(0, tl.size - 5000)) tl.delete(id);
}

const TL_ROWS = { command: ["#6fb7ff", 9], lifecycle: ["#4fd17a", 22], alert: ["#ff7a6b", 35], run: ["#ffc857", 48] };
let tlPoints = [];
function drawTimeline() {
  const cv = $("timeline"), s = flock.state;
  const dpr = window.devicePixelRatio || 1, r = cv.getBoundingClientRect();
  const w = r.width, h = r.height;
  if (cv.width !== Math.round(w * dpr) || cv.height !== Math.round(h * dpr)) { cv.width = Math.round(w * dpr); cv.height = Math.round(h * dpr); }
  const g = cv.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.fillStyle = "#0c1014"; g.fillRect(0, 0, w, h);
  tlPoints = [];
  const marks = [...flock.timeline.values()];
  if (!s || !marks.length) return;
  const t1 = Math.max(s.t_unix_s, marks[marks.length - 1].t_unix_s);
  const t0 = Math.min(marks[0].t_unix_s, t1 - 10);
  const x = (t) => 70 + (w - 80) * (t - t0) / Math.max(t1 - t0, 1e-6);
  g.font = "10px sans-serif";
  for (const [kind, [col, y]] of Object.entries(TL_ROWS)) { g.fillStyle = "#6b7785"; g.fillText(kind, 4, y + 3); }
  const t0ep = s.epoch ? s.epoch.t0_unix_s : null;
  const step = niceStep((t1 - t0) / 6);
  g.fillStyle = "#4d5a68";
  const ref = t0ep !== null ? t0ep : t0;
  for (let t = Math.ceil((t0 - ref) / step) * step; ref + t <= t1; t += step) {
    const px = x(ref + t); g.fillRect(px, 0, 1, 3); g.fillText((t0ep !== null ? "t=" : "+") + (+t.toFixed(1)) + " s", px + 2, h - 2);
  }
  for (const m of marks) {
    const row = TL_ROWS[m.kind] || TL_ROWS.run;
    const px = x(m.t_unix_s);
    g.fillStyle = row[0]; g.fillRect(px - 1, row[1] - 5, 3, 10);
    tlPoints.push([px, row[1], m]);
  }
}

function setupTimeline() {
  const cv = $("timeline"), tip = $("tl-tip");
  cv.addEventListener("mousemove", (e) => {
    const r = cv.getBoundingClientRect(), mx = e.clientX - r.left, my = e.clientY - r.top;
    let best = null, bd = 8;
    for (const [px, py, m] of tlPoints) { const d = Math.hypot(px - mx, (py - my) / 3); if (d < bd) { bd = d; best = m; } }
    if (!best) { tip.classList.add("hidden"); return; }
    const s = flock.state, ep = s && s.epoch ? s.epoch.t0_unix_s : null;
    tip.textContent = (ep !== null ? "t=" + (best.t_unix_s - ep).toFixed(1) + " s  " : new Date(best.t_unix_s * 1000).toLocaleTimeString() + "  ") + best.text;
    tip.style.left = Math.min(mx, r.width - 300) + "px";
    tip.classList.remove("hidden");
  });
  cv.addEventListener("mouseleave", () => tip.classList.add("hidden"));
}

function loadHistory(h) {
  const ser = flock.series;
  for (const m of h || []) {
    ser.t.push(m.t_unix_s); ser.gamma.push(m.gamma ?? null); ser.sep.push(m.min_separation_m ?? null);
    ser.disp.push(m.velocity_dispersion_m_s ?? null); ser.nb.push(m.neighbors_mean ?? null);
  }
}

function setConn(text, cls) { const c = $("conn"); c.textContent = text; c.className = cls; }

function connect() {
  fetch("api/state?history=1" + (TOKEN ? "&token=" + encodeURIComponent(TOKEN) : ""), { headers: HEADERS })
    .then((r) => r.json()).then((s) => { loadHistory(s.history); delete s.history; apply(s); })
    .catch(() => {});
  openSocket(0);
}

function openSocket(failures) {
  const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host +
    location.pathname.replace(/[^/]*$/, "") + "api/ws" + (TOKEN ? "?token=" + encodeURIComponent(TOKEN) : "");
  let opened = false;
  let ws;
  try { ws = new WebSocket(url); } catch (e) { return poll(); }
  ws.binaryType = "arraybuffer";
  const dec = new TextDecoder();
  ws.onopen = () => { opened = true; setConn("live", "ok"); };
  ws.onmessage = (ev) => {
    try { apply(JSON.parse(typeof ev.data === "string" ? ev.data : dec.decode(ev.data))); }
    catch (e) { flock.errors += 1; console.error(e); }
  };
  ws.onclose = () => {
    setConn("disconnected - retrying", "bad");
    if (!opened && failures >= 2) return poll();
    setTimeout(() => openSocket(opened ? 0 : failures + 1), 1000);
  };
}

function poll() {
  setConn("live (polling)", "warn");
  const tick = () => fetch("api/state", { headers: HEADERS }).then((r) => r.json()).then(apply)
    .catch(() => setConn("disconnected - retrying", "bad")).finally(() => setTimeout(tick, 150));
  tick();
}

// ------------------------------------------------------------------------- header, table
function fmt(x, d) { return x === null || x === undefined ? "-" : Number(x).toFixed(d); }

function renderHeader(s) {
  $("swarm").textContent = "swarm " + s.swarm;
  const live = s.agents.filter((a) => !a.left).length;
  $("counts").textContent = live + " agents" + (s.agents.length > live ? ", " + (s.agents.length - live) + " left" : "")
    + (s.vehicles.length ? ", " + s.vehicles.length + " vehicles heard" : "");
  $("epoch").textContent = s.epoch ? "epoch " + s.epoch.id + "  t = " + fmt(s.epoch.t_s, 1) + " s" : "epoch -";
  $("rate").textContent = (flock.rateTimes.length / 2).toFixed(0) + " updates/s";
  const bp = $("bad-payloads");
  bp.textContent = "bad payloads " + s.bad_payloads.total;
  bp.className = s.bad_payloads.total ? "warn" : "";
  const rf = $("refused"), why = (s.refused && s.refused.by_reason) || {};
  rf.textContent = "refused " + ((s.refused && s.refused.total) || 0);
  rf.className = s.refused && s.refused.total ? "warn" : "";
  rf.title = "well-formed payloads the ground station's bus refused"
    + Object.keys(why).sort().filter((k) => why[k]).map((k) => "\n" + k + ": " + why[k]).join("");
  const sel = [...flock.selected];
  $("target-label").textContent = sel.length ? "to selected: " + sel.sort((a, b) => a - b).join(", ") : "to all agents";
}

function renderTable(s) {
  const tbody = document.querySelector("#agents tbody");
  const rows = new Map([...tbody.children].map((tr) => [Number(tr.dataset.id), tr]));
  const veh = new Map(s.vehicles.map((v) => [v.sysid, v]));
  let prev = null;
  for (const a of s.agents) {
    let tr = rows.get(a.id);
    if (!tr) {
      tr = document.createElement("tr");
      tr.dataset.id = a.id;
      for (let k = 0; k < 11; k++) tr.appendChild(document.createElement("td"));
      for (const [kind, label] of [["land", "Leave"], ["rtl", "Home"]]) {
        const b = document.createElement("button");
        b.className = "small acmd"; b.dataset.akind = kind; b.textContent = label;
        b.addEventListener("click", () => askAgent(kind, a.id));
        tr.children[10].appendChild(b);
      }
      const cb = document.createElement("input");
      cb.type = "checkbox"; cb.className = "sel";
      cb.addEventListener("change", () => { toggleSelect(a.id, cb.checked); });
      tr.children[0].appendChild(cb);
      tr.children[2].className = "lifecycle";
    }
    rows.delete(a.id);
    if (tr.previousSibling !== prev || tr.parentNode !== tbody) tbody.insertBefore(tr, prev ? prev.nextSibling : tbody.firstChild);
    prev = tr;
    const c = tr.children;
    c[1].textContent = a.id;
    c[2].textContent = a.lifecycle;
    c[2].style.color = a.left ? "" : (COLORS[a.lifecycle] || "");
    c[3].textContent = fmt(a.alt_m, 1);
    c[4].textContent = fmt(a.speed_m_s, 2);
    c[5].textContent = a.heading_deg === null ? "-" : fmt(a.heading_deg, 0);
    c[6].textContent = fmt(a.age_s, 2);
    c[7].textContent = a.left ? "-" : a.neighbors.length;
    const v = a.vehicle !== null ? veh.get(a.vehicle) : null;
    c[8].textContent = v ? (v.mode || "?") : "-";
    c[8].title = v ? "vehicle " + v.sysid + (v.armed ? ", armed" : ", disarmed") + ", heard " + fmt(v.age_s, 1) + " s ago" : "";
    c[8].className = v && !v.armed ? "disarmed" : "";
    c[10].style.visibility = a.left ? "hidden" : "";  // no actions for an agent gone
    c[9].textContent = "";
    const flag = (cls, text) => { const f = document.createElement("span"); f.className = "flag " + cls; f.textContent = text; c[9].appendChild(f); };
    if (a.lost) flag("lost", "LOST " + (v ? v.mode || "?" : "?"));
    if (v && lowBattery(v.battery_pct)) flag("battery", "BATTERY " + v.battery_pct + " %");
    if (a.left) flag("left", "left " + fmt(a.left_ago_s, 0) + " s ago");
    else if (a.stale) flag("stale", "STALE");
    if (a.fault) flag("fault", "FAULT");
    tr.className = (a.left ? "left" : a.fault ? "fault" : a.stale ? "stale" : "") + (flock.selected.has(a.id) ? " selected" : "");
    tr.children[0].firstChild.checked = flock.selected.has(a.id);
  }
  for (const tr of rows.values()) tr.remove();
}

// a vehicle's battery as its autopilot reports it ("78 % 15.9 V"), "-" where it says nothing
function batteryText(pct, volts) {
  const parts = [];
  if (pct !== undefined && pct !== null) parts.push(pct + " %");
  if (volts !== undefined && volts !== null) parts.push(fmt(volts, 1) + " V");
  return parts.length ? parts.join(" ") : "-";
}
function lowBattery(pct) {
  const lim = flock.state && flock.state.frame ? flock.state.frame.low_battery_pct : null;
  return pct !== undefined && pct !== null && lim !== null && lim !== undefined && pct <= lim;
}
function gnssText(fix, sats) {
  if (fix === undefined || fix === null) return "-";
  return fix + (sats !== undefined && sats !== null ? " " + sats + " sats" : "");
}

// each heard vehicle: its status (agent / lost / down / no agent / silent), PX4 mode, and
// Land / RTL to its autopilot (behind #vconfirm)
function renderVehicles(s) {
  const tbody = document.querySelector("#vehicles tbody");
  const rows = new Map([...tbody.children].map((tr) => [Number(tr.dataset.sysid), tr]));
  for (const v of s.vehicles) {
    let tr = rows.get(v.sysid);
    if (!tr) {
      tr = document.createElement("tr");
      tr.dataset.sysid = v.sysid;
      for (let k = 0; k < 11; k++) tr.appendChild(document.createElement("td"));
      tr.children[6].className = "battery"; tr.children[7].className = "gnss";
      for (const [kind, label] of [["land", "Land"], ["rtl", "RTL"]]) {
        const b = document.createElement("button");
        b.className = "small vcmd"; b.dataset.vkind = kind; b.textContent = label;
        b.addEventListener("click", () => askVehicle(kind, v.sysid));
        tr.children[10].appendChild(b);
      }
      tbody.appendChild(tr);
    }
    rows.delete(v.sysid);
    const c = tr.children;
    c[0].textContent = v.sysid;
    c[1].textContent = v.agent === null || v.agent === undefined ? "-" : v.agent;
    c[2].textContent = v.status === "lost" ? "LOST" : v.status;
    c[3].textContent = v.mode || "?";
    c[4].textContent = v.armed ? "armed" : "disarmed";
    c[5].textContent = v.in_air === true ? "yes" : v.in_air === false ? "no" : "?";
    c[6].textContent = batteryText(v.battery_pct, v.battery_v);
    c[6].classList.toggle("low", lowBattery(v.battery_pct));
    c[7].textContent = gnssText(v.gnss_fix, v.satellites);
    c[7].classList.toggle("low", v.gnss_fix_type !== undefined && v.gnss_fix_type !== null && v.gnss_fix_type < 3);
    c[8].textContent = fmt(v.agent_last_heard_s, 1);
    c[9].textContent = fmt(v.age_s, 1);
    tr.className = "veh-" + v.status.replace(" ", "");
  }
  for (const tr of rows.values()) tr.remove();
  $("vehiclebox").className = "panel" + (s.vehicles.some((v) => v.lost) ? " warn" : "") + (s.vehicles.length ? "" : " hidden");
  const ul = $("vcmdlog");
  ul.textContent = "";
  for (const r of s.vehicle_commands || []) {
    const li = document.createElement("li");
    li.dataset.id = r.id;
    li.className = "vack-" + r.state.replace(/ /g, "").replace(/_/g, "").toLowerCase();
    li.textContent = new Date(r.issued_unix_s * 1000).toLocaleTimeString() + " " + r.kind.toUpperCase() +
      " #" + r.id + " -> vehicle " + r.sysid + (r.agent !== null ? " (agent " + r.agent + ")" : "") + ":  " + r.state +
      (r.latency_s !== null ? " in " + r.latency_s + " s" : "") + (r.attempts > 1 ? ", " + r.attempts + " attempts" : "");
    ul.appendChild(li);
  }
}

let vpending = null;
function askVehicle(kind, sysid) {
  const v = flock.state && flock.state.vehicles.find((x) => x.sysid === sysid);
  const what = kind === "land" ? "LAND (descend where it is)" : "RTL (fly home and land)";
  $("vconfirm-text").textContent = what + " vehicle " + sysid + (v && v.agent !== null ? " (agent " + v.agent + ")" : "") +
    ", by its autopilot, now in " + (v ? v.mode || "?" : "?") +
    (v && v.status === "agent" ? "? Its agent still flies it: this takes the vehicle from it." : "?");
  vpending = { kind, sysid };
  $("vconfirm").classList.remove("hidden");
}

function sendVehicleCommand(kind, sysid) {
  $("vcmd-error").textContent = "";
  return fetch("api/vehicle/command", { method: "POST", headers: { ...HEADERS, "Content-Type": "application/json" },
    body: JSON.stringify({ kind, sysid }) })
    .then((r) => r.json().then((j) => { if (!r.ok) throw new Error(j.error || r.statusText); return j; }))
    .catch((e) => { $("vcmd-error").textContent = "vehicle command not sent: " + e.message; });
}

function toggleSelect(id, on) {
  if (on) flock.selected.add(id); else flock.selected.delete(id);
  if (flock.state) { renderHeader(flock.state); renderTable(flock.state); scheduleDraw(); }
}

function renderAlerts(s) {
  const ul = $("alerts");
  ul.textContent = "";
  for (const al of s.alerts.slice().reverse()) {
    const li = document.createElement("li");
    li.className = "alert " + al.kind + (al.active ? " active" : " cleared");
    li.dataset.id = al.id;
    const t = document.createElement("span");
    t.textContent = new Date(al.t_unix_s * 1000).toLocaleTimeString() + "  " + al.text + (al.active ? "" : " (cleared)");
    const b = document.createElement("button");
    b.className = "small ack"; b.textContent = "ack";
    b.addEventListener("click", () => ackAlerts([al.id]));
    li.appendChild(t); li.appendChild(b);
    ul.appendChild(li);
  }
  $("alertbox").className = "panel" + (s.alerts.some((a) => a.active) ? " warn" : "");
}

function renderCommands(s) {
  const ul = $("cmdlog");
  ul.textContent = "";
  for (const c of s.commands) {
    const li = document.createElement("li");
    li.dataset.id = c.id;
    const head = document.createElement("span");
    const station = c.kind === "migrate" && c.velocity && !c.velocity[0] && !c.velocity[1];
    head.textContent = new Date(c.issued_unix_s * 1000).toLocaleTimeString() + " " + (station ? "STATION" : c.kind.toUpperCase()) +
      (c.velocity && !station ? " [" + c.velocity.join(", ") + "]" : "") + (c.goal ? " to " + c.goal.map((x) => x.toFixed(1)).join(" E, ") + " N" : "") +
      " #" + c.id + " -> " +
      (c.targets ? c.targets.join(",") : "all") + ":  ";
    li.appendChild(head);
    for (const [id, ack] of Object.entries(c.acks)) {
      const sp = document.createElement("span");
      sp.className = "ack-" + ack.state.replace(" ", "");
      sp.dataset.agent = id;
      sp.textContent = id + (ack.state === "acked" || ack.state === "received" ? "\u2713 " : ack.state === "pending" ? "\u2026 " : ack.state === "sent" ? "\u2192 " : "\u2717 ");
      sp.title = ack.state + (ack.latency_s !== undefined ? " in " + ack.latency_s + " s" : "") +
        (ack.received_s !== undefined ? " (received in " + ack.received_s + " s)" : "");
      li.appendChild(sp);
    }
    ul.appendChild(li);
  }
}

let sliding = false;
function renderReplay(s) {
  const rp = s.info && s.info.replay;
  if (!rp) return;
  $("replay").classList.remove("hidden");
  $("commands").classList.add("hidden");
  const sl = $("rp-slider");
  sl.max = rp.duration_s;
  if (!sliding) sl.value = rp.t_s;
  $("rp-time").textContent = rp.t_s.toFixed(1) + " / " + rp.duration_s.toFixed(0) + " s";
  $("rp-play").textContent = rp.paused ? "play" : "pause";
}

function replayControl(body) {
  return fetch("api/replay", { method: "POST", headers: { ...HEADERS, "Content-Type": "application/json" }, body: JSON.stringify(body) });
}

function setupReplay() {
  const sl = $("rp-slider");
  sl.addEventListener("input", () => { sliding = true; });
  sl.addEventListener("change", () => {
    sliding = false;
    for (const k in flock.trails) delete flock.trails[k];
    for (const k in flock.series) flock.series[k].length = 0;
    replayControl({ seek_s: Number(sl.value) });
  });
  $("rp-play").addEventListener("click", () => replayControl({ paused: $("rp-play").textContent === "pause" }));
  $("rp-speed").addEventListener("change", () => replayControl({ speed: Number($("rp-speed").value) }));
}

// ------------------------------------------------------------------------- commands
function sendCommand(kind, goal, targets) {
  const body = { kind, id: "p" + Date.now().toString(36) + Math.random().toString(36).slice(2, 8) };
  const sel = targets || [...flock.selected];
  if (sel.length) body.targets = sel;
  if (kind === "migrate") body.velocity = [Number($("mig-vx").value), Number($("mig-vy").value)];
  if (kind === "goto") body.goal = goal;
  $("cmd-error").textContent = "";
  return fetch("api/command", { method: "POST", headers: { ...HEADERS, "Content-Type": "application/json" }, body: JSON.stringify(body) })
    .then((r) => r.json().then((j) => { if (!r.ok) throw new Error(j.error || r.statusText); return j; }))
    .catch((e) => { $("cmd-error").textContent = "command not sent: " + e.message; });
}

function ackAlerts(ids) {
  return fetch("api/alerts/ack", { method: "POST", headers: { ...HEADERS, "Content-Type": "application/json" },
    body: JSON.stringify(ids ? { ids } : {}) });
}

function whom() {
  const sel = [...flock.selected];
  return sel.length ? "agents " + sel.join(", ") : "ALL agents";
}

function ask(kind, text, goal) {
  pendingConfirm = { kind, goal };
  $("confirm-text").textContent = text;
  $("confirm").classList.remove("hidden");
}

// a go-to: the goal drawn on the map (dashed) and a confirmation first
function askGoto(e, n) {
  if (!Number.isFinite(e) || !Number.isFinite(n)) { $("cmd-error").textContent = "go to: E and N must be numbers"; return; }
  flock.pendingGoal = [e, n];
  $("goto-e").value = e.toFixed(1); $("goto-n").value = n.toFixed(1);
  const live = flock.state ? flock.state.agents.filter((a) => !a.left) : [];
  let far = "";
  if (live.length) {
    const ce = live.reduce((x, a) => x + a.pos_enu_m[0], 0) / live.length, cn = live.reduce((x, a) => x + a.pos_enu_m[1], 0) / live.length;
    far = ", " + Math.hypot(e - ce, n - cn).toFixed(0) + " m from the flock";
  }
  ask("goto", "GO TO " + e.toFixed(1) + " E, " + n.toFixed(1) + " N (" + whom() + far + ")?", [e, n]);
  scheduleDraw();
}

// one agent's own action (its row's buttons), after a confirmation: LAND takes it out of the
// flock (it lands; the others close the gap), RTL sends it home; to that agent only
function askAgent(kind, id) {
  const what = kind === "land" ? "LEAVE the flock: agent " + id + " lands where it is, the others close the gap"
    : "HOME: agent " + id + " returns to its launch point and lands (RTL)";
  pendingConfirm = { kind, targets: [id] };
  $("confirm-text").textContent = what + "?";
  $("confirm").classList.remove("hidden");
}

function setPicking(on) {
  flock.picking = on;
  $("cmd-goto-pick").classList.toggle("armed", on);
  $("maphelp").textContent = on ? "click the map where the flock should go (Esc: cancel)" : "wheel: zoom, drag: pan, double-click: fit";
  $("map").style.cursor = on ? "crosshair" : "";
}

function setupControls() {
  for (const b of document.querySelectorAll("button[data-kind]")) {
    b.addEventListener("click", () => {
      const kind = b.dataset.kind;
      if (kind === "kill") {
        ask("kill", "KILL (motors off, vehicles fall) " + whom() + "?");
        return;
      }
      sendCommand(kind);
    });
  }
  $("cmd-goto-pick").addEventListener("click", () => setPicking(!flock.picking));
  $("cmd-goto").addEventListener("click", () => askGoto(Number($("goto-e").value), Number($("goto-n").value)));
  window.addEventListener("keydown", (e) => { if (e.key === "Escape") setPicking(false); });
  $("confirm-yes").addEventListener("click", () => {
    $("confirm").classList.add("hidden");
    const p = pendingConfirm; pendingConfirm = null;
    if (p) sendCommand(p.kind, p.goal, p.targets);
    flock.pendingGoal = null; scheduleDraw();
  });
  $("confirm-no").addEventListener("click", () => {
    $("confirm").classList.add("hidden"); pendingConfirm = null; flock.pendingGoal = null; scheduleDraw();
  });
  $("vconfirm-yes").addEventListener("click", () => {
    $("vconfirm").classList.add("hidden");
    if (vpending) sendVehicleCommand(vpending.kind, vpending.sysid);
    vpending = null;
  });
  $("vconfirm-no").addEventListener("click", () => { $("vconfirm").classList.add("hidden"); vpending = null; });
  $("ack-all").addEventListener("click", () => ackAlerts(null));
  $("sel-none").addEventListener("click", () => { flock.selected.clear(); if (flock.state) toggleSelect(-1, false); });
  const cv = $("map");
  cv.addEventListener("wheel", (e) => {
    e.preventDefault();
    const f = Math.exp(-e.deltaY * 0.0015);
    view.scale = Math.min(400, Math.max(0.05, view.scale * f)); view.auto = false; scheduleDraw();
  }, { passive: false });
  cv.addEventListener("mousedown", (e) => { view.drag = [e.clientX, e.clientY, view.cx, view.cy, false]; });
  window.addEventListener("mouseup", (e) => {
    if (view.drag && !view.drag[4]) {
      if (flock.picking) { setPicking(false); askGoto(...fromPx(e)); } else pickAgent(e);
    }
    view.drag = null;
  });
  window.addEventListener("mousemove", (e) => {
    if (!view.drag) return;
    const dx = e.clientX - view.drag[0], dy = e.clientY - view.drag[1];
    if (Math.abs(dx) + Math.abs(dy) > 3) view.drag[4] = true;
    view.cx = view.drag[2] - dx / view.scale; view.cy = view.drag[3] + dy / view.scale;
    view.auto = false; scheduleDraw();
  });
  cv.addEventListener("dblclick", () => { view.auto = true; scheduleDraw(); });
}

function pickAgent(e) {
  const s = flock.state; if (!s) return;
  const r = $("map").getBoundingClientRect();
  const x = e.clientX - r.left, y = e.clientY - r.top;
  let best = null, bd = 14;
  for (const a of s.agents) {
    const [px, py] = toPx(a.pos_enu_m[0], a.pos_enu_m[1]);
    const d = Math.hypot(px - x, py - y);
    if (d < bd) { bd = d; best = a; }
  }
  if (best) toggleSelect(best.id, !flock.selected.has(best.id));
}

// ------------------------------------------------------------------------- map
let drawPending = false;
function scheduleDraw() { if (!drawPending) { drawPending = true; requestAnimationFrame(draw); } }
let W = 800, H = 600;
function toPx(e, n) { return [W / 2 + (e - view.cx) * view.scale, H / 2 - (n - view.cy) * view.scale]; }
// a mouse event on the map -> (east, north) m
function fromPx(ev) {
  const r = $("map").getBoundingClientRect();
  return [view.cx + (ev.clientX - r.left - W / 2) / view.scale, view.cy - (ev.clientY - r.top - H / 2) / view.scale];
}

// the flock's steering on the map: a go-to's goal (solid: sent; dashed: waiting for the
// confirmation) with the centroid's way to it, a migration's velocity as an arrow (10 s of it)
function drawSteering(g, s) {
  const st = s.steering;
  const c = st && st.centroid_enu_m;
  const cross = (e, n, col, dashed, label) => {
    const [x, y] = toPx(e, n);
    g.strokeStyle = col; g.lineWidth = 2; g.setLineDash(dashed ? [4, 3] : []);
    g.beginPath(); g.arc(x, y, 9, 0, 2 * Math.PI); g.moveTo(x - 13, y); g.lineTo(x + 13, y); g.moveTo(x, y - 13); g.lineTo(x, y + 13); g.stroke();
    g.setLineDash([]); g.fillStyle = col; g.font = "11px sans-serif"; g.fillText(label, x + 12, y + 16);
  };
  if (st && st.kind === "goto" && st.goal_enu_m) {
    const [ge, gn] = st.goal_enu_m;
    if (c) {
      const [x0, y0] = toPx(c[0], c[1]), [x1, y1] = toPx(ge, gn);
      g.strokeStyle = "rgba(255,200,87,0.6)"; g.lineWidth = 1; g.setLineDash([2, 4]);
      g.beginPath(); g.moveTo(x0, y0); g.lineTo(x1, y1); g.stroke(); g.setLineDash([]);
    }
    cross(ge, gn, "#ffc857", false, "go to " + ge.toFixed(0) + " E " + gn.toFixed(0) + " N" +
      (st.distance_m !== null ? ": " + st.distance_m.toFixed(1) + " m to go" : ""));
  } else if (st && st.kind === "migrate" && st.velocity && c) {
    const [vx, vy] = st.velocity, [x0, y0] = toPx(c[0], c[1]), [x1, y1] = toPx(c[0] + 10 * vx, c[1] + 10 * vy);
    const a = Math.atan2(y1 - y0, x1 - x0);
    g.strokeStyle = "#ffc857"; g.fillStyle = "#ffc857"; g.lineWidth = 2;
    g.beginPath(); g.moveTo(x0, y0); g.lineTo(x1, y1); g.stroke();
    g.beginPath(); g.moveTo(x1, y1); g.lineTo(x1 - 10 * Math.cos(a - 0.4), y1 - 10 * Math.sin(a - 0.4));
    g.lineTo(x1 - 10 * Math.cos(a + 0.4), y1 - 10 * Math.sin(a + 0.4)); g.closePath(); g.fill();
    g.font = "11px sans-serif"; g.fillText("migrate " + vx.toFixed(1) + ", " + vy.toFixed(1) + " m/s", x1 + 6, y1 - 6);
  } else if (st && st.kind === "station" && c) {
    const [x, y] = toPx(c[0], c[1]);
    g.strokeStyle = "#ffc857"; g.lineWidth = 1; g.strokeRect(x - 8, y - 8, 16, 16);
    g.fillStyle = "#ffc857"; g.font = "11px sans-serif"; g.fillText("station", x + 11, y + 16);
  }
  if (flock.pendingGoal) cross(flock.pendingGoal[0], flock.pendingGoal[1], "#ffffff", true, "go to? (confirm)");
}

function niceStep(minM) {
  const p = Math.pow(10, Math.floor(Math.log10(minM)));
  for (const k of [1, 2, 5, 10]) if (k * p >= minM) return k * p;
  return 10 * p;
}

function fit(s) {
  const pts = s.agents.filter((a) => !a.left).map((a) => a.pos_enu_m).concat(s.vehicles.filter((v) => v.pos_enu_m).map((v) => v.pos_enu_m));
  if (!pts.length) return;
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (const p of pts) { x0 = Math.min(x0, p[0]); x1 = Math.max(x1, p[0]); y0 = Math.min(y0, p[1]); y1 = Math.max(y1, p[1]); }
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const scale = Math.min(60, 0.75 * Math.min(W / Math.max(x1 - x0, 10), H / Math.max(y1 - y0, 10)));
  // follow smoothly; re-zoom only when the flock no longer fits or became much smaller
  view.cx += 0.3 * (cx - view.cx); view.cy += 0.3 * (cy - view.cy);
  if (scale < view.scale || scale > 1.6 * view.scale) view.scale = scale;
}

function draw() {
  drawPending = false;
  const cv = $("map");
  const dpr = window.devicePixelRatio || 1;
  const r = cv.getBoundingClientRect();
  W = r.width; H = r.height;
  if (cv.width !== Math.round(W * dpr) || cv.height !== Math.round(H * dpr)) { cv.width = Math.round(W * dpr); cv.height = Math.round(H * dpr); }
  const g = cv.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.fillStyle = "#0c1014"; g.fillRect(0, 0, W, H);
  const s = flock.state;
  if (!s) { drawPlots(); return; }
  if (view.auto) fit(s);
  // metric grid
  const step = niceStep(60 / view.scale);
  g.strokeStyle = "#1c252f"; g.lineWidth = 1; g.fillStyle = "#4d5a68"; g.font = "10px sans-serif";
  const e0 = view.cx - W / 2 / view.scale, e1 = view.cx + W / 2 / view.scale;
  const n0 = view.cy - H / 2 / view.scale, n1 = view.cy + H / 2 / view.scale;
  for (let e = Math.ceil(e0 / step) * step; e <= e1; e += step) {
    const [x] = toPx(e, 0); g.beginPath(); g.moveTo(x, 0); g.lineTo(x, H); g.stroke(); g.fillText(+e.toFixed(3) + " E", x + 2, H - 4);
  }
  for (let n = Math.ceil(n0 / step) * step; n <= n1; n += step) {
    const [, y] = toPx(0, n); g.beginPath(); g.moveTo(0, y); g.lineTo(W, y); g.stroke(); g.fillText(+n.toFixed(3) + " N", 2, y - 2);
  }
  // geofence and datum
  const fr = s.frame;
  const [ox, oy] = toPx(0, 0);
  g.strokeStyle = "#a33"; g.setLineDash([6, 4]); g.beginPath(); g.arc(ox, oy, fr.geofence_radius_m * view.scale, 0, 2 * Math.PI); g.stroke(); g.setLineDash([]);
  g.strokeStyle = "#9aa7b5"; g.beginPath(); g.moveTo(ox - 7, oy); g.lineTo(ox + 7, oy); g.moveTo(ox, oy - 7); g.lineTo(ox, oy + 7); g.stroke();
  g.fillStyle = "#9aa7b5";
  g.fillText("datum " + fr.datum.lat_deg.toFixed(6) + ", " + fr.datum.lon_deg.toFixed(6), ox + 8, oy + 12);
  // trails
  g.lineWidth = 1.2;
  for (const a of s.agents) {
    const tr = flock.trails[a.id]; if (!tr || tr.length < 2) continue;
    g.strokeStyle = a.left ? "#333a42" : "rgba(120,170,220,0.45)";
    g.beginPath();
    tr.forEach((p, k) => { const [x, y] = toPx(p[1], p[2]); if (k) g.lineTo(x, y); else g.moveTo(x, y); });
    g.stroke();
  }
  // neighbour links
  const live = s.agents.filter((a) => !a.left);
  const byId = new Map(live.map((a) => [a.id, a]));
  g.strokeStyle = "rgba(79,209,122,0.25)"; g.lineWidth = 1;
  for (const a of live) for (const j of a.neighbors) if (j > a.id && byId.has(j)) {
    const b = byId.get(j);
    const [x0, y0] = toPx(a.pos_enu_m[0], a.pos_enu_m[1]), [x1, y1] = toPx(b.pos_enu_m[0], b.pos_enu_m[1]);
    g.beginPath(); g.moveTo(x0, y0); g.lineTo(x1, y1); g.stroke();
  }
  // vehicles' own telemetry (autopilot positions)
  for (const v of s.vehicles) {
    if (!v.pos_enu_m) continue;
    const [x, y] = toPx(v.pos_enu_m[0], v.pos_enu_m[1]);
    const vc = v.lost ? "#ff4d4d" : "#6fb7ff";
    g.strokeStyle = v.age_s > 2 ? "#555" : vc; g.lineWidth = v.lost ? 2 : 1;
    g.strokeRect(x - 6, y - 6, 12, 12);
    g.fillStyle = vc; g.fillText("v" + v.sysid + " " + (v.mode || "") + (v.lost ? " LOST" : ""), x + 8, y + 14);
  }
  // agents
  for (const a of s.agents) {
    const [x, y] = toPx(a.pos_enu_m[0], a.pos_enu_m[1]);
    const col = a.left ? "#4a525c" : a.stale ? "#ffc857" : (COLORS[a.lifecycle] || "#ccc");
    g.fillStyle = col; g.strokeStyle = flock.selected.has(a.id) ? "#fff" : "#000"; g.lineWidth = flock.selected.has(a.id) ? 2 : 1;
    g.beginPath();
    if (a.heading_deg !== null && !a.left) {
      const h = a.heading_deg * Math.PI / 180, sx = Math.sin(h), sy = -Math.cos(h);
      g.moveTo(x + 9 * sx, y + 9 * sy); g.lineTo(x - 6 * sx + 5 * sy, y - 6 * sy - 5 * sx); g.lineTo(x - 6 * sx - 5 * sy, y - 6 * sy + 5 * sx);
      g.closePath();
    } else g.arc(x, y, 5, 0, 2 * Math.PI);
    g.fill(); g.stroke();
    g.fillStyle = a.left ? "#5d6671" : "#e6edf3"; g.font = "11px sans-serif";
    g.fillText(a.id + (a.left ? " (left)" : a.speed_m_s > 0.05 ? "  " + a.speed_m_s.toFixed(1) + " m/s" : ""), x + 9, y - 7);
  }
  drawSteering(g, s);
  drawTimeline();
  // scale bar
  const bar = niceStep(100 / view.scale), px = bar * view.scale;
  g.strokeStyle = "#d8dee6"; g.lineWidth = 2; g.beginPath(); g.moveTo(14, H - 22); g.lineTo(14 + px, H - 22); g.stroke();
  g.fillStyle = "#d8dee6"; g.fillText(bar + " m", 14, H - 28);
  g.fillText("N \u2191  (ENU)", W - 70, 16);
  drawPlots();
}

// ------------------------------------------------------------------------- plots
function plot(id, t, y, opts) {
  const cv = $(id);
  const dpr = window.devicePixelRatio || 1;
  const r = cv.getBoundingClientRect();
  const w = r.width, h = r.height;
  if (cv.width !== Math.round(w * dpr)) { cv.width = Math.round(w * dpr); cv.height = Math.round(h * dpr); }
  const g = cv.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.fillStyle = "#0c1014"; g.fillRect(0, 0, w, h);
  const vals = y.filter((v) => v !== null && isFinite(v));
  let lo = opts.lo ?? Math.min(...vals, opts.line ?? Infinity), hi = opts.hi ?? Math.max(...vals, opts.line ?? -Infinity);
  if (!vals.length) { lo = 0; hi = 1; }
  if (hi - lo < 1e-6) { hi += 0.5; lo -= 0.5; }
  const tEnd = t.length ? t[t.length - 1] : 0;
  const X = (tt) => w - 4 - (tEnd - tt) / SERIES_S * (w - 8), Y = (v) => h - 12 - (v - lo) / (hi - lo) * (h - 22);
  g.fillStyle = "#6b7785"; g.font = "10px sans-serif";
  g.fillText(+hi.toFixed(2), 2, 10); g.fillText(+lo.toFixed(2), 2, h - 2); g.fillText("-" + SERIES_S + " s", w / 2 - 14, h - 2);
  if (opts.line !== undefined) { g.strokeStyle = "#a33"; g.setLineDash([4, 3]); g.beginPath(); g.moveTo(0, Y(opts.line)); g.lineTo(w, Y(opts.line)); g.stroke(); g.setLineDash([]); }
  g.strokeStyle = opts.color; g.lineWidth = 1.5; g.beginPath();
  let pen = false;
  for (let k = 0; k < t.length; k++) {
    if (y[k] === null || !isFinite(y[k])) { pen = false; continue; }
    const x = X(t[k]), yy = Y(y[k]);
    if (pen) g.lineTo(x, yy); else g.moveTo(x, yy);
    pen = true;
  }
  g.stroke();
  const last = vals.length ? y[y.length - 1] : null;
  g.fillStyle = opts.color; g.font = "12px sans-serif";
  g.fillText(last === null ? "-" : Number(last).toFixed(2), w - 40, 12);
}

function drawPlots() {
  const s = flock.series, fr = flock.state && flock.state.frame;
  plot("plot-gamma", s.t, s.gamma, { color: "#4fd17a", lo: -1, hi: 1 });
  plot("plot-sep", s.t, s.sep, { color: "#6fb7ff", lo: 0, line: fr ? fr.guard_distance_m : undefined });
  plot("plot-disp", s.t, s.disp, { color: "#ffc857", lo: 0 });
  plot("plot-nb", s.t, s.nb, { color: "#c8a2ff", lo: 0 });
}

window.addEventListener("resize", scheduleDraw);
setupControls();
setupTimeline();
setupReplay();
connect();
