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
  reset: () => post("/reset"),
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
  const guiding = ["POSITIONED", "INSERTING", "INSERTED"].includes(proc.state);
  $("#guidance").hidden = !guiding;
  if (guiding) showGuidance();
}

async function showGuidance() {
  try {
    const g = (await call("GET", "/insertion")).guidance;
    if (!g.active) return;
    $("#push").textContent = `${g.push_from_top_guide_mm.toFixed(1)} mm`;
    $("#depth").textContent = `${g.insertion_depth_mm.toFixed(1)} mm`;
    $("#tip-error").textContent =
      g.predicted_tip_error_mm === null ? "not measured" : `${g.predicted_tip_error_mm.toFixed(2)} mm`;
  } catch (_) { /* shown again on the next refresh */ }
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
  const rows = Object.entries(p.joints).map(([k, v]) => `<tr><th>${k}</th><td>${v}</td></tr>`);
  el.innerHTML = `<table><tr><th>plan</th><td>${p.plan_id}</td></tr>${rows.join("")}
    <tr><th>insertion depth</th><td>${p.insertion_depth_mm.toFixed(1)} mm</td></tr>
    <tr><th>predicted tip error</th><td>${p.predicted_tip_error_mm.toFixed(3)} mm</td></tr>
    </table>`;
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
  events.onerror = () => { events.close(); events = null; };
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
