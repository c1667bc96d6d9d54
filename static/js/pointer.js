/* Pointer interaction on the camera panes: click = target (or a path point, a list target,
 * a zone vertex), press-drag-release = a drawn path, the cursor readout. */
import { CAMERAS, DRAG_THRESHOLD_PX, S } from "./state.js";
import { $, panes } from "./dom.js";
import { borderOf, clampToImage, clientToImage, inImage } from "./geometry.js";
import { previewPath, previewPattern, setTarget } from "./commands.js";
import { showError } from "./api.js";
import { addZoneVertex, closeZone } from "./zones.js";
import { updateButtons } from "./controls.js";

/** Client coordinates -> image pixel of the pane of `cam`. */
export function toImage(cam, clientX, clientY) {
  const c = panes[cam].canvas;
  return clientToImage(clientX, clientY, c.getBoundingClientRect(), borderOf(c), S.size[cam]);
}

function onClick(cam, p, shift) {
  if (!inImage(S.size[cam], p)) return;
  if (S.zoneMode) {
    addZoneVertex(cam, p);
    return;
  }
  const correct = shift || S.correct;
  if (correct) {
    setTarget(cam, p, true);
    return;
  }
  if (S.tool === "pattern") {
    showError("Scan pattern: press at the centre and drag out its size and direction");
    return;
  }
  if (S.tool === "points") {
    if (!S.clickPath || S.clickPath.camera !== cam) S.clickPath = { camera: cam, points: [] };
    S.clickPath.points.push([p.u, p.v]);
    S.preview = null;
  } else if (S.tool === "targets") {
    if (!S.targetList || S.targetList.camera !== cam) S.targetList = { camera: cam, points: [] };
    S.targetList.points.push([p.u, p.v]);
  } else {
    setTarget(cam, p, false);
  }
  updateButtons();
}

export function wirePointer() {
  for (const cam of CAMERAS) {
    const canvas = panes[cam].canvas;
    const size = () => S.size[cam];

    canvas.addEventListener("pointerdown", (e) => {
      if (e.button !== 0) return;
      e.preventDefault();
      const p = toImage(cam, e.clientX, e.clientY);
      if (!inImage(size(), p)) return;
      canvas.setPointerCapture(e.pointerId);
      S.drawing = { camera: cam, pointerId: e.pointerId, start: p,
                    points: [clampToImage(size(), p)], dragging: false, shift: e.shiftKey };
    });

    canvas.addEventListener("pointermove", (e) => {
      const p = toImage(cam, e.clientX, e.clientY);
      S.cursor = inImage(size(), p) ? { camera: cam, u: p.u, v: p.v } : null;
      const readout = $("cursor-" + cam);
      readout.textContent = S.cursor ? `u ${p.u.toFixed(1)}  v ${p.v.toFixed(1)}` : "";
      const d = S.drawing;
      if (!d || d.pointerId !== e.pointerId || d.camera !== cam) return;
      if (!d.dragging && !S.zoneMode &&
          Math.hypot(p.u - d.start.u, p.v - d.start.v) > DRAG_THRESHOLD_PX) {
        d.dragging = true;
      }
      if (d.dragging) {
        const q = clampToImage(size(), p);
        const last = d.points[d.points.length - 1];
        if (Math.hypot(q[0] - last[0], q[1] - last[1]) >= 1) d.points.push(q);
      }
    });

    canvas.addEventListener("pointerup", (e) => {
      const d = S.drawing;
      if (!d || d.pointerId !== e.pointerId || d.camera !== cam) return;
      S.drawing = null;
      if (canvas.hasPointerCapture(e.pointerId)) canvas.releasePointerCapture(e.pointerId);
      if (d.dragging) {
        const q = clampToImage(size(), toImage(cam, e.clientX, e.clientY));
        const last = d.points[d.points.length - 1];
        if (Math.hypot(q[0] - last[0], q[1] - last[1]) > 0.01) d.points.push(q);
        S.clickPath = null;
        if (S.tool === "pattern") previewPattern(cam, [d.start.u, d.start.v], q);
        else previewPath(cam, d.points);
      } else {
        onClick(cam, d.start, d.shift || e.shiftKey);
      }
    });

    canvas.addEventListener("pointercancel", () => { S.drawing = null; });
    canvas.addEventListener("dblclick", (e) => {
      if (!S.zoneMode) return;
      e.preventDefault();
      closeZone();
    });
    canvas.addEventListener("pointerenter", () => panes[cam].pane.classList.add("active"));
    canvas.addEventListener("pointerleave", () => {
      panes[cam].pane.classList.remove("active");
      if (S.cursor && S.cursor.camera === cam) S.cursor = null;
      $("cursor-" + cam).textContent = "";
    });
    canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  }
}
