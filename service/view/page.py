"""The view's one page: a canvas of the tubes and a table of the pools, fed by /events."""

import json
from typing import Any

LIMIT = 400
"""Obstacles a stream or snapshot sends at most (the rest are counted in ``hidden``)."""


def render(snapshot: dict[str, Any]) -> bytes:
    """The page with ``snapshot`` in it, so it draws before its first event arrives."""
    data = json.dumps(snapshot, separators=(",", ":")).replace("</", "<\\/")
    return PAGE.replace("/*SNAPSHOT*/null", data).replace("/*LIMIT*/400", str(LIMIT)).encode()


PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>tubecast view</title>
<style>
  body { margin: 0; font: 13px system-ui, sans-serif; display: flex; height: 100vh; }
  main { flex: 1; min-width: 0; position: relative; }
  #map { position: absolute; inset: 0; width: 100%; height: 100%; background: #fbfbf8;
    cursor: grab; }
  aside { width: 320px; flex: none; overflow: auto; padding: 8px 12px;
    border-left: 1px solid #ddd; }
  h1 { font-size: 15px; margin: 4px 0 8px; }
  table { border-collapse: collapse; width: 100%; margin-bottom: 10px; }
  td, th { padding: 2px 4px; text-align: right; border-bottom: 1px solid #eee; }
  td:first-child, th:first-child { text-align: left; }
  .off { color: #a33; } .on { color: #286; }
  button { margin-right: 4px; }
  #obstacles tr { cursor: pointer; } #obstacles tr.followed { background: #eef; }
</style>
</head>
<body>
<main><canvas id="map"></canvas></main>
<aside>
  <h1>tubecast view</h1>
  <div><button id="pause">pause</button><button id="fit">fit all</button>
    <span id="summary">waiting for the replicas…</span></div>
  <p>Tubes: μ ± 2σ boxes over the next <span id="horizon">?</span> s, darker nearer now.
    Checked candidates: green safe, grey colliding, red where they collide.
    Drag to pan, wheel to zoom, click a row to follow an obstacle.</p>
  <h2>Recent checks</h2>
  <table id="checks"><thead><tr><th>candidate</th><th>verdict</th><th>min d</th></tr></thead>
    <tbody></tbody></table>
  <h2>Calibration pools</h2>
  <table id="pools"><thead><tr><th>pool</th><th>state</th><th>samples</th>
    <th>cov x @1 s</th><th>cov y @1 s</th></tr></thead><tbody></tbody></table>
  <h2>Obstacles</h2>
  <table id="obstacles"><thead><tr><th>id</th><th>pool</th><th>as of</th></tr></thead>
    <tbody></tbody></table>
</aside>
<script>
const canvas = document.getElementById("map"), ctx = canvas.getContext("2d");
let state = {obstacles: [], pools: [], replicas: 0}, paused = false, follow = null;
let events = null, reopen = null;
let view = {x: 0, y: 0, scale: 4}, fitted = false;
const LIMIT = /*LIMIT*/400;
const colours = {}, HUES = [210, 25, 130, 280, 0, 180, 55, 320];
function colour(pool) {  // a distinct hue per pool, in the order pools appear
  if (!(pool in colours)) colours[pool] = HUES[Object.keys(colours).length % HUES.length];
  return colours[pool];
}
function resize() { canvas.width = canvas.clientWidth; canvas.height = canvas.clientHeight; }
function toScreen(x, y) {
  return [canvas.width / 2 + (x - view.x) * view.scale,
          canvas.height / 2 - (y - view.y) * view.scale];
}
function fitAll() {
  const pts = state.obstacles.flatMap(o => o.samples.map(s => [s[1], s[2]]));
  if (!pts.length) return;
  const xs = pts.map(p => p[0]), ys = pts.map(p => p[1]);
  const w = Math.max(...xs) - Math.min(...xs) + 40, h = Math.max(...ys) - Math.min(...ys) + 40;
  view.x = (Math.max(...xs) + Math.min(...xs)) / 2;
  view.y = (Math.max(...ys) + Math.min(...ys)) / 2;
  view.scale = Math.min(canvas.width / w, canvas.height / h);
  fitted = true;
}
function draw() {
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (follow) {
    const o = state.obstacles.find(o => o.id === follow);
    if (o) { view.x = o.samples[0][1]; view.y = o.samples[0][2]; }
  }
  for (const o of state.obstacles) {
    const hue = colour(o.category || "default"), n = o.samples.length;
    o.samples.forEach((s, i) => {
      const [x0, y0] = toScreen(s[1] - 2 * s[3], s[2] + 2 * s[4]);
      const [x1, y1] = toScreen(s[1] + 2 * s[3], s[2] - 2 * s[4]);
      const fade = 1 - i / n;
      ctx.fillStyle = `hsla(${hue}, 60%, 45%, ${0.12 * fade})`;
      ctx.fillRect(x0, y0, x1 - x0, y1 - y0);
      ctx.strokeStyle = `hsla(${hue}, 60%, 35%, ${0.15 + 0.6 * fade})`;
      ctx.strokeRect(x0, y0, x1 - x0, y1 - y0);
    });
    ctx.strokeStyle = `hsl(${hue}, 60%, 30%)`;
    ctx.beginPath();
    o.samples.forEach((s, i) => {
      const [x, y] = toScreen(s[1], s[2]);
      i ? ctx.lineTo(x, y) : ctx.moveTo(x, y);
    });
    ctx.stroke();
    const [x, y] = toScreen(o.samples[0][1], o.samples[0][2]);
    ctx.fillStyle = "#222";
    ctx.fillText(o.id, x + 4, y - 4);
  }
  (state.checks || []).forEach((check, k, all) => {
    const alpha = 0.25 + 0.75 * (k + 1) / all.length;  // the newest boldest
    for (const c of check.candidates) {
      const inside = t => c.intervals.some(([a, b]) => t >= a && t <= b);
      for (let i = 1; i < c.points.length; i++) {
        const [t0, x0, y0] = c.points[i - 1], [t1, x1, y1] = c.points[i];
        const hit = inside(t0) || inside(t1);
        const rgb = hit ? "200, 30, 30" : c.safe ? "20, 140, 60" : "90, 90, 90";
        ctx.strokeStyle = `rgba(${rgb}, ${alpha})`;
        ctx.lineWidth = hit ? 4 : 2;
        ctx.beginPath();
        ctx.moveTo(...toScreen(x0, y0)); ctx.lineTo(...toScreen(x1, y1));
        ctx.stroke();
      }
      ctx.lineWidth = 1;
    }
  });
}
function tables() {
  const hidden = state.hidden ? ` (+${state.hidden} off screen or past ${LIMIT})` : "";
  document.getElementById("summary").textContent =
    `${state.obstacles.length} obstacles${hidden}, ${state.replicas} replica(s)`;
  document.getElementById("horizon").textContent = state.horizon;
  const cov = (p, axis) => {
    const c = p.coverage && p.coverage["1"];
    return c ? (100 * c[axis]).toFixed(1) + " %" : "–";
  };
  document.querySelector("#pools tbody").innerHTML = state.pools.map(p =>
    `<tr><td>${p.pool}</td><td class="${p.calibrated ? "on" : "off"}">` +
    `${p.calibrated ? "calibrated" : "cold"}</td><td>${p.samples}</td>` +
    `<td>${cov(p, 0)}</td><td>${cov(p, 1)}</td></tr>`).join("");
  const verdicts = (state.checks || []).slice().reverse().flatMap(check => check.candidates);
  document.querySelector("#checks tbody").innerHTML = verdicts.slice(0, 20).map(c =>
    `<tr data-check="${c.safe ? "safe" : "collides"}"><td>${c.trajectory}</td>` +
    `<td class="${c.safe ? "on" : "off"}">` +
    `${c.safe ? "safe" : "collides at " + c.first_collision.toFixed(2) + " s"}</td>` +
    `<td>${c.min_distance.toFixed(2)}</td></tr>`).join("");
  const rows = state.obstacles.slice(0, 500).map(o =>
    `<tr data-id="${o.id}" class="${o.id === follow ? "followed" : ""}"><td>${o.id}</td>` +
    `<td>${o.category || "default"}</td><td>${o.as_of.toFixed(2)}</td></tr>`);
  document.querySelector("#obstacles tbody").innerHTML = rows.join("");
}
document.querySelector("#obstacles").addEventListener("click", e => {
  const row = e.target.closest("tr[data-id]");
  if (row) { follow = follow === row.dataset.id ? null : row.dataset.id; tables(); draw(); }
});
document.getElementById("pause").onclick = e => {
  paused = !paused; e.target.textContent = paused ? "resume" : "pause";
};
document.getElementById("fit").onclick = () => {
  follow = null; fitted = false; listen(); fitAll(); draw();
};
let drag = null;
canvas.onmousedown = e => { drag = [e.clientX, e.clientY]; };
window.onmouseup = () => { drag = null; };
canvas.onmousemove = e => {
  if (!drag) return;
  view.x -= (e.clientX - drag[0]) / view.scale; view.y += (e.clientY - drag[1]) / view.scale;
  drag = [e.clientX, e.clientY]; follow = null; draw(); moved();
};
canvas.onwheel = e => {
  e.preventDefault(); view.scale *= e.deltaY < 0 ? 1.2 : 1 / 1.2; draw(); moved();
};
window.onresize = () => { resize(); draw(); };
resize();
function show(snapshot) {
  state = snapshot;
  if (!fitted) { fitAll(); moved(); }
  tables(); draw();
  document.body.dataset.version = state.version;
  document.body.dataset.obstacles = state.obstacles.length;
  document.body.dataset.checks = (state.checks || []).length;
}
const initial = /*SNAPSHOT*/null;  // the snapshot when the page was served: drawn at once
if (initial && initial.version > 0) show(initial);
function bbox() {  // what is on screen, in metres, with a margin
  const w = canvas.width / view.scale, h = canvas.height / view.scale;
  return [view.x - w, view.y - h, view.x + w, view.y + h].map(v => v.toFixed(1)).join(",");
}
function listen() {  // the stream sends what this screen shows (a pan or zoom re-asks)
  if (events) events.close();
  events = new EventSource(fitted ? `events?bbox=${bbox()}` : "events");
  events.onmessage = e => { if (!paused) show(JSON.parse(e.data)); };
}
function moved() { clearTimeout(reopen); reopen = setTimeout(listen, 300); }
listen();
</script>
</body>
</html>
"""
