// companion web monitor: a canvas slippy map of the server's own tiles, each vehicle's track,
// its accepted scene-matching fixes and its current position with the 1-sigma circle.
// Data: GET /api/fleet?since=VERSION once a second (only news after the first call).
"use strict";

const TILE = 256;
const POLL_MS = 1000;
const MAX_TRACK = 5000;   // as many points as the server keeps per vehicle
const MAX_FIXES = 2000;
const STALE_S = 3;
const COLOURS = ["#4fc3f7", "#ffb74d", "#ba68c8", "#81c784", "#f06292", "#fff176", "#90a4ae"];
const EARTH_CIRCUMFERENCE_M = 40075016.686;

const canvas = document.getElementById("map");
const ctx = canvas.getContext("2d");
const fleet = {};          // vehicle id -> {summary, track: [[lat, lon]], fixes: [[lat, lon]], colour}
const tileCache = new Map();
let mapInfo = null;
let version = 0;
let view = { z: 2, x: TILE * 2, y: TILE * 2 };  // centre in world pixels at integer zoom z
let userMoved = false;
let followId = null;
let redrawQueued = false;

// Web Mercator (EPSG:3857) world pixels at zoom z, as XYZ tiles use.
function worldX(lon, z) { return (lon + 180) / 360 * TILE * 2 ** z; }
function worldY(lat, z) {
  const s = Math.sin(lat * Math.PI / 180);
  return (0.5 - Math.log((1 + s) / (1 - s)) / (4 * Math.PI)) * TILE * 2 ** z;
}
function metresPerPixel(lat, z) {
  return EARTH_CIRCUMFERENCE_M * Math.cos(lat * Math.PI / 180) / (TILE * 2 ** z);
}
function latOf(y, z) {
  const n = Math.PI - 2 * Math.PI * y / (TILE * 2 ** z);
  return 180 / Math.PI * Math.atan(Math.sinh(n));
}
function zoomLimits() {
  return mapInfo && mapInfo.bounds ? [mapInfo.min_zoom, mapInfo.max_zoom] : [1, 19];
}

function resize() {
  const ratio = window.devicePixelRatio || 1;
  canvas.width = Math.max(1, Math.round(canvas.clientWidth * ratio));
  canvas.height = Math.max(1, Math.round(canvas.clientHeight * ratio));
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  requestDraw();
}

function fitBounds(west, south, east, north) {
  const [zmin, zmax] = zoomLimits();
  const w = canvas.clientWidth, h = canvas.clientHeight;
  let z = zmax;
  while (z > zmin && (worldX(east, z) - worldX(west, z) > w * 0.9 ||
                      worldY(south, z) - worldY(north, z) > h * 0.9)) z--;
  view = { z, x: (worldX(west, z) + worldX(east, z)) / 2,
           y: (worldY(north, z) + worldY(south, z)) / 2 };
  requestDraw();
}

function fitTracks() {
  let w = 180, s = 90, e = -180, n = -90, any = false;
  for (const v of Object.values(fleet)) {
    for (const [lat, lon] of v.track.concat(v.fixes)) {
      any = true;
      w = Math.min(w, lon); e = Math.max(e, lon); s = Math.min(s, lat); n = Math.max(n, lat);
    }
  }
  if (any) fitBounds(w - 1e-4, s - 1e-4, e + 1e-4, n + 1e-4);
  return any;
}

function setZoom(z, px, py) {
  const [zmin, zmax] = zoomLimits();
  z = Math.max(zmin, Math.min(zmax, z));
  if (z === view.z) return;
  const f = 2 ** (z - view.z);
  const ox = px - canvas.clientWidth / 2, oy = py - canvas.clientHeight / 2;
  view = { z, x: (view.x + ox) * f - ox, y: (view.y + oy) * f - oy };
  requestDraw();
}

function tileImage(z, x, y) {
  const key = `${z}/${x}/${y}`;
  let entry = tileCache.get(key);
  if (!entry) {
    const img = new Image();
    entry = { img, ok: false, failed: false };
    img.onload = () => { entry.ok = true; requestDraw(); };
    img.onerror = () => { entry.failed = true; };
    img.src = `/tiles/${key}.png`;
    tileCache.set(key, entry);
    if (tileCache.size > 600) tileCache.delete(tileCache.keys().next().value);
  }
  return entry;
}

function drawTiles(left, top, w, h) {
  if (!mapInfo || !mapInfo.bounds) return 0;
  const z = view.z;
  const [west, south, east, north] = mapInfo.bounds;
  const n = 2 ** z;
  const x0 = Math.max(Math.floor(left / TILE), Math.floor(worldX(west, z) / TILE));
  const x1 = Math.min(Math.floor((left + w) / TILE), Math.floor(worldX(east, z) / TILE), n - 1);
  const y0 = Math.max(Math.floor(top / TILE), Math.floor(worldY(north, z) / TILE));
  const y1 = Math.min(Math.floor((top + h) / TILE), Math.floor(worldY(south, z) / TILE), n - 1);
  let drawn = 0;
  for (let ty = Math.max(0, y0); ty <= y1; ty++) {
    for (let tx = Math.max(0, x0); tx <= x1; tx++) {
      const t = tileImage(z, tx, ty);
      if (t.ok) { ctx.drawImage(t.img, tx * TILE - left, ty * TILE - top); drawn++; }
    }
  }
  return drawn;
}

function drawVehicle(v, left, top) {
  const z = view.z;
  let points = 0;
  if (v.track.length) {
    ctx.strokeStyle = v.colour;
    ctx.lineWidth = 2;
    ctx.beginPath();
    for (const [lat, lon] of v.track) {
      const x = worldX(lon, z) - left, y = worldY(lat, z) - top;
      if (points === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
      points++;
    }
    ctx.stroke();
  }
  ctx.fillStyle = "#ffffff";
  ctx.strokeStyle = v.colour;
  ctx.lineWidth = 1;
  for (const [lat, lon] of v.fixes) {
    ctx.beginPath();
    ctx.arc(worldX(lon, z) - left, worldY(lat, z) - top, 2.5, 0, 2 * Math.PI);
    ctx.fill();
    ctx.stroke();
  }
  const s = v.summary.state;
  if (s) {
    const x = worldX(s.lon_deg, z) - left, y = worldY(s.lat_deg, z) - top;
    if (s.sigma_h_m !== null) {  // 1-sigma horizontal position uncertainty
      const r = s.sigma_h_m / metresPerPixel(s.lat_deg, z);
      ctx.fillStyle = v.colour + "33";
      ctx.beginPath();
      ctx.arc(x, y, Math.max(r, 1), 0, 2 * Math.PI);
      ctx.fill();
    }
    const yaw = s.euler_rad[2] ?? 0;  // heading: clockwise from north
    ctx.save();
    ctx.translate(x, y);
    ctx.rotate(yaw);
    ctx.fillStyle = v.summary.status === "online" ? v.colour : "#777777";
    ctx.strokeStyle = "#000000";
    ctx.beginPath();
    ctx.moveTo(0, -10); ctx.lineTo(6, 7); ctx.lineTo(0, 3); ctx.lineTo(-6, 7); ctx.closePath();
    ctx.fill();
    ctx.stroke();
    ctx.restore();
    ctx.fillStyle = "#ffffff";
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillText(v.id, x + 10, y - 8);
  }
  return [points, v.fixes.length];
}

function draw() {
  redrawQueued = false;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (followId && fleet[followId] && fleet[followId].summary.state) {
    const s = fleet[followId].summary.state;
    view.x = worldX(s.lon_deg, view.z);
    view.y = worldY(s.lat_deg, view.z);
  }
  const left = view.x - w / 2, top = view.y - h / 2;
  ctx.fillStyle = "#20262e";
  ctx.fillRect(0, 0, w, h);
  const tiles = drawTiles(left, top, w, h);
  let points = 0, fixes = 0;
  for (const v of Object.values(fleet)) {
    const [p, f] = drawVehicle(v, left, top);
    points += p; fixes += f;
  }
  document.getElementById("points-drawn").textContent = points;
  document.getElementById("fixes-drawn").textContent = fixes;
  document.getElementById("tiles-drawn").textContent = tiles;
  drawScale();
}

function requestDraw() {
  if (!redrawQueued) { redrawQueued = true; requestAnimationFrame(draw); }
}

function drawScale() {
  const lat = latOf(view.y, view.z);
  const mpp = metresPerPixel(lat, view.z);
  const target = mpp * 100;
  const step = 10 ** Math.floor(Math.log10(target));
  const nice = [1, 2, 5, 10].map((k) => k * step).filter((m) => m <= target).pop() || step;
  const el = document.getElementById("scale");
  el.style.width = `${nice / mpp}px`;
  el.textContent = nice >= 1000 ? `${nice / 1000} km` : `${nice} m`;
}

// ---- data ---------------------------------------------------------------------------------

function fmt(value, digits, unit = "") {
  return value === null || value === undefined ? "–" : `${value.toFixed(digits)}${unit}`;
}
function wordClass(word) {
  const w = String(word).toLowerCase();
  if (/(lost|fail|spoof|diverg|error|offline|dead|no-link)/.test(w)) return "bad";
  if (/^(ok|online|tracking|good|healthy|aiding)/.test(w)) return "ok";
  return "warn";
}
function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  for (const c of children) node.append(c);
  return node;
}

function merge(data) {
  for (const id of Object.keys(fleet)) {
    if (!(id in data.vehicles)) delete fleet[id];  // dropped by the server's bounded fleet
  }
  for (const [id, summary] of Object.entries(data.vehicles)) {
    let v = fleet[id];
    if (!v) {
      v = fleet[id] = { id, track: [], fixes: [], summary,
                        colour: COLOURS[Object.keys(fleet).length % COLOURS.length] };
    }
    v.summary = summary;
    v.track.push(...summary.track);
    v.fixes.push(...summary.fixes);
    if (v.track.length > MAX_TRACK) v.track.splice(0, v.track.length - MAX_TRACK);
    if (v.fixes.length > MAX_FIXES) v.fixes.splice(0, v.fixes.length - MAX_FIXES);
  }
  version = data.version;
}

function renderPanel() {
  const box = document.getElementById("vehicles");
  box.replaceChildren();
  const events = [];
  for (const v of Object.values(fleet)) {
    const s = v.summary.state;
    const stale = v.summary.age_s === null || v.summary.age_s > STALE_S;
    const speed = s && s.vel_ned_mps[0] !== null ? Math.hypot(s.vel_ned_mps[0], s.vel_ned_mps[1]) : null;
    const hdg = s && s.euler_rad[2] !== null ? ((s.euler_rad[2] * 180 / Math.PI) + 360) % 360 : null;
    const health = (v.summary.health && v.summary.health.components) || (s && s.health) || {};
    const healthNodes = Object.entries(health).map(([k, w]) =>
      el("span", { class: wordClass(w) }, `${k}=${w} `));
    const dl = el("dl", {},
      el("dt", {}, "age"), el("dd", { class: stale ? "warn" : "" }, fmt(v.summary.age_s, 1, " s")),
      el("dt", {}, "position"), el("dd", {}, s ? `${s.lat_deg.toFixed(6)}, ${s.lon_deg.toFixed(6)}` : "–"),
      el("dt", {}, "height"), el("dd", {}, s ? fmt(s.height_m, 1, " m") : "–"),
      el("dt", {}, "σ horiz."), el("dd", {}, s ? fmt(s.sigma_h_m, 1, " m") : "–"),
      el("dt", {}, "speed"), el("dd", {}, `${fmt(speed, 1, " m/s")}  hdg ${fmt(hdg, 0, "°")}`),
      el("dt", {}, "fixes"), el("dd", {}, `${v.summary.fix_rate_hz.toFixed(1)}/s, ` +
        `${Math.round(100 * v.summary.fix_ok_ratio)}% ok (${v.summary.fixes_ok} ok, ` +
        `${v.summary.fixes_rejected} rejected)`),
      el("dt", {}, "health"), el("dd", {}, ...healthNodes));
    const card = el("div", { class: "vehicle", "data-vehicle": v.id },
      el("span", { class: `badge ${wordClass(v.summary.status)}` }, v.summary.status),
      el("span", { class: "swatch", style: `background:${v.colour}` }),
      el("span", { class: "name" }, v.id), dl);
    card.addEventListener("click", () => {
      followId = v.id;
      document.getElementById("follow").checked = true;
      requestDraw();
    });
    box.append(card);
    events.push(...v.summary.events);
  }
  document.getElementById("vehicle-count").textContent = Object.keys(fleet).length;
  events.sort((a, b) => a.time_unix_s - b.time_unix_s);
  const list = document.getElementById("events");
  list.replaceChildren(...events.slice(-10).reverse().map((e) => el("li",
    { class: e.severity === "info" ? "" : (e.severity === "critical" ? "bad" : "warn") },
    `${new Date(e.time_unix_s * 1000).toISOString().slice(11, 19)} ${e.vehicle} ${e.kind}` +
    (e.message ? `: ${e.message}` : ""))));
}

async function poll() {
  const status = document.getElementById("connection");
  try {
    const response = await fetch(`/api/fleet?since=${version}`, { cache: "no-store" });
    if (!response.ok) throw new Error(`HTTP ${response.status}`);
    merge(await response.json());
    status.textContent = `live · version ${version}`;
    if (!userMoved && !(mapInfo && mapInfo.bounds)) fitTracks();
    renderPanel();
    requestDraw();
  } catch (err) {
    status.textContent = `server unreachable (${err.message}); retrying`;
  }
  setTimeout(poll, POLL_MS);
}

async function start() {
  resize();
  try {
    mapInfo = await (await fetch("/api/map")).json();
  } catch (err) {
    mapInfo = { bounds: null };
  }
  if (mapInfo.bounds) fitBounds(...mapInfo.bounds);
  poll();
}

// ---- interaction --------------------------------------------------------------------------

let drag = null;
canvas.addEventListener("mousedown", (e) => {
  drag = { x: e.clientX, y: e.clientY };
  canvas.classList.add("dragging");
});
window.addEventListener("mouseup", () => { drag = null; canvas.classList.remove("dragging"); });
window.addEventListener("mousemove", (e) => {
  if (!drag) return;
  view.x -= e.clientX - drag.x;
  view.y -= e.clientY - drag.y;
  drag = { x: e.clientX, y: e.clientY };
  userMoved = true;
  followId = null;
  document.getElementById("follow").checked = false;
  requestDraw();
});
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  const r = canvas.getBoundingClientRect();
  userMoved = true;
  setZoom(view.z + (e.deltaY < 0 ? 1 : -1), e.clientX - r.left, e.clientY - r.top);
}, { passive: false });
document.getElementById("fit-map").addEventListener("click", () => {
  if (mapInfo && mapInfo.bounds) fitBounds(...mapInfo.bounds);
});
document.getElementById("fit-tracks").addEventListener("click", () => { userMoved = fitTracks(); });
document.getElementById("follow").addEventListener("change", (e) => {
  const ids = Object.keys(fleet);
  followId = e.target.checked ? (followId || ids[0] || null) : null;
  requestDraw();
});
window.addEventListener("resize", resize);
start();
