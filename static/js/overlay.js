/* The overlay canvases over the camera images: spot, target, trail, paths, drafts, zones,
 * the cursor's epipolar line. Redrawn every animation frame from S. */
import { COLORS, S, TRAIL_S } from "./state.js";
import { panes } from "./dom.js";
import { clipLine, epipolarLine } from "./geometry.js";

function px(p) { return [p[0] + 0.5, p[1] + 0.5]; }

function strokePolyline(ctx, pts, color, width, dash) {
  if (!pts || pts.length < 2) return;
  ctx.save();
  ctx.strokeStyle = color;
  ctx.lineWidth = width;
  ctx.lineJoin = "round";
  ctx.lineCap = "round";
  if (dash) ctx.setLineDash(dash);
  ctx.beginPath();
  const a = px(pts[0]);
  ctx.moveTo(a[0], a[1]);
  for (let i = 1; i < pts.length; i++) {
    const b = px(pts[i]);
    ctx.lineTo(b[0], b[1]);
  }
  ctx.stroke();
  ctx.restore();
}

function drawRing(ctx, u, v, color) {
  const [x, y] = px([u, v]);
  ctx.save();
  ctx.strokeStyle = "rgba(0,0,0,0.6)";
  ctx.lineWidth = 4;
  ctx.beginPath(); ctx.arc(x, y, 9, 0, 2 * Math.PI); ctx.stroke();
  ctx.strokeStyle = color;
  ctx.lineWidth = 2;
  ctx.beginPath(); ctx.arc(x, y, 9, 0, 2 * Math.PI); ctx.stroke();
  ctx.restore();
}

function drawCross(ctx, u, v, color, r = 8) {
  const [x, y] = px([u, v]);
  ctx.save();
  for (const [w, c] of [[4, "rgba(0,0,0,0.6)"], [2, color]]) {
    ctx.strokeStyle = c;
    ctx.lineWidth = w;
    ctx.beginPath();
    ctx.moveTo(x - r, y - r); ctx.lineTo(x + r, y + r);
    ctx.moveTo(x - r, y + r); ctx.lineTo(x + r, y - r);
    ctx.stroke();
  }
  ctx.restore();
}

function drawDot(ctx, u, v, color, label) {
  const [x, y] = px([u, v]);
  ctx.save();
  ctx.fillStyle = color;
  ctx.strokeStyle = "rgba(0,0,0,0.7)";
  ctx.lineWidth = 2;
  ctx.beginPath(); ctx.arc(x, y, 4, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
  if (label !== undefined) {
    ctx.font = "bold 13px system-ui, sans-serif";
    ctx.lineWidth = 3;
    ctx.strokeText(String(label), x + 6, y - 6);
    ctx.fillText(String(label), x + 6, y - 6);
  }
  ctx.restore();
}

function drawBanner(ctx, text, color) {
  ctx.save();
  ctx.font = "bold 22px system-ui, sans-serif";
  ctx.textAlign = "center";
  ctx.fillStyle = "rgba(0,0,0,0.55)";
  ctx.fillRect(170, 14, 300, 34);
  ctx.fillStyle = color;
  ctx.fillText(text, 320, 39);
  ctx.restore();
}

let hatchPattern = null;
function zoneHatch(ctx) {
  if (!hatchPattern) {
    const c = document.createElement("canvas");
    c.width = 10; c.height = 10;
    const g = c.getContext("2d");
    g.strokeStyle = COLORS.zoneHatch;
    g.lineWidth = 2;
    g.beginPath();
    g.moveTo(-2, 12); g.lineTo(12, -2);
    g.moveTo(-2, 2); g.lineTo(2, -2);
    g.moveTo(8, 12); g.lineTo(12, 8);
    g.stroke();
    hatchPattern = ctx.createPattern(c, "repeat");
  }
  return hatchPattern;
}

function tracePolygon(ctx, pts) {
  ctx.beginPath();
  pts.forEach((q, i) => {
    const [x, y] = px(q);
    if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y);
  });
  ctx.closePath();
}

function drawZone(ctx, zone) {
  const pts = zone.points;
  if (!pts || pts.length < 3) return;
  ctx.save();
  tracePolygon(ctx, pts);
  ctx.fillStyle = COLORS.zoneFill;
  ctx.fill();
  ctx.fillStyle = zoneHatch(ctx);
  ctx.fill();
  ctx.strokeStyle = COLORS.zone;
  ctx.lineWidth = 2;
  ctx.stroke();
  // Label at the top-most vertex.
  let top = pts[0];
  for (const q of pts) if (q[1] < top[1]) top = q;
  const [x, y] = px(top);
  ctx.font = "bold 13px system-ui, sans-serif";
  ctx.textAlign = "center";
  ctx.lineWidth = 3;
  ctx.strokeStyle = "rgba(0,0,0,0.8)";
  ctx.fillStyle = "#ff8080";
  const label = `no-fire ${zone.id}`;
  ctx.strokeText(label, x, y - 6);
  ctx.fillText(label, x, y - 6);
  ctx.restore();
}

function drawZoneDraft(ctx, cam) {
  const d = S.zoneDraft;
  if (!S.zoneMode || !d || d.camera !== cam || !d.points.length) return;
  const pts = d.points.slice();
  if (S.cursor && S.cursor.camera === cam) pts.push([S.cursor.u, S.cursor.v]);
  if (pts.length >= 3) {
    ctx.save();
    tracePolygon(ctx, pts);
    ctx.fillStyle = COLORS.zoneFill;
    ctx.fill();
    ctx.restore();
  }
  strokePolyline(ctx, pts.concat([pts[0]]), COLORS.zone, 2, [6, 4]);
  d.points.forEach((q, i) => drawDot(ctx, q[0], q[1], COLORS.zone, i + 1));
}

export function drawPane(cam) {
  const { canvas, ctx } = panes[cam];
  const size = S.size[cam];
  if (canvas.width !== size.width) canvas.width = size.width;
  if (canvas.height !== size.height) canvas.height = size.height;
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const t = S.tel;

  // Epipolar line of the cursor in the other image.
  if (S.F && S.mode === "stereo" && S.cursor && S.cursor.camera !== cam) {
    const l = epipolarLine(S.F, S.cursor.camera, [S.cursor.u, S.cursor.v]);
    const seg = clipLine(l, size.width, size.height);
    if (seg) strokePolyline(ctx, seg, COLORS.epipolar, 1.5, [8, 5]);
  }

  // No-fire zones of this camera, and the one being drawn.
  if (t && t.zones) for (const z of t.zones) if (z.camera === cam) drawZone(ctx, z);
  drawZoneDraft(ctx, cam);

  // Path being followed (where the tissue has carried it, when it is anchored to moving
  // tissue), preview, drafts.
  const followed = (t && t.moving_path) || (S.active && S.active.paths);
  if (followed && followed[cam]) strokePolyline(ctx, followed[cam], COLORS.path, 2.5);
  if (S.preview && S.preview.result.paths[cam]) {
    const pts = S.preview.result.paths[cam];
    strokePolyline(ctx, pts, COLORS.preview, 2.5, [10, 6]);
    drawDot(ctx, pts[0][0], pts[0][1], COLORS.preview, "start");
    const e = pts[pts.length - 1];
    drawDot(ctx, e[0], e[1], COLORS.preview, "end");
  }
  if (S.drawing && S.drawing.dragging && S.drawing.camera === cam) {
    const d = S.drawing;
    if (S.tool === "pattern") {  // the pattern's extent: centre, radius and direction
      const end = d.points[d.points.length - 1];
      const r = Math.hypot(end[0] - d.start.u, end[1] - d.start.v);
      ctx.save();
      ctx.setLineDash([4, 4]);
      ctx.strokeStyle = COLORS.draft;
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.arc(d.start.u + 0.5, d.start.v + 0.5, r, 0, 2 * Math.PI);
      ctx.stroke();
      ctx.restore();
      strokePolyline(ctx, [[d.start.u, d.start.v], end], COLORS.draft, 2);
    } else {
      strokePolyline(ctx, d.points, COLORS.draft, 2, [4, 4]);
    }
  }
  if (S.clickPath && S.clickPath.camera === cam) {
    strokePolyline(ctx, S.clickPath.points, COLORS.draft, 2, [4, 4]);
    S.clickPath.points.forEach((q, i) => drawDot(ctx, q[0], q[1], COLORS.draft, i + 1));
  }
  if (S.targetList && S.targetList.camera === cam) {
    S.targetList.points.forEach((q, i) => drawDot(ctx, q[0], q[1], COLORS.queued, i + 1));
  }
  if (S.visiting) {
    S.visiting.targets.forEach((tg, i) => {
      const q = tg[cam];
      if (q) drawDot(ctx, q.u, q.v, COLORS.queued, i + 1);
    });
  }

  if (!t) return;

  // Spot trail (last TRAIL_S seconds).
  const trail = [];
  const t0 = t.t - TRAIL_S;
  for (const r of S.hist) {
    if (r.t < t0) continue;
    const s = r.spots && r.spots[cam];
    if (s) trail.push([s.u, s.v]);
    else if (trail.length) { strokePolyline(ctx, trail.splice(0), COLORS.trail, 2); }
  }
  strokePolyline(ctx, trail, COLORS.trail, 2);

  const target = t.targets && t.targets[cam];
  if (target) drawCross(ctx, target.u, target.v, COLORS.target);
  const spot = t.spots && t.spots[cam];
  if (spot) drawRing(ctx, spot.u, spot.v, COLORS.spot);
  else if (t.spots && cam in t.spots) drawBanner(ctx, "SPOT LOST", "#ff6b6b");
}
