// Site Vision dashboard: draws the site plan, tables and CO2 chart from the host's JSON API.
// Live updates arrive over Server-Sent Events (/api/events, one snapshot every 500 ms);
// if the stream breaks the page polls /api/snapshot instead. No external assets.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
let site = null;

function el(tag, attrs, parent) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}
function fmt(x, d) { return (x === null || x === undefined || Number.isNaN(x)) ? "–" : Number(x).toFixed(d); }
function ago(us, nowUs) { if (!us) return "never"; const s = (nowUs - us) / 1e6; return s < 1 ? "now" : fmt(s, 0) + " s ago"; }

async function loadSite() {
  const r = await fetch("/api/site");
  site = await r.json();
  document.getElementById("site-name").textContent = "— " + (site.name || site.id);
}

// Site frame (x east, y north) → SVG coordinates (y down), with a 5 % margin.
function planTransform(snap) {
  const [x0, y0] = snap.bounds_min_m, [x1, y1] = snap.bounds_max_m;
  const w = x1 - x0, h = y1 - y0, m = 0.05 * Math.max(w, h);
  const plan = document.getElementById("plan");
  plan.setAttribute("viewBox", `${x0 - m} ${-(y1 + m)} ${w + 2 * m} ${h + 2 * m}`);
  return (p) => [p[0], -p[1]];
}

function drawPlan(snap) {
  const plan = document.getElementById("plan");
  while (plan.firstChild) plan.removeChild(plan.firstChild);
  const T = planTransform(snap);
  const [x0, y0] = snap.bounds_min_m, [x1, y1] = snap.bounds_max_m;
  const span = Math.max(x1 - x0, y1 - y0), r = span / 120;
  el("rect", { x: x0, y: -y1, width: x1 - x0, height: y1 - y0, fill: "#dfe7d6", stroke: "#9aa58c", "stroke-width": r / 3 }, plan);
  for (const z of site.zones || []) {
    const pts = z.polygon_m.map(p => T(p).join(",")).join(" ");
    el("polygon", { points: pts, class: "zone", fill: z.kind === "danger" ? "rgba(220,38,38,.15)" : "rgba(37,99,235,.10)", stroke: z.kind === "danger" ? "#dc2626" : "#2563eb", "stroke-width": r / 4 }, plan);
    const c = T(z.polygon_m[0]);
    const t = el("text", { x: c[0] + r, y: c[1] + 2.5 * r, "font-size": 2.2 * r, fill: "#7f1d1d" }, plan); t.textContent = z.name;
  }
  for (const cam of snap.cameras) {
    if (!cam.position_m || cam.camera !== "rgb") continue;
    const [cx, cy] = T(cam.position_m);
    const yaw = (cam.heading_deg || 0) * Math.PI / 180, half = cam.hfov_deg * Math.PI / 360, R = cam.range_m;
    // heading: 0 = north, clockwise positive (compass); plan y is flipped.
    const a = (ang) => [cx + R * Math.sin(ang), cy - R * Math.cos(ang)];
    const p1 = a(yaw - half), p2 = a(yaw + half);
    el("path", { d: `M${cx},${cy} L${p1[0]},${p1[1]} L${p2[0]},${p2[1]} Z`, class: "fov", fill: cam.state === "running" ? "rgba(17,24,39,.06)" : "rgba(180,35,24,.10)", stroke: "#9ca3af", "stroke-width": r / 5 }, plan);
    el("rect", { x: cx - r, y: cy - r, width: 2 * r, height: 2 * r, class: "camera " + cam.state, "data-device": cam.device, fill: cam.state === "running" ? "#111827" : "#b42318" }, plan);
  }
  for (const t of snap.tracks) {
    const [x, y] = T(t.position_m);
    const machine = t.class !== "worker";
    el("circle", { cx: x, cy: y, r: machine ? 1.6 * r : r, class: "track " + t.class + (t.lost ? " lost" : ""), "data-track-id": t.id, fill: machine ? "#d97706" : "#2563eb", "fill-opacity": t.lost ? 0.35 : 1 }, plan);
    const lbl = el("text", { x: x + 1.5 * r, y: y - 1.2 * r, "font-size": 2 * r, fill: "#111827" }, plan); lbl.textContent = t.id;
  }
  for (const a of snap.heat_sources) {
    if (!a.over_temperature) continue;
    const [x, y] = T(a.position_m);
    el("circle", { cx: x, cy: y, r: 2.2 * r, class: "heat-alert", fill: "none", stroke: "#dc2626", "stroke-width": r / 2 }, plan);
  }
}

function fillTable(id, rows, cells, rowClass) {
  const tb = document.querySelector(`#${id} tbody`);
  tb.innerHTML = "";
  for (const row of rows) {
    const tr = document.createElement("tr");
    if (rowClass) tr.className = rowClass(row);
    for (const c of cells(row)) { const td = document.createElement("td"); td.textContent = c; tr.appendChild(td); }
    tb.appendChild(tr);
  }
}

function drawCo2(co2) {
  document.getElementById("co2-total").textContent = fmt(co2.total.total_t, 4);
  document.getElementById("co2-baseline").textContent = fmt(co2.baseline_t, 1);
  const keys = ["materials_t", "transport_t", "labour_t", "machinery_t", "energy_t"];
  fillTable("co2-breakdown", keys, k => [k.replace("_t", ""), fmt(co2.total[k], 4) + " t"]);
  const svg = document.getElementById("co2-chart");
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  const n = co2.periods.length, W = 400, H = 200, L = 40, B = 20;
  const cum = co2.cumulative_t;
  const maxY = Math.max(co2.baseline_t || 0, ...cum, ...co2.periods.map(p => p.total_t), 1e-9) * 1.1;
  const y = v => H - B - (H - B - 10) * v / maxY;
  el("line", { x1: L, y1: H - B, x2: W - 5, y2: H - B, stroke: "#6b7280" }, svg);
  el("line", { x1: L, y1: 10, x2: L, y2: H - B, stroke: "#6b7280" }, svg);
  const bw = n ? (W - L - 10) / n : 0;
  co2.periods.forEach((p, i) => el("rect", { x: L + i * bw + 1, y: y(p.total_t), width: Math.max(bw - 2, 1), height: H - B - y(p.total_t), fill: "#93c5fd", class: "period" }, svg));
  if (n) el("polyline", { points: cum.map((v, i) => `${L + (i + 0.5) * bw},${y(v)}`).join(" "), fill: "none", stroke: "#1d4ed8", "stroke-width": 2, class: "cumulative" }, svg);
  if (co2.baseline_t) {
    el("line", { x1: L, y1: y(co2.baseline_t), x2: W - 5, y2: y(co2.baseline_t), stroke: "#dc2626", "stroke-dasharray": "4 3", class: "baseline" }, svg);
    const t = el("text", { x: W - 90, y: y(co2.baseline_t) - 4, "font-size": 10, fill: "#dc2626" }, svg); t.textContent = "design baseline";
  }
  const t0 = el("text", { x: 2, y: 14, "font-size": 10 }, svg); t0.textContent = fmt(maxY, 2);
  const t1 = el("text", { x: 2, y: H - B, "font-size": 10 }, svg); t1.textContent = "0";
}

function render(snap) {
  const now = snap.now_us;
  drawPlan(snap);
  fillTable("cameras", snap.cameras, c => [c.name || c.device, c.camera, c.state === "running" ? "ok" : "dead (" + c.state + ")", c.link_state + " " + c.transport, fmt(c.fps, 1), c.dropped, ago(c.last_seen_us, now)],
    c => c.state === "running" ? "" : "dead");
  fillTable("delivery", snap.delivery, d => [d.name || d.device, d.buffered, d.acked_seq === null ? "–" : d.acked_seq, d.awaiting_gap, d.lost_store_full, d.lost_disk_full, d.corrupt_records, d.storage_errors],
    d => (d.lost_store_full + d.lost_disk_full + d.corrupt_records + d.storage_errors) > 0 ? "dead" : "");
  document.getElementById("track-count").textContent = `(${snap.tracks.length})`;
  fillTable("tracks", snap.tracks, t => [t.id, t.class, fmt(t.position_m[0], 2), fmt(t.position_m[1], 2), fmt(t.position_m[2], 2), fmt(Math.hypot(t.velocity_m_per_s[0], t.velocity_m_per_s[1]), 2), t.operating ? ((t.operating.moving ? "moving " : "") + (t.operating.engine_hot ? "engine hot" : "") || "idle") : ""]);
  const ul = document.getElementById("alerts"); ul.innerHTML = "";
  for (const a of snap.alerts.slice(-50).reverse()) {
    const li = document.createElement("li");
    li.textContent = `${new Date(a.time_us / 1000).toISOString().substring(11, 19)} ${a.kind}: ${a.message}`;
    ul.appendChild(li);
  }
  fillTable("inventory", snap.inventory, o => [o.id, o.class, fmt(o.position_m[0], 2), fmt(o.position_m[1], 2), fmt(o.position_m[2], 2), fmt(o.height_m, 2), o.fixes_kept + "/" + o.fixes_total]);
  if (snap.co2) drawCo2(snap.co2); else document.getElementById("co2-total").textContent = "unavailable: " + snap.co2_error;
  const st = document.getElementById("status");
  st.textContent = "live · " + new Date(now / 1000).toISOString().substring(11, 19) + " UTC";
  st.className = "live";
  document.body.dataset.updates = String(Number(document.body.dataset.updates || 0) + 1);
}

async function poll() {
  try { render(await (await fetch("/api/snapshot")).json()); } catch (e) { document.getElementById("status").className = "stale"; }
  setTimeout(poll, 500);
}

(async function main() {
  await loadSite();
  if (window.EventSource) {
    const es = new EventSource("/api/events");
    es.addEventListener("snapshot", ev => render(JSON.parse(ev.data)));
    es.onerror = () => { es.close(); document.getElementById("status").textContent = "stream lost, polling"; poll(); };
  } else { poll(); }
})();
