// althold mission control: polls the web process for the loop's points and the graph's state,
// plots them (uPlot), and sends the control requests the CLI sends, with the token from this
// page's URL fragment (never stored, never a cookie).
"use strict";

const token = new URLSearchParams(location.hash.slice(1)).get("token");
const $ = (id) => document.getElementById(id);

// What the tests read: the points received per drone, and the k range they span.
window.althold = { received: 0, firstK: null, lastK: null, drone: null, lastMessage: "" };

let info = null;
let drone = null;
let after = null;       // the last point's n we have
let eventsAfter = null; // the last event's n we have
let pts = [[], [], [], [], [], [], []]; // t, y, y_r, band low, band high, u, du
let events = [];        // {t_s, text}
let plots = null;

function windowSeconds() { return Number($("window").value); }

function eventMarkers(u) {
  const ctx = u.ctx;
  const [t0, t1] = [u.scales.x.min, u.scales.x.max];
  ctx.save();
  ctx.strokeStyle = "#8e24aa";
  ctx.setLineDash([4, 4]);
  for (const e of events) {
    if (e.t_s < t0 || e.t_s > t1) continue;
    const x = Math.round(u.valToPos(e.t_s, "x", true));
    ctx.beginPath();
    ctx.moveTo(x, u.bbox.top);
    ctx.lineTo(x, u.bbox.top + u.bbox.height);
    ctx.stroke();
  }
  ctx.restore();
}

function makePlots() {
  const width = Math.max(400, $("plots").clientWidth - 20);
  const common = { width, height: 280, scales: { x: { time: false } }, hooks: { draw: [eventMarkers] } };
  const y = new uPlot({
    ...common,
    title: "altitude y, reference y_r and the ±0.2 m band (m)",
    series: [
      { label: "t (s)" },
      { label: "y", stroke: "#1565c0", width: 1.5 },
      { label: "y_r", stroke: "#2e7d32", width: 1.5 },
      { label: "band", stroke: "#bbb", dash: [5, 5] },
      { label: "band", stroke: "#bbb", dash: [5, 5] },
    ],
  }, [pts[0], pts[1], pts[2], pts[3], pts[4]], $("plot-y"));
  const u = new uPlot({
    ...common,
    height: 220,
    title: "thrust u and its increment Δu",
    series: [
      { label: "t (s)" },
      { label: "u", stroke: "#ef6c00", width: 1.5 },
      { label: "Δu", stroke: "#6d4c41", width: 1 },
    ],
  }, [pts[0], pts[5], pts[6]], $("plot-u"));
  return { y, u };
}

function redraw() {
  if (!plots) return;
  plots.y.setData([pts[0], pts[1], pts[2], pts[3], pts[4]]);
  plots.u.setData([pts[0], pts[5], pts[6]]);
}

function resetDrone(id) {
  drone = id;
  after = null;
  eventsAfter = null;
  pts = [[], [], [], [], [], [], []];
  events = [];
  $("events").replaceChildren();
  Object.assign(window.althold, { received: 0, firstK: null, lastK: null, drone: id });
  redraw();
}

async function getJSON(url) {
  const r = await fetch(url, { cache: "no-store" });
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return r.json();
}

async function pollSamples() {
  const q = new URLSearchParams({ drone });
  if (after !== null) q.set("after", after);
  if (eventsAfter !== null) q.set("events_after", eventsAfter);
  const d = await getJSON(`/api/samples?${q}`);
  const band = info.band_m;
  for (const [n, k, t, y, yr, u, du] of d.samples) {
    pts[0].push(t); pts[1].push(y); pts[2].push(yr);
    pts[3].push(yr - band); pts[4].push(yr + band);
    pts[5].push(u); pts[6].push(du);
    after = n;
    const a = window.althold;
    a.received += 1;
    if (a.firstK === null) a.firstK = k;
    a.lastK = k;
  }
  for (const e of d.events) {
    events.push(e);
    eventsAfter = e.n;
    const li = document.createElement("li");
    li.textContent = `t = ${e.t_s.toFixed(1)} s${e.k ? `, k = ${e.k}` : ""}: ${e.text}`;
    $("events").prepend(li);
  }
  // Keep the chosen window.
  const last = pts[0].length ? pts[0][pts[0].length - 1] : 0;
  let cut = 0;
  while (cut < pts[0].length && pts[0][cut] < last - windowSeconds()) cut++;
  if (cut > 0) pts = pts.map((s) => s.slice(cut));
  if (d.samples.length || d.events.length) redraw();
}

function cell(tr, text) {
  const td = document.createElement("td");
  td.textContent = text;
  tr.appendChild(td);
}

function fmt(v, digits) {
  return v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(digits);
}

async function pollState() {
  const s = await getJSON(`/api/state?drone=${drone}`);
  if (!s.ready) {
    $("controller").textContent = `waiting for the graph… ${s.why || ""}`;
    return;
  }
  const d = s.drone || {};
  $("controller").textContent = d.controller
    ? `${d.controller} — GMVSS Ny = ${d.ny}, λ = ${d.lambda}; P kp = ${d.kp}; reference ${d.reference_m} m; ` +
      `k = ${d.last_k ?? "–"}; ${d.out_of_band} samples out of band; loop round trip p99 ${d.loop_p99_us ? (d.loop_p99_us / 1000).toFixed(1) + " ms" : "–"}` +
      (d.adaptive ? `\nself-tuning: ${d.adaptive}` : "")
    : (s.running ? "the controller does not answer" : "the graph has stopped");
  $("failsafe").textContent = `failsafe: ${d.failsafe || "–"}`;
  for (const b of $("switches").querySelectorAll("button")) {
    b.classList.toggle("active", b.dataset.controller === d.controller);
  }
  $("adapt").hidden = !d.adaptive;
  const rows = $("link").querySelector("tbody");
  rows.replaceChildren();
  if (d.link) {
    for (const dir of ["uplink", "downlink"]) {
      const l = d.link[dir];
      const tr = document.createElement("tr");
      cell(tr, dir); cell(tr, l.spec || "(perfect)"); cell(tr, l.sent); cell(tr, l.delivered);
      cell(tr, l.dropped_by_model + l.dropped_by_limit);
      cell(tr, fmt(l.delay_p50_ms, 1)); cell(tr, fmt(l.delay_p99_ms, 1));
      tr.dataset.direction = dir;
      rows.appendChild(tr);
    }
  }
  const procs = $("processes").querySelector("tbody");
  procs.replaceChildren();
  for (const p of s.processes || []) {
    const tr = document.createElement("tr");
    cell(tr, p.node ? `${p.role} ${p.node}` : (p.drone_id !== undefined && p.role !== "recorder" && p.role !== "launcher" && p.role !== "web" && p.role !== "viewer" ? `${p.role} ${p.drone_id}` : p.role));
    cell(tr, p.pid); cell(tr, p.state); cell(tr, fmt(p.cpu_percent, 1)); cell(tr, fmt(p.rss_mib, 1));
    cell(tr, fmt(p.rate_per_s, 1)); cell(tr, p.restarts);
    procs.appendChild(tr);
  }
}

function say(ok, message) {
  const m = $("message");
  m.textContent = (ok ? "ok: " : "refused: ") + message;
  m.className = ok ? "ok" : "refused";
  window.althold.lastMessage = m.textContent;
}

async function command(path, body) {
  try {
    const r = await fetch(`${path}?drone=${drone}`, {
      method: "POST",
      headers: { "Content-Type": "application/json", "X-Althold-Token": token || "" },
      body: JSON.stringify(body),
    });
    const a = await r.json();
    say(a.ok, a.message);
  } catch (e) {
    say(false, String(e));
  }
  pollState().catch(() => {});
}

function wireControls() {
  for (const name of info.controllers) {
    const b = document.createElement("button");
    b.textContent = name.toUpperCase().startsWith("EXT:") ? name : name.toUpperCase();
    b.dataset.controller = name;
    b.id = `switch-${name.replace(":", "-")}`;
    b.addEventListener("click", () => command("/api/switch", { controller: name }));
    $("switches").appendChild(b);
  }
  $("tune").addEventListener("submit", (e) => {
    e.preventDefault();
    command("/api/tune", { ny: Number($("ny").value), lambda: Number($("lambda").value) });
  });
  $("ref").addEventListener("submit", (e) => {
    e.preventDefault();
    command("/api/ref", { y_r_m: Number($("y_r").value) });
  });
  $("link-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const body = { op: "set" };
    if ($("uplink").value.trim()) body.uplink = $("uplink").value.trim();
    if ($("downlink").value.trim()) body.downlink = $("downlink").value.trim();
    command("/api/link", body);
  });
  for (const b of $("link-form").querySelectorAll("button[data-link]")) {
    b.addEventListener("click", () => command("/api/link", { op: b.dataset.link }));
  }
  for (const b of $("adapt").querySelectorAll("button")) {
    b.addEventListener("click", () => command("/api/adapt", { adapt: b.dataset.adapt }));
  }
  for (const b of $("drone-ops").querySelectorAll("button")) {
    b.addEventListener("click", () => command("/api/drone", { op: b.dataset.op }));
  }
  $("drone-ops").hidden = !info.has_gateway;
}

async function main() {
  info = await getJSON("/api/info");
  $("graph").textContent = `graph "${info.graph}"`;
  const canCommand = info.control && token;
  $("mode").textContent = info.control ? (token ? "control" : "read-only: no token in the address") : "read-only";
  if (!canCommand) document.body.classList.add("readonly");
  for (const id of info.drones) {
    const o = document.createElement("option");
    o.value = id;
    o.textContent = id;
    $("drone").appendChild(o);
  }
  $("drone").addEventListener("change", () => resetDrone(Number($("drone").value)));
  $("window").addEventListener("change", redraw);
  resetDrone(info.drones[0]);
  wireControls();
  plots = makePlots();
  const loop = (f, ms) => {
    const tick = () => f().catch((e) => { $("message").textContent = String(e); }).finally(() => setTimeout(tick, ms));
    tick();
  };
  loop(pollSamples, 250);
  loop(pollState, 500);
}

main().catch((e) => { $("message").textContent = String(e); });
