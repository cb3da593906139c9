// The map page: plain SVG, no tiles and no library, so it works offline.
"use strict";
const NS = "http://www.w3.org/2000/svg";
const token = new URLSearchParams(location.hash.slice(1)).get("token");
const headers = token ? { Authorization: "Bearer " + token } : {};
const $ = (id) => document.getElementById(id);
let view = null;

async function api(path, body) {
  const init = body === undefined ? { headers } :
    { method: "POST", headers: { ...headers, "Content-Type": "application/json" }, body: JSON.stringify(body) };
  const r = await fetch(path, init);
  if (!r.ok) throw new Error(path + ": HTTP " + r.status);
  return r.json();
}

// Equirectangular projection fitted to the bounding box of `pts` ([[lon, lat], ...]).
function fit(pts) {
  let [x0, y0, x1, y1] = [Infinity, Infinity, -Infinity, -Infinity];
  for (const [x, y] of pts) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); }
  // Room around the trip for the predicted continuation.
  const [px, py] = [Math.max((x1 - x0) * 0.2, 0.002), Math.max((y1 - y0) * 0.2, 0.001)];
  [x0, x1, y0, y1] = [x0 - px, x1 + px, y0 - py, y1 + py];
  const k = Math.cos(((y0 + y1) / 2) * Math.PI / 180);
  const w = Math.max((x1 - x0) * k, 1e-9), h = Math.max(y1 - y0, 1e-9);
  const s = Math.min(960 / w, 660 / h);
  return ([x, y]) => [20 + (x - x0) * k * s + (960 - w * s) / 2, 20 + (y1 - y) * s + (660 - h * s) / 2];
}

function line(group, coords, cls, data) {
  const p = document.createElementNS(NS, "path");
  p.setAttribute("d", coords.map((c, i) => (i ? "L" : "M") + view(c).map((v) => v.toFixed(1)).join(",")).join(""));
  if (cls) p.setAttribute("class", cls);
  for (const [k, v] of Object.entries(data || {})) p.dataset[k] = v;
  $(group).appendChild(p);
}

function clear(...groups) { for (const g of groups) $(g).replaceChildren(); }

function drawForecast(fc) {
  clear("history", "prediction");
  for (const f of fc.features) {
    const pr = f.properties;
    if (pr.role === "history") line("history", f.geometry.coordinates, "", { segment: pr.segment });
    else line("prediction", f.geometry.coordinates, pr.rank ? "alt" : "top1", { segment: pr.segment, rank: pr.rank });
  }
  const top = [];
  for (const f of fc.features) if (f.properties.role === "prediction" && !top[f.properties.rank])
    top[f.properties.rank] = f.properties.probability;
  $("continuations").replaceChildren(...top.map((p, i) => {
    const li = document.createElement("li"); li.textContent = "p = " + p.toFixed(3) + (i ? "" : " (top-1)"); return li;
  }));
}

async function replay() {
  const svg = $("map"), seed = Number($("seed").value) || 0;
  svg.dataset.state = "loading";
  $("status").textContent = "simulating a trip…";
  const trip = await api("v1/sample-trip?seed=" + seed);
  const pts = trip.fixes.map((f) => [f.lon, f.lat]);
  const mid = pts[Math.floor(pts.length / 2)];
  const net = await api(`v1/network?lon=${mid[0]}&lat=${mid[1]}&radius_m=2500`);
  view = fit(pts);
  clear("network", "truth", "history", "prediction", "fixes");
  for (const f of net.features) line("network", f.geometry.coordinates);
  const bySeg = new Map(net.features.map((f) => [f.properties.segment, f.geometry.coordinates]));
  for (const s of trip.truth) if (bySeg.has(s)) line("truth", bySeg.get(s), "", { segment: s });
  const vid = "replay-" + seed + "-" + Date.now();
  svg.dataset.state = "replaying";
  for (let i = 0; i < trip.fixes.length; i++) {
    const f = trip.fixes[i];
    await api(`v1/vehicles/${vid}/fixes`, { fixes: [f] });
    const c = document.createElementNS(NS, "circle");
    const [x, y] = view([f.lon, f.lat]);
    c.setAttribute("cx", x.toFixed(1)); c.setAttribute("cy", y.toFixed(1)); c.setAttribute("r", "2.5");
    $("fixes").appendChild(c);
    if (i >= 1 && (i % 2 === 1 || i === trip.fixes.length - 1)) {
      drawForecast(await api(`v1/vehicles/${vid}/forecast?format=geojson`));
    }
    $("status").textContent = `fix ${i + 1} / ${trip.fixes.length}`;
    await new Promise((r) => setTimeout(r, 30));
  }
  svg.dataset.state = "done";
  $("status").textContent = `done: ${trip.fixes.length} fixes, ${$("prediction").children.length} predicted segments drawn`;
}

$("replay").addEventListener("click", () => replay().catch((e) => {
  $("map").dataset.state = "error"; $("status").textContent = String(e);
}));
