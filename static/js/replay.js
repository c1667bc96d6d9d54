/* Replay of a recorded session (replay.html?session=ID): the stored camera frames with the
 * spots and targets of the same loop iteration drawn on them, the laser and servo states
 * and the error plot, at real speed, with pause and seek. Reads only recorded data
 * (GET /api/sessions/{id}/replay.json and .../frames/{camera}/{index}): the bench and the
 * mirror are not involved. */
import { TOKEN_KEY } from "./state.js";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const sid = Number(params.get("session"));
let token = params.get("token");
if (token) {
  try { sessionStorage.setItem(TOKEN_KEY, token); } catch (_) { /* private mode */ }
  params.delete("token");
  history.replaceState(null, "", location.pathname + "?" + params.toString());
} else {
  try { token = sessionStorage.getItem(TOKEN_KEY); } catch (_) { token = null; }
}
const auth = token ? { Authorization: "Bearer " + token } : {};

let R = null; // the replay data
let t0 = 0, t1 = 0, now = 0, playing = false, lastWall = 0;
const images = { left: new Map(), right: new Map() }; // frame index -> ImageBitmap | "loading"

/** Index of the last element of sorted `a` <= x (-1 when none). */
function floorIndex(a, x, key = (v) => v) {
  let lo = 0, hi = a.length - 1, ans = -1;
  while (lo <= hi) {
    const mid = (lo + hi) >> 1;
    if (key(a[mid]) <= x) { ans = mid; lo = mid + 1; } else hi = mid - 1;
  }
  return ans;
}

function frameImage(cam, index) {
  const cache = images[cam];
  const got = cache.get(index);
  if (got && got !== "loading") return got;
  if (!got) {
    cache.set(index, "loading");
    fetch(`/api/sessions/${sid}/frames/${cam}/${index}`, { headers: auth })
      .then((r) => (r.ok ? r.blob() : Promise.reject(new Error(`HTTP ${r.status}`))))
      .then((b) => createImageBitmap(b))
      .then((bmp) => {
        cache.set(index, bmp);
        if (cache.size > 120) cache.delete(cache.keys().next().value); // oldest first
        draw();
      })
      .catch(() => cache.delete(index));
  }
  // while loading: the nearest earlier frame already here, if any
  for (let k = index - 1; k >= Math.max(0, index - 30); k--) {
    const b = cache.get(k);
    if (b && b !== "loading") return b;
  }
  return null;
}

function mark(ctx, u, v, color) {
  if (u === null || v === null) return;
  ctx.strokeStyle = color;
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.arc(u, v, 8, 0, 2 * Math.PI);
  ctx.moveTo(u - 12, v); ctx.lineTo(u + 12, v);
  ctx.moveTo(u, v - 12); ctx.lineTo(u, v + 12);
  ctx.stroke();
}

function drawPlot(i) {
  const c = $("replay-plot"), ctx = c.getContext("2d"), T = R.telemetry;
  ctx.clearRect(0, 0, c.width, c.height);
  const span = Math.max(t1 - t0, 1e-6);
  let m = 1;
  for (const k of ["left_err_x", "left_err_y", "right_err_x", "right_err_y"]) {
    for (const v of T[k]) if (v !== null) m = Math.max(m, Math.abs(v));
  }
  const x = (t) => ((t - t0) / span) * c.width, y = (v) => c.height / 2 - (v / m) * (c.height / 2 - 4);
  for (const [k, color, dash] of [["left_err_x", "#e33", []], ["left_err_y", "#38f", []],
                                  ["right_err_x", "#e33", [4, 3]], ["right_err_y", "#38f", [4, 3]]]) {
    ctx.strokeStyle = color; ctx.setLineDash(dash); ctx.beginPath();
    let pen = false;
    T[k].forEach((v, j) => {
      if (v === null) { pen = false; return; }
      if (pen) ctx.lineTo(x(T.t_s[j]), y(v)); else ctx.moveTo(x(T.t_s[j]), y(v));
      pen = true;
    });
    ctx.stroke();
  }
  ctx.setLineDash([]);
  ctx.strokeStyle = "#888";
  ctx.beginPath(); ctx.moveTo(x(T.t_s[Math.max(i, 0)]), 0); ctx.lineTo(x(T.t_s[Math.max(i, 0)]), c.height);
  ctx.stroke();
}

function draw() {
  if (!R) return;
  const T = R.telemetry;
  const i = Math.max(0, floorIndex(T.t_s, now));
  for (const cam of ["left", "right"]) {
    const canvas = $("view-" + cam), ctx = canvas.getContext("2d");
    const frames = R.frames[cam] || [];
    const k = floorIndex(frames, now, (f) => f[1]);
    const img = k >= 0 ? frameImage(cam, frames[k][0]) : null;
    ctx.fillStyle = "#000"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    if (img) ctx.drawImage(img, 0, 0, canvas.width, canvas.height);
    mark(ctx, T[cam + "_target_u"][i], T[cam + "_target_v"][i], "#ff4df0");
    mark(ctx, T[cam + "_u"][i], T[cam + "_v"][i], "#39ff88");
  }
  $("replay-time").textContent = (now - t0).toFixed(2) + " s";
  $("replay-laser").textContent = T.laser[i] || "–";
  $("replay-laser").dataset.state = T.laser[i] || "";
  $("replay-servo").textContent = T.state[i] || "–";
  $("replay-faults").textContent = T.faults[i] || "none";
  $("replay-seek").value = String(now - t0);
  drawPlot(i);
}

function tick(wall) {
  if (playing) {
    now = Math.min(t1, now + (wall - lastWall) / 1000); // real speed
    if (now >= t1) setPlaying(false);
    draw();
  }
  lastWall = wall;
  requestAnimationFrame(tick);
}

function setPlaying(on) {
  playing = on;
  if (on && now >= t1) now = t0;
  $("replay-play").textContent = on ? "Pause" : "Play";
}

async function load() {
  const r = await fetch(`/api/sessions/${sid}/replay.json`, { headers: auth });
  if (!r.ok) {
    let d = r.statusText;
    try { d = (await r.json()).detail || d; } catch (_) { /* not JSON */ }
    throw new Error(`HTTP ${r.status}: ${d}`);
  }
  R = await r.json();
  const T = R.telemetry;
  if (!T.t_s.length) throw new Error("this session has no telemetry");
  t0 = T.t_s[0]; t1 = T.t_s[T.t_s.length - 1]; now = t0;
  for (const cam of ["left", "right"]) {
    const wh = R.image_size_px && R.image_size_px[cam];
    if (wh) { $("view-" + cam).width = wh[0]; $("view-" + cam).height = wh[1]; }
  }
  $("replay-seek").max = String(t1 - t0);
  $("replay-title").textContent = `session ${sid}, ${R.started_utc.replace("T", " ").slice(0, 19)} UTC`;
  const n = Object.values(R.frames).reduce((a, f) => a + f.length, 0);
  $("replay-status").textContent = `${(t1 - t0).toFixed(1)} s, ${n} frames, ${R.events.length} events`;
  $("replay-play").addEventListener("click", () => setPlaying(!playing));
  $("replay-seek").addEventListener("input", (e) => { now = t0 + Number(e.target.value); draw(); });
  document.addEventListener("keydown", (e) => {
    if (e.key === " ") { e.preventDefault(); setPlaying(!playing); }
  });
  draw();
  requestAnimationFrame(tick);
}

load().catch((e) => { $("replay-status").textContent = e.message; });
