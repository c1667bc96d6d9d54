/* The time plots under the images (image errors, beam angular velocity) over the last
 * PLOT_WINDOW_S seconds of telemetry. */
import { COLORS, PLOT_WINDOW_S, S } from "./state.js";
import { $ } from "./dom.js";

function niceMax(m, floor) {
  m = Math.max(m, floor);
  const p = Math.pow(10, Math.floor(Math.log10(m)));
  for (const k of [1, 2, 2.5, 5, 10]) if (k * p >= m) return k * p;
  return 10 * p;
}

function fmtTick(x) {
  const a = Math.abs(x);
  if (a === 0) return "0";
  if (a >= 100) return x.toFixed(0);
  if (a >= 1) return x.toFixed(1).replace(/\.0$/, "");
  return x.toPrecision(2);
}

/** series: [{color, get(record) -> number|null}] plotted over the last PLOT_WINDOW_S. */
function drawPlot(canvas, series, unit, floor) {
  const dpr = window.devicePixelRatio || 1;
  const cw = Math.max(50, Math.round(canvas.clientWidth * dpr));
  const chh = Math.max(30, Math.round(canvas.clientHeight * dpr));
  if (canvas.width !== cw) canvas.width = cw;
  if (canvas.height !== chh) canvas.height = chh;
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  const W = cw / dpr, H = chh / dpr;
  ctx.clearRect(0, 0, W, H);
  const left = 48, right = 8, top = 6, bottom = 18;
  const pw = W - left - right, ph = H - top - bottom;
  const t = S.tel;
  const tNow = t ? t.t : 0;
  const tMin = tNow - PLOT_WINDOW_S;

  let m = 0;
  const recs = S.hist.filter((r) => r.t >= tMin);
  for (const s of series) {
    for (const r of recs) {
      const y = s.get(r);
      if (y !== null && isFinite(y)) m = Math.max(m, Math.abs(y));
    }
  }
  const yMax = niceMax(m * 1.05, floor);
  const X = (tt) => left + ((tt - tMin) / PLOT_WINDOW_S) * pw;
  const Y = (y) => top + ph / 2 - (y / yMax) * (ph / 2);

  // Axes and grid.
  ctx.strokeStyle = "#2c353f";
  ctx.lineWidth = 1;
  ctx.font = "10px system-ui, sans-serif";
  ctx.fillStyle = "#8a97a4";
  ctx.textAlign = "right";
  ctx.textBaseline = "middle";
  for (const f of [-1, -0.5, 0, 0.5, 1]) {
    const y = Math.round(Y(f * yMax)) + 0.5;
    ctx.strokeStyle = f === 0 ? "#46525e" : "#252d36";
    ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(left + pw, y); ctx.stroke();
    if (f !== 0.5 && f !== -0.5) ctx.fillText(fmtTick(f * yMax), left - 4, y);
  }
  ctx.textAlign = "center";
  ctx.textBaseline = "top";
  for (let k = 0; k <= PLOT_WINDOW_S; k++) {
    const tt = Math.ceil(tMin) + k;
    if (tt > tNow) break;
    const x = Math.round(X(tt)) + 0.5;
    ctx.strokeStyle = "#252d36";
    ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, top + ph); ctx.stroke();
    ctx.fillText(tt.toFixed(0) + " s", x, top + ph + 3);
  }
  ctx.save();
  ctx.translate(10, top + ph / 2);
  ctx.rotate(-Math.PI / 2);
  ctx.textAlign = "center";
  ctx.textBaseline = "middle";
  ctx.fillText(unit, 0, 0);
  ctx.restore();

  // Curves (gaps where a value is missing).
  ctx.save();
  ctx.beginPath();
  ctx.rect(left, top, pw, ph);
  ctx.clip();
  for (const s of series) {
    ctx.strokeStyle = s.color;
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    let pen = false;
    for (const r of recs) {
      const y = s.get(r);
      if (y === null || !isFinite(y)) { pen = false; continue; }
      const x = X(r.t), yy = Y(y);
      if (pen) ctx.lineTo(x, yy); else ctx.moveTo(x, yy);
      pen = true;
    }
    ctx.stroke();
  }
  ctx.restore();
}

const errGet = (cam, k) => (r) => (r.errors && r.errors[cam] ? r.errors[cam][k] : null);
const omegaGet = (i) => (r) => (Array.isArray(r.omega) ? r.omega[i] : null);

let lastPlottedT = null;

export function drawPlots() {
  drawPlot($("plot-err-left"), [
    { color: COLORS.x, get: errGet("left", "x") },
    { color: COLORS.y, get: errGet("left", "y") },
  ], "px", 1);
  if (S.mode === "stereo") {
    drawPlot($("plot-err-right"), [
      { color: COLORS.x, get: errGet("right", "x") },
      { color: COLORS.y, get: errGet("right", "y") },
    ], "px", 1);
  }
  drawPlot($("plot-omega"), [
    { color: COLORS.x, get: omegaGet(0) },
    { color: COLORS.y, get: omegaGet(1) },
    { color: COLORS.z, get: omegaGet(2) },
  ], "rad/s", 1e-3);
  // Count redraws that showed new telemetry (the tests check that the plots keep updating).
  const t = S.tel ? S.tel.t : null;
  if (t !== lastPlottedT) { lastPlottedT = t; S.plotFrames += 1; }
}
