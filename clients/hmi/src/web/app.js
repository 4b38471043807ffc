// exo-hmi's page: the live view from the WebSocket, the STOP, the login and the profiles.
"use strict";

const WINDOW_S = 10;             // the plot's span
const samples = [];              // {t, q, qr} of the last WINDOW_S seconds
const $ = (id) => document.getElementById(id);
const fmt = (v, d) => (v === null || v === undefined ? "—" : Number(v).toFixed(d));

async function api(method, path, body) {
  const opts = { method, headers: {}, credentials: "same-origin" };
  if (body !== undefined) {
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  const r = await fetch(path, opts);
  let j = {};
  try { j = await r.json(); } catch (e) { j = { error: "exo-hmi sent no JSON" }; }
  return { ok: r.ok, status: r.status, body: j };
}

// ---- live stream --------------------------------------------------------------------------
let ws = null;
function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  ws = new WebSocket(`${proto}//${location.host}/ws`);
  ws.onopen = () => { $("link").textContent = "live"; $("link").className = "good"; };
  ws.onclose = () => {
    $("link").textContent = "not connected"; $("link").className = "bad";
    setTimeout(connect, 1000);
  };
  ws.onmessage = (m) => {
    let v;
    try { v = JSON.parse(m.data); } catch (e) { return; }
    if (v.type === "state") onState(v);
    else if (v.type === "event") onEvent(v.line);
    else if (v.type === "error") $("ws-error").textContent = v.message;
    else if (v.type === "stop_reply") onStopReply(v);
  };
}

function onState(s) {
  $("mode").textContent = s.mode;
  $("supervisor").textContent = s.supervisor;
  $("knee-angle-deg").textContent = fmt(s.knee_angle_deg, 1);
  $("reference-angle-deg").textContent = fmt(s.reference_angle_deg, 1);
  $("interaction-torque-nm").textContent = fmt(s.interaction_torque_nm, 2);
  const f = $("faults");
  f.replaceChildren();
  if (s.faults.length === 0) {
    const li = document.createElement("li"); li.className = "none"; li.textContent = "none"; f.append(li);
  }
  for (const x of s.faults) {
    const li = document.createElement("li");
    const b = document.createElement("b"); b.textContent = x.name;
    li.append(b, ` — ${x.meaning}. ${x.advice}`);
    f.append(li);
  }
  if (s.exercise) {
    $("exercise-progress").textContent = `${s.exercise.done}/${s.exercise.total}`;
    $("exercise-state").textContent = `${s.exercise.state}, ${s.exercise.phase}`;
  }
  if (stopPending && s.mode === "stopping") {
    $("stop-status").textContent = "exod is stopping";
  }
  samples.push({ t: s.t, q: s.knee_angle_deg, qr: s.reference_angle_deg });
  while (samples.length && samples[0].t < s.t - WINDOW_S) samples.shift();
}

function onEvent(line) {
  const li = document.createElement("li");
  li.textContent = line;
  const ev = $("events");
  ev.prepend(li);
  while (ev.children.length > 100) ev.lastChild.remove();
}

// ---- the plot: redrawn every animation frame ----------------------------------------------
let frames = 0;
function draw() {
  const c = $("plot"), g = c.getContext("2d");
  const w = c.width, h = c.height;
  g.clearRect(0, 0, w, h);
  let lo = -10, hi = 100;
  if (samples.length) {
    const vals = samples.flatMap((s) => [s.q, s.qr]).filter((v) => v !== null);
    if (vals.length) { lo = Math.min(...vals) - 5; hi = Math.max(...vals) + 5; }
  }
  const tEnd = samples.length ? samples[samples.length - 1].t : 0;
  const x = (t) => w - ((tEnd - t) / WINDOW_S) * w;
  const y = (v) => h - ((v - lo) / (hi - lo)) * h;
  g.strokeStyle = "#e3e3e3"; g.fillStyle = "#777"; g.font = "12px sans-serif";
  for (let k = Math.ceil(lo / 10) * 10; k <= hi; k += 10) {
    g.beginPath(); g.moveTo(0, y(k)); g.lineTo(w, y(k)); g.stroke(); g.fillText(`${k}°`, 4, y(k) - 2);
  }
  const line = (key, color, dash) => {
    g.strokeStyle = color; g.lineWidth = 2; g.setLineDash(dash); g.beginPath();
    let pen = false;
    for (const s of samples) {
      if (s[key] === null) { pen = false; continue; }
      if (pen) g.lineTo(x(s.t), y(s[key])); else g.moveTo(x(s.t), y(s[key]));
      pen = true;
    }
    g.stroke(); g.setLineDash([]);
  };
  line("qr", "#d9480f", [6, 4]);
  line("q", "#0a58ca", []);
  frames += 1;
  requestAnimationFrame(draw);
}
setInterval(() => { $("plot-fps").textContent = String(frames); frames = 0; }, 1000);

// ---- STOP: no login, always enabled --------------------------------------------------------
let stopPending = false;
function onStopReply(v) {
  $("stop-status").textContent = v.accepted ? "exod confirmed the stop" : `stop not confirmed: ${v.reply}`;
}
$("stop-button").addEventListener("click", async () => {
  stopPending = true;
  $("stop-status").textContent = "stop sent…";
  try {
    const r = await api("POST", "/api/stop", {});
    onStopReply(r.body);
  } catch (e) {
    // exo-hmi's HTTP side unreachable: try the WebSocket, if it is still open.
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ type: "stop" }));
    $("stop-status").textContent = `stop: ${e}`;
  }
});

// ---- login ---------------------------------------------------------------------------------
function showUser(me) {
  const logged = me.user !== null && me.user !== undefined;
  $("login-box").hidden = logged;
  $("user-box").hidden = !logged;
  $("profiles-box").hidden = !(logged && (me.role === "therapist" || me.role === "engineer"));
  if (logged) { $("user").textContent = me.user; $("role").textContent = me.role; loadProfiles(); }
}
$("login-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const f = new FormData(e.target);
  const r = await api("POST", "/api/login", { user: f.get("user"), password: f.get("password") });
  $("login-status").textContent = r.ok ? "" : r.body.error;
  if (r.ok) showUser(r.body);
});
$("logout").addEventListener("click", async () => {
  await api("POST", "/api/logout", {});
  showUser({ user: null, role: "viewer" });
});

// ---- profiles ------------------------------------------------------------------------------
let profiles = [];
async function loadProfiles() {
  const r = await api("GET", "/api/profiles");
  if (!r.ok) return;
  profiles = r.body;
  const sel = $("profile-list");
  sel.replaceChildren(new Option("new profile", ""));
  for (const p of profiles) sel.append(new Option(p.id, p.id));
  const rig = await api("GET", "/api/rig");
  if (rig.ok) {
    const g = rig.body;
    $("rig").textContent = `rig limits: ROM ${g.rom_deg[0]}…${g.rom_deg[1]}°, ` +
      `speed ≤ ${g.max_speed_deg_s}°/s, interaction torque ≤ ${g.max_interaction_torque_nm} N·m`;
  }
}
$("profile-list").addEventListener("change", (e) => {
  const p = profiles.find((x) => x.id === e.target.value);
  const f = $("profile-form");
  f.id.value = p ? p.id : ""; f.rom_min.value = p ? p.rom_deg[0] : ""; f.rom_max.value = p ? p.rom_deg[1] : "";
  f.max_speed_deg_s.value = p ? p.max_speed_deg_s : ""; f.max_interaction_torque_nm.value = p ? p.max_interaction_torque_nm : "";
  f.notes.value = p ? p.notes : "";
});
$("profile-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const f = new FormData(e.target);
  const p = {
    id: f.get("id"), rom_deg: [Number(f.get("rom_min")), Number(f.get("rom_max"))],
    max_speed_deg_s: Number(f.get("max_speed_deg_s")),
    max_interaction_torque_nm: Number(f.get("max_interaction_torque_nm")), notes: f.get("notes"),
  };
  const r = await api("POST", "/api/profiles", p);
  const st = $("profile-status");
  st.textContent = r.ok ? `saved ${r.body.saved}` : r.body.error;
  st.className = r.ok ? "msg ok" : "msg";
  if (r.ok) loadProfiles();
});

// ---- exercises -----------------------------------------------------------------------------
function showVerdict(r) {
  const st = $("exercise-status");
  st.textContent = r.body.reply || r.body.error || "";
  st.className = r.ok ? "msg ok" : "msg";
}
$("exercise-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const f = new FormData(e.target);
  const profile = $("profile-form").id.value;
  const r = await api("POST", "/api/exercise", {
    profile, from_deg: Number(f.get("from_deg")), to_deg: Number(f.get("to_deg")),
    repetitions: Number(f.get("repetitions")), period_s: Number(f.get("period_s")),
    hold_s: Number(f.get("hold_s")), shape: f.get("shape"),
  });
  showVerdict(r);
});
for (const b of document.querySelectorAll("button[data-kind]")) {
  b.addEventListener("click", async () => showVerdict(await api("POST", "/api/command", { kind: b.dataset.kind })));
}

api("GET", "/api/me").then((r) => showUser(r.body));
connect();
requestAnimationFrame(draw);
