/* The page's commands: what a click, a drawn path, a button does, sent with send(name, body)
 * (the command names come from protocol.js). Refusals are shown with the server's message. */
import { MAX_SENT_POINTS, S } from "./state.js";
import { $ } from "./dom.js";
import { get, send, showError } from "./api.js";
import { decimate, polylineLength, round3 } from "./geometry.js";
import { releaseFire } from "./presence.js";
import { applyConfig, updateButtons } from "./controls.js";
import { cancelZone } from "./zones.js";
import { wsSend } from "./telemetry.js";

/** Run command `name`; show its refusal under `label`. Returns the result or undefined. */
export async function command(label, name, body) {
  try {
    return await send(name, body);
  } catch (e) {
    showError(`${label}: ${e.message}`);
    return undefined;
  }
}

export async function setTarget(cam, p, correct) {
  const body = { camera: cam, u: round3(p.u), v: round3(p.v) };
  if (correct) body.correct = true;
  const r = await command(correct ? "Correct match" : "Target", "target", body);
  if (r) {
    S.active = null;
    S.visiting = null;
    S.preview = null;
  }
  return r;
}

export async function previewPath(cam, points) {
  const pts = decimate(points, MAX_SENT_POINTS).map((q) => [round3(q[0]), round3(q[1])]);
  if (pts.length < 2 || polylineLength(pts) <= 0) {
    showError("Path: draw a longer path");
    return;
  }
  const speed = Number($("in-speed").value);
  const r = await command("Path preview", "path",
                          { camera: cam, points: pts, speed_px_s: speed, preview: true });
  if (!r) { S.preview = null; updateButtons(); return; }
  S.preview = { camera: cam, points: pts, speed, result: r };
  updateButtons();
  if (S.autostart) await followPreview();
}

/** The pattern request for a drag from `centre` to `end` (image px) on `cam`: the size is
 * twice the drag (the diameter, or the line's length), its direction the orientation; a
 * raster fills the square of that size. */
export function patternBody(cam, centre, end) {
  const du = end[0] - centre[0];
  const dv = end[1] - centre[1];
  const size = 2 * Math.hypot(du, dv);
  const angle = Math.atan2(dv, du) * 180 / Math.PI;
  const kind = $("sel-pattern").value;
  const body = { camera: cam, kind, center: [round3(centre[0]), round3(centre[1])],
                 angle_deg: round3(angle), spacing_px: Number($("in-spacing").value),
                 passes: Number($("in-passes").value), speed_px_s: Number($("in-speed").value) };
  if (kind === "arc") body.sweep_deg = Number($("in-sweep").value);
  if (kind === "raster") {
    const a = Math.atan2(dv, du);
    const h = size / 2;
    body.polygon = [[-h, -h], [h, -h], [h, h], [-h, h]].map(([x, y]) => [
      round3(centre[0] + x * Math.cos(a) - y * Math.sin(a)),
      round3(centre[1] + x * Math.sin(a) + y * Math.cos(a))]);
  } else {
    body.size_px = round3(size);
  }
  return body;
}

export async function previewPattern(cam, centre, end) {
  const body = patternBody(cam, centre, end);
  const r = await command(`Pattern (${body.kind})`, "pattern", { ...body, preview: true });
  if (!r) { S.preview = null; updateButtons(); return; }
  S.preview = { camera: cam, pattern: body, result: r };
  $("pattern-info").textContent = `${body.kind}: ${r.length_px.toFixed(0)} px, ` +
    `${r.duration_s.toFixed(1)} s at ${r.speed_px_s.toFixed(0)} px/s`;
  updateButtons();
  if (S.autostart) await followPreview();
}

export async function followPreview() {
  const p = S.preview;
  if (!p) return;
  const speed = Number($("in-speed").value);
  const r = p.pattern
    ? await command(`Pattern (${p.pattern.kind})`, "pattern", { ...p.pattern, speed_px_s: speed })
    : await command("Follow path", "path",
                    { camera: p.camera, points: p.points, speed_px_s: speed });
  if (r) {
    S.preview = null;
    S.active = { camera: p.camera, paths: r.paths };
    S.visiting = null;
  }
  updateButtons();
}

export async function visitTargets() {
  const list = S.targetList;
  if (!list || !list.points.length) return;
  const pts = list.points.map((q) => [round3(q[0]), round3(q[1])]);
  const r = await command("Visit targets", "targets", { camera: list.camera, points: pts });
  if (r) {
    S.targetList = null;
    S.visiting = { camera: list.camera, targets: r.targets };
    S.active = null;
    S.preview = null;
  }
  updateButtons();
}

export async function undo() {
  if (S.clickPath) {
    S.clickPath.points.pop();
    if (!S.clickPath.points.length) S.clickPath = null;
  } else if (S.targetList) {
    S.targetList.points.pop();
    if (!S.targetList.points.length) S.targetList = null;
  } else if (S.preview) {
    S.preview = null;
  } else {
    const r = await command("Undo", "undo");
    if (r && r.pending_goals === 0) { S.active = null; S.visiting = null; }
  }
  updateButtons();
}

export function clearLocal() {
  S.drawing = null;
  S.clickPath = null;
  S.targetList = null;
  S.preview = null;
  S.active = null;
  S.visiting = null;
  updateButtons();
}

export async function clearAll() {
  clearLocal();
  await command("Clear", "clear");
}

export async function emergencyStop() {
  const btn = $("btn-estop");
  btn.classList.remove("flash");
  void btn.offsetWidth; // restart the animation
  btn.classList.add("flash");
  releaseFire();
  cancelZone();
  clearLocal();
  try {
    await send("stop");
  } catch (e) {
    wsSend("stop", Date.now()); // try the WebSocket as well before giving up
    showError("STOP: " + e.message);
  }
}

export async function arm() {
  await command("ARM", "arm");
}

export async function disarm() {
  releaseFire();
  try {
    await send("disarm");
  } catch (e) {
    wsSend("disarm", "disarm-" + Date.now());
    showError("DISARM: " + e.message);
  }
}

export async function resetFaults() {
  const r = await command("RESET", "reset");
  if (r) { $("last-error").hidden = true; S.lastError = null; }
}

export async function patchConfig(label, body) {
  const until = performance.now() + 3000;
  for (const [k, v] of Object.entries(body)) S.pendingCfg[k] = { value: v, until };
  const r = await command(label, "config", body);
  if (r) applyConfig(r);
  else {
    for (const k of Object.keys(body)) delete S.pendingCfg[k];
    try { applyConfig(await get("config")); } catch (_) { /* shown */ }
  }
}
