// The operator console page: one event stream in, commands out; no network assets.
"use strict";

const params = new URLSearchParams(location.search);
const token = params.get("token");
const $ = (id) => document.getElementById(id);
// State changes as the page showed them, for the latency check: {state, shownMs, changedS}.
window.layupShown = [];
let status = null;
let ended = false;

function withToken(path) {
  if (!token) return path;
  return path + (path.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token);
}

function say(text, kind) {
  const m = $("message");
  m.textContent = text;
  m.className = "message " + (kind || "");
}

async function send(name, args) {
  const headers = { "Content-Type": "application/json" };
  if (token) headers["Authorization"] = "Bearer " + token;
  try {
    const r = await fetch("api/command", {
      method: "POST", headers, body: JSON.stringify({ name, args: args || {} }),
    });
    const body = await r.json();
    if (r.ok) say(name + ": accepted" + (body.note ? " (" + body.note + ")" : ""), "ok");
    else say(name + " refused: " + body.error, "error");
  } catch (e) {
    say(name + ": the console did not answer (" + e + ")", "error");
  }
}

// -- plots on canvas ------------------------------------------------------------------------
class Plot {
  constructor(canvas, unit, color) {
    this.c = canvas; this.unit = unit; this.color = color;
    this.t = []; this.y = []; this.ref = null; this.dirty = true;
  }
  add(t, y) {
    if (t == null) return;
    if (this.t.length && t < this.t[this.t.length - 1]) { this.t = []; this.y = []; }
    this.t.push(t); this.y.push(y);
    if (this.t.length > 1200) { this.t.shift(); this.y.shift(); }
    this.dirty = true;
  }
  draw() {
    if (!this.dirty) return;
    this.dirty = false;
    const g = this.c.getContext("2d"), W = this.c.width, H = this.c.height, L = 42, B = 18;
    g.clearRect(0, 0, W, H);
    const vals = this.y.filter((v) => v != null);
    if (this.ref != null) vals.push(this.ref);
    if (!this.t.length || !vals.length) {
      g.fillStyle = "#888"; g.fillText("no samples yet", L + 8, H / 2); return;
    }
    let lo = Math.min(...vals), hi = Math.max(...vals);
    if (hi - lo < 1) { lo -= 0.5; hi += 0.5; }
    const pad = 0.08 * (hi - lo); lo -= pad; hi += pad;
    const t0 = this.t[0], t1 = Math.max(this.t[this.t.length - 1], t0 + 1);
    const X = (t) => L + (W - L - 6) * (t - t0) / (t1 - t0);
    const Y = (v) => H - B - (H - B - 6) * (v - lo) / (hi - lo);
    g.strokeStyle = "#ccc"; g.fillStyle = "#555"; g.font = "11px sans-serif";
    for (let k = 0; k <= 4; k++) {
      const v = lo + (hi - lo) * k / 4, y = Y(v);
      g.beginPath(); g.moveTo(L, y); g.lineTo(W - 6, y); g.stroke();
      g.fillText(v.toFixed(1), 2, y + 4);
    }
    g.fillText("t = " + t0.toFixed(0) + " .. " + t1.toFixed(0) + " s", L, H - 4);
    if (this.ref != null) {
      g.strokeStyle = "#999"; g.setLineDash([4, 4]);
      g.beginPath(); g.moveTo(L, Y(this.ref)); g.lineTo(W - 6, Y(this.ref)); g.stroke();
      g.setLineDash([]);
    }
    g.strokeStyle = this.color; g.lineWidth = 1.6; g.beginPath();
    let pen = false;
    for (let i = 0; i < this.t.length; i++) {
      const v = this.y[i];
      if (v == null) { pen = false; continue; }
      if (pen) g.lineTo(X(this.t[i]), Y(v)); else g.moveTo(X(this.t[i]), Y(v));
      pen = true;
    }
    g.stroke(); g.lineWidth = 1;
  }
}
const forcePlot = new Plot($("force-plot"), "N", "#1d4ed8");
const tempPlot = new Plot($("temp-plot"), "C", "#b45309");
function frame() { forcePlot.draw(); tempPlot.draw(); requestAnimationFrame(frame); }
requestAnimationFrame(frame);

// -- rendering a status ---------------------------------------------------------------------
function render(s) {
  const prev = status;
  status = s;
  const st = $("state");
  if (!prev || prev.state !== s.state) {
    st.textContent = s.state || "starting";
    st.className = "state " + (s.state || "").toLowerCase();
    window.layupShown.push({ state: s.state, shownMs: performance.timeOrigin + performance.now(),
                             changedS: s.state_wall_s });
  }
  $("stage").textContent = s.stage ? "stage " + s.stage + " / " + s.stages : "stage - / " + s.stages;
  $("step").textContent = (s.step || "-") + (s.step_kind ? " (" + s.step_kind + ")" : "") +
    " · " + s.steps_done + " / " + s.steps_total + " steps done";
  $("clock").textContent = "cell time " + s.t_s.toFixed(1) + " s" +
    (s.attended ? " · attended" : " · unattended: a wait state ends the run");
  const allowed = new Set((s.allowed || []).map((c) => c.toLowerCase()));
  document.querySelectorAll("#packml button").forEach((b) => {
    b.disabled = ended || !s.running || !allowed.has(b.dataset.cmd);
  });
  $("estop").disabled = ended || !s.running;
  renderDevices(s.devices || []);
  const h = s.heater || {};
  $("heater-now").textContent = h.temperature_c == null ? "-" :
    h.temperature_c.toFixed(1) + " °C (set-point " + h.setpoint_c + " °C, " + (h.enabled ? "on" : "off") + ")";
  $("heater").disabled = ended || !s.running;
  forcePlot.ref = s.commanded_force_n;
  forcePlot.add(s.t_s, s.roller_force_n);
  tempPlot.ref = h.setpoint_c;
  tempPlot.add(s.t_s, h.temperature_c);
  renderIntervention(s.intervention);
  if (s.depth_url && (!prev || prev.depth_url !== s.depth_url)) $("depth").src = withToken(s.depth_url);
  if (s.layout_url && !$("layout").getAttribute("src")) $("layout").src = withToken(s.layout_url);
  const r = s.registration;
  if (r && r.estimated) {
    const e = r.estimated;
    $("registration").textContent = "mold measured at dx " + e.x_mm.toFixed(2) + " mm, dy " +
      e.y_mm.toFixed(2) + " mm, yaw " + e.yaw_deg.toFixed(2) + " deg; " +
      (r.replanned ? "re-planned" : "plan stands") + " (" + (r.time_s || 0).toFixed(1) + " s)";
  }
}

function renderDevices(devices) {
  const body = $("devices").querySelector("tbody");
  body.replaceChildren(...devices.map((d) => {
    const tr = document.createElement("tr");
    const extra = d.fault ? d.fault : d.kind === "robot" ? (d.moving ? "moving" : "at rest")
      : d.kind === "gripper" ? (d.grip || "") : "";
    for (const [text, cls] of [[d.name, ""], [d.role, ""], [d.state, d.state], [extra, ""]]) {
      const td = document.createElement("td");
      td.textContent = text; if (cls) td.className = cls; tr.appendChild(td);
    }
    return tr;
  }));
}

let shownIv = null;
function renderIntervention(iv) {
  const box = $("intervention");
  box.hidden = !iv;
  if (!iv) { shownIv = null; return; }
  if (shownIv === iv.id) return;
  shownIv = iv.id;
  $("iv-id").textContent = iv.id;
  $("iv-kind").textContent = iv.kind + (iv.step ? " in " + iv.step : "");
  $("iv-message").textContent = iv.message;
  const img = $("iv-evidence");
  if (iv.evidence_url) {
    img.src = withToken(iv.evidence_url); img.hidden = false;
    $("iv-evidence-cap").textContent = "evidence";
  } else {
    img.hidden = true; img.removeAttribute("src");
    $("iv-evidence-cap").textContent = "no picture for this kind; see the depth camera";
  }
  // Preselect the robot the intervention names, if it is one whose grasp can be shifted.
  const robots = Array.from($("shift-robot").options, (o) => o.value);
  if (robots.includes(iv.role)) $("shift-robot").value = iv.role;
}

function addEvent(ev) {
  if (ev.what === "state") return;  // the state badge shows those
  const li = document.createElement("li");
  const t = new Date(ev.wall_s * 1000).toLocaleTimeString();
  const what = ev.kind === "done" ? "done " + ev.step : (ev.what || ev.kind);
  const detail = ev.reason || ev.message || (ev.intervention && ev.intervention.message) || "";
  li.textContent = t + "  " + what + (detail ? ": " + detail : "");
  const list = $("events");
  list.prepend(li);
  while (list.children.length > 60) list.lastChild.remove();
}

// -- controls -------------------------------------------------------------------------------
document.querySelectorAll("#packml button").forEach((b) => {
  b.addEventListener("click", () => send(b.dataset.cmd));
});
$("estop").addEventListener("click", () => send("estop"));
$("acknowledge").addEventListener("click", () => send("acknowledge"));
$("shift").addEventListener("click", () => {
  const mm = (id) => Number($(id).value || 0) / 1000;
  send("shift", { robot: $("shift-robot").value, dx_m: mm("shift-dx"), dy_m: mm("shift-dy"),
                  dz_m: mm("shift-dz") });
});
$("heater").addEventListener("click", () => {
  const v = $("heater-set").value;
  if (v === "") { say("heater: type a set-point first", "error"); return; }
  send("heater", { setpoint_c: Number(v) });
});

// -- the stream -----------------------------------------------------------------------------
const es = new EventSource(withToken("api/events"));
es.addEventListener("open", () => { $("link").textContent = "live"; $("link").className = "link on"; });
es.addEventListener("error", () => {
  if (!ended) { $("link").textContent = "reconnecting"; $("link").className = "link"; }
});
es.addEventListener("history", (e) => {
  const h = JSON.parse(e.data);
  for (let i = 0; i < h.t_s.length; i++) {
    forcePlot.add(h.t_s[i], h.roller_force_n[i]); tempPlot.add(h.t_s[i], h.temperature_c[i]);
  }
});
es.addEventListener("status", (e) => render(JSON.parse(e.data)));
es.addEventListener("event", (e) => addEvent(JSON.parse(e.data)));
es.addEventListener("end", (e) => {
  ended = true; es.close();
  $("link").textContent = "run ended"; $("link").className = "link";
  if (status) render(status);
  say("the run ended in " + JSON.parse(e.data).state + "; this console no longer commands it", "");
});
