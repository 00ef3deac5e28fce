// needled clinician panel: plain JS, no build step, no network beyond the daemon itself.
"use strict";

const API = "/api/v1";
const ACTIONS = {
  calibrate: () => post("/calibration"),
  approve: () => plan ? post(`/plans/${plan.plan_id}/approve`) : say("no plan to approve", true),
  cancel_plan: () => plan ? post(`/plans/${plan.plan_id}/cancel`) : say("no plan", true),
  insert: () => post("/insertion/start"),
  insertion_complete: () => post("/insertion/complete"),
  retract: () => post("/insertion/retract"),
  retraction_done: () => post("/insertion/retracted"),
  release_needle: () => post("/insertion/release"),
  electrodes_removed: () => post("/electrodes/removed"),
  reset: () => post("/reset"),
};

// Each state's tone (its colour) and what to do next, in words.
const NEXT = {
  UNCALIBRATED: ["idle", "Calibrate the robot (it moves) before planning."],
  CALIBRATING: ["moving", "Calibrating: the robot moves. STOP halts it."],
  READY: ["ok", "Plan a target (here or from the planning software)."],
  IDENTIFYING: ["moving", "Identification sweep: the robot moves. STOP halts it."],
  PLANNED: ["ok", "Check the plan, then Approve & move."],
  POSITIONING: ["moving", "Moving to the plan. STOP halts it."],
  POSITIONED: ["ok", "At the plan: Start insertion, then insert the needle by hand."],
  INSERTING: ["needle", "Insert to the depth shown, then Insertion complete."],
  INSERTED: ["needle", "Needle at depth. Retract when the treatment is done."],
  RETRACTED: ["needle", "Withdraw the needle, then confirm Needle out. The robot stays still."],
  FAULT: ["bad", "FAULT: the robot has stopped. Read the reason; a clinician resets."],
  ESTOP: ["bad", "STOPPED: the robot holds still. A clinician resets when it is safe."],
};

let token = sessionStorage.getItem("needled-token") || "";
let plan = null;          // the plan on screen: approval always names this exact plan
let allowed = [];
let events = null;

const $ = (sel) => document.querySelector(sel);

function say(text, error = false) {
  const m = $("#message");
  m.textContent = text;
  m.className = error ? "error" : "";
}

async function call(method, path, body) {
  const headers = { Authorization: `Bearer ${token}` };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const r = await fetch(API + path, {
    method, headers, body: body === undefined ? undefined : JSON.stringify(body),
  });
  let data = null;
  try { data = await r.json(); } catch (_) { /* empty body */ }
  if (r.status === 401) { showLogin(true); }
  if (!r.ok) {
    const detail = data && data.detail;
    const text = Array.isArray(detail)
      ? detail.map((e) => `${e.loc.join(".")}: ${e.msg}`).join("; ")
      : (detail || r.statusText);
    throw new Error(`${r.status}: ${text}`);
  }
  return data;
}

async function post(path, body) {
  try {
    const data = await call("POST", path, body);
    say(`${path.split("/").pop()}: ok`);
    await refresh();
    return data;
  } catch (e) {
    say(e.message, true);
    return null;
  }
}

function showLogin(show) {
  $("#login").hidden = !show;
}

function render(proc, status) {
  renderProcedure(proc);
  $("#mode").textContent = status.mode;
  $("#conn").textContent = "online";
  $("#conn").className = "pill on";
}

// Everything that follows from the procedure view, in one go (STOP's answer is one too).
function renderProcedure(proc) {
  $("#state").textContent = proc.state;
  $("#state").dataset.state = proc.state;
  const [tone, next] = NEXT[proc.state] || ["idle", ""];
  $("#state-area").dataset.tone = tone;
  $("#next").textContent = next;
  const latched = $("#latched");
  latched.hidden = !proc.latched_reason || !["FAULT", "ESTOP"].includes(proc.state);
  latched.textContent = proc.latched_reason ? `Reason: ${proc.latched_reason}` : "";
  const recovery = $("#recovery");
  recovery.hidden = !proc.recovery;
  recovery.textContent = proc.recovery || "";
  allowed = proc.allowed_actions;
  for (const b of document.querySelectorAll("[data-action]")) {
    b.disabled = !allowed.includes(b.dataset.action);
  }
  $("#role").textContent = proc.role;
  const inside = proc.electrodes_in_patient || [];
  $("#electrodes").hidden = inside.length === 0;
  $("#electrodes").textContent = `${inside.length} electrode(s) in the patient: `
    + `${inside.join(", ")}. Every move keeps clear of them; calibration waits until they are out.`;
  showProgress(proc.progress);
  const guiding = ["POSITIONED", "INSERTING", "INSERTED"].includes(proc.state);
  $("#guidance").hidden = !guiding;
  if (guiding) showGuidance();
  pushing = proc.state === "INSERTING";
}

// While the hand pushes, the measured depth is read four times a second, not only with the
// panel's once-a-second refresh: at 5 mm/s a second is 5 mm.
let pushing = false;
setInterval(() => { if (pushing) showGuidance(); }, 250);

// The daemon says each stage and each move's exact duration (the MCU steps at a constant
// rate); the panel counts the move down between its messages.
let progress = null;
function showProgress(p) {
  progress = p || null;
  $("#progress").hidden = !progress;
  tickProgress();
}

function tickProgress() {
  if (!progress) return;
  $("#progress-stage").textContent = progress.stage;
  const bar = $("#progress-bar");
  if (progress.move_s > 0) {
    const done = Date.now() / 1000 - progress.move_started_unix_s;
    const left = Math.max(0, progress.move_s - done);
    $("#progress-left").textContent = left > 0 ? `— move: ${left.toFixed(0)} s left` : "— move ending";
    bar.hidden = false;
    bar.value = Math.min(1, done / progress.move_s);
  } else {
    $("#progress-left").textContent = "";
    bar.hidden = true;
  }
}
setInterval(tickProgress, 250);

async function showGuidance() {
  try {
    const view = await call("GET", "/insertion");
    const g = view.guidance;
    showResult(view.state === "INSERTED" ? view.result : null);
    if (!g.active) return;
    $("#push").textContent = `${g.push_from_top_guide_mm.toFixed(1)} mm`;
    $("#depth").textContent = `${g.insertion_depth_mm.toFixed(1)} mm`;
    // Live from the hub marker; without a figure, the reason (no marker, or not seen).
    $("#measured-depth").textContent = g.measured_depth_mm === null ? g.depth_measure
      : `${g.measured_depth_mm.toFixed(1)} mm (± ${(2 * g.measured_depth_sigma_mm).toFixed(1)}`
        + ` mm), ${g.depth_to_go_mm.toFixed(1)} mm to go`;
    $("#tip-error").textContent =
      g.predicted_tip_error_mm === null ? "not measured" : `${g.predicted_tip_error_mm.toFixed(2)} mm`;
    // What the camera cannot see is in the bound, never only in the small print.
    $("#tip-bound").textContent = `within ${g.tip_error_bound_95_mm.toFixed(1)} mm `
      + `(95 %: ${g.bound_includes.join(", ")})`;
  } catch (_) { /* shown again on the next refresh */ }
}

// The insertion as confirmed and journaled: what the clinician leaves the patient with.
function showResult(r) {
  $("#result").hidden = !r;
  if (!r) return;
  const at = new Date(r.time_unix_s * 1000).toLocaleTimeString();
  const seen = r.camera_predicted_tip_error_mm ?? r.predicted_tip_error_mm;
  $("#result-text").textContent = `Inserted at ${at} (plan ${r.plan_id}): the tip within `
    + `${r.tip_error_bound_95_mm.toFixed(1)} mm of the target (95 %), `
    + `${seen.toFixed(2)} mm predicted from the camera`;
  // Only a simulator knows where the tip truly is; the label says so.
  $("#result-truth").textContent = r.sim_true_error_mm === undefined ? ""
    : `Simulator truth: ${r.sim_true_error_mm.toFixed(2)} mm from the target`;
}

function startCamera() {
  const img = $("#camera");
  if (img.dataset.live) return;
  img.dataset.live = "1";
  img.src = `${API}/camera/stream.mjpeg?token=${encodeURIComponent(token)}`;
  img.onerror = () => { delete img.dataset.live; };
}

function renderPlan(p) {
  plan = p && p.reachable ? p : null;
  const el = $("#plan");
  if (!p) { el.textContent = ""; return; }
  if (!p.reachable) {
    el.innerHTML = "";
    const div = document.createElement("div");
    div.className = "unreachable";
    div.textContent = `Unreachable: ${p.reason}`;
    el.append(div);
    return;
  }
  el.innerHTML = `<div id="plan-summary"></div><div id="plan-views"></div>
    <details><summary>Joints</summary><table>
    <tr><th>plan</th><td>${p.plan_id}</td></tr>
    ${Object.entries(p.joints).map(([k, v]) => `<tr><th>${k}</th><td>${v}</td></tr>`).join("")}
    <tr><th>predicted tip error</th><td>${p.predicted_tip_error_mm.toFixed(3)} mm</td></tr>
    </table></details>`;
  call("GET", `/plans/${p.plan_id}/picture`).then(drawPlan).catch((e) => say(e.message, true));
}

const SVG = "http://www.w3.org/2000/svg";

function svgEl(name, attrs, parent) {
  const e = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (parent) parent.append(e);
  return e;
}

// One view: points are [u, v] in mm (v up); the view fits them with a margin.
function view(title, id, points, draw) {
  const us = points.map((q) => q[0]), vs = points.map((q) => q[1]);
  const pad = 8;
  const [u0, u1, v0, v1] = [Math.min(...us) - pad, Math.max(...us) + pad,
    Math.min(...vs) - pad, Math.max(...vs) + pad];
  const svg = svgEl("svg", { id, viewBox: `${u0} ${-v1} ${u1 - u0} ${v1 - v0}`,
    role: "img", "aria-label": title });
  svgEl("title", {}, svg).textContent = title;
  draw(svg, (q) => [q[0], -q[1]]);
  return svg;
}

function line(svg, a, b, cls) {
  return svgEl("line", { x1: a[0], y1: a[1], x2: b[0], y2: b[1], class: cls }, svg);
}

function drawPlan(pic) {
  const box = $("#plan-views");
  if (!box || !plan || pic.plan_id !== plan.plan_id) return;  // a newer plan is on screen
  const time = pic.move_time_estimate_s === null ? "unknown"
    : `about ${Math.ceil(pic.move_time_estimate_s)} s`;
  $("#plan-summary").innerHTML = `<span id="plan-tilt">${pic.tilt_from_vertical_deg.toFixed(1)}°</span>
    from vertical · <span id="plan-depth">${pic.depth_mm.toFixed(1)} mm</span> deep ·
    move <span id="plan-time">${time}</span>`;
  // Top view (x, y): the reachable tips at this depth, the needle's shadow, entry, target.
  const xy = (q) => [q[0], q[1]];
  const hull = pic.workspace_at_depth_mm;
  const inside = pic.electrodes_in_patient || [];
  const top = view("Top view: workspace at this depth, needle, entry, target, electrodes in",
    "plan-top", [...hull, xy(pic.top_guide_mm), xy(pic.tip_mm), ...inside.map((e) => xy(e.tip_mm))],
    (svg, f) => {
      if (hull.length) {
        svgEl("polygon", { points: hull.map((q) => f(q).join(",")).join(" "), class: "ws" }, svg);
      }
      for (const e of inside) {  // already in the patient: the robot keeps clear of them
        const t = f(xy(e.tip_mm)), u = f(xy(e.up_mm));
        line(svg, t, u, "electrode");
        svgEl("circle", { cx: t[0], cy: t[1], r: 1.5, class: "electrode" }, svg);
      }
      line(svg, f(xy(pic.top_guide_mm)), f(xy(pic.tip_mm)), "needle");
      const e = f(xy(pic.skin_mm)), t = f(xy(pic.target_mm));
      svgEl("circle", { cx: e[0], cy: e[1], r: 1.5, class: "entry" }, svg);
      svgEl("circle", { cx: t[0], cy: t[1], r: 2, class: "target" }, svg);
    });
  // Side view, in the needle's own vertical plane: along its lean (mm) against height.
  const d = [pic.tip_mm[0] - pic.top_guide_mm[0], pic.tip_mm[1] - pic.top_guide_mm[1]];
  const n = Math.hypot(d[0], d[1]) || 1;
  const side = (q) => [((q[0] - pic.top_guide_mm[0]) * d[0] + (q[1] - pic.top_guide_mm[1]) * d[1]) / n,
    q[2]];
  const pts = [pic.top_guide_mm, pic.bottom_guide_mm, pic.tip_mm, pic.target_mm].map(side);
  const sideView = view("Side view: skin, guides, needle and target", "plan-side", pts,
    (svg, f) => {
      const us = pts.map((q) => q[0]);
      line(svg, f([Math.min(...us) - 20, 0]), f([Math.max(...us) + 20, 0]), "skin");
      line(svg, f(side(pic.top_guide_mm)), f(side(pic.tip_mm)), "needle");
      for (const g of [pic.top_guide_mm, pic.bottom_guide_mm]) {
        const q = f(side(g));
        svgEl("rect", { x: q[0] - 3, y: q[1] - 1, width: 6, height: 2, class: "guide" }, svg);
      }
      const t = f(side(pic.target_mm));
      svgEl("circle", { cx: t[0], cy: t[1], r: 2, class: "target" }, svg);
    });
  box.replaceChildren(top, sideView);
}

async function refresh() {
  if (!token) { showLogin(true); return; }
  try {
    const [proc, status] = await Promise.all([call("GET", "/procedure"), call("GET", "/status")]);
    render(proc, status);
    if (!events) openEvents();
    if (status.components.vision && status.components.vision.ok) startCamera();
  } catch (e) {
    $("#conn").textContent = "offline";
    $("#conn").className = "pill off";
  }
}

function openEvents() {
  events = new EventSource(`${API}/events?topic=procedure&token=${encodeURIComponent(token)}`);
  events.onmessage = () => {};
  events.addEventListener("procedure.state", (ev) => {
    const e = JSON.parse(ev.data).payload;
    const li = document.createElement("li");
    li.textContent = `${new Date(e.time_unix_s * 1000).toLocaleTimeString()} `
      + `${e.previous} → ${e.state} (${e.trigger}: ${e.cause})`;
    $("#log").prepend(li);
    refresh();
  });
  events.addEventListener("procedure.progress", (ev) => {
    showProgress(JSON.parse(ev.data).payload);
  });
  // The daemon sends what was missed on reconnection (EventSource sends Last-Event-ID by
  // itself); when it cannot (a restart, or away too long) it says resync: read it all anew.
  events.addEventListener("resync", () => refresh());
  events.onopen = () => refresh();
  events.onerror = () => {
    if (events.readyState === EventSource.CLOSED) { events = null; }  // refused (token): refresh reopens
    $("#conn").textContent = "reconnecting";
    $("#conn").className = "pill off";
  };
}

function num(form, name) {
  const v = form.elements[name].value;
  return v === "" ? null : Number(v);
}

$("#stop").addEventListener("click", async () => {
  // STOP first, questions later: no confirmation dialog, no sign-in needed (the daemon
  // latches ESTOP before it looks at the token; it only journals the role).
  try {
    const headers = { "Content-Type": "application/json" };
    if (token) headers.Authorization = `Bearer ${token}`;
    const r = await fetch(API + "/stop", {
      method: "POST", headers,
      body: JSON.stringify({ reason: "STOP pressed on the clinician panel" }),
    });
    // The answer is the latched procedure view: shown whole, signed in or not.
    renderProcedure(await r.json());
    say("stop: ok");
  } catch (e) {
    say(`STOP may not have arrived: ${e.message}`, true);
  }
  if (token) await refresh();
});

for (const b of document.querySelectorAll("#actions [data-action]")) {
  b.addEventListener("click", () => ACTIONS[b.dataset.action]());
}

$("#target-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const f = ev.target;
  const body = { frame: "robot", target_mm: [num(f, "tx"), num(f, "ty"), num(f, "tz")] };
  const entry = [num(f, "ex"), num(f, "ey"), num(f, "ez")];
  if (entry.some((v) => v !== null)) body.entry_mm = entry;
  renderPlan(await post("/targets", body));
});

$("#login-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  token = $("#token").value.trim();
  sessionStorage.setItem("needled-token", token);
  showLogin(false);
  await refresh();
});

refresh();
setInterval(refresh, 1000);
