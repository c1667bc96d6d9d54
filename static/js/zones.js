/* No-fire zones: drawing a polygon (vertices clicked in an image), closing it (one POST per
 * polygon) and the list of the console's zones. */
import { S, ZONE_MIN_VERTEX_PX } from "./state.js";
import { $ } from "./dom.js";
import { showError } from "./api.js";
import { clampToImage, round3 } from "./geometry.js";
import { command } from "./commands.js";
import { updateButtons } from "./controls.js";

export function startZone() {
  S.zoneMode = true;
  S.zoneDraft = null;
  S.drawing = null;
  S.clickPath = null;
  S.targetList = null;
  updateButtons();
  updateZoneInfo();
}

export function cancelZone() {
  S.zoneMode = false;
  S.zoneDraft = null;
  updateZoneInfo();
}

export function addZoneVertex(cam, p) {
  const q = clampToImage(S.size[cam], p);
  if (!S.zoneDraft || S.zoneDraft.camera !== cam) S.zoneDraft = { camera: cam, points: [] };
  const pts = S.zoneDraft.points;
  const last = pts[pts.length - 1];
  // The clicks of a double-click land on the same pixel: one vertex.
  if (!last || Math.hypot(q[0] - last[0], q[1] - last[1]) >= ZONE_MIN_VERTEX_PX) pts.push(q);
  updateZoneInfo();
}

export async function closeZone() {
  const d = S.zoneDraft;
  if (!S.zoneMode || S.zoneClosing) return; // one POST per polygon
  if (!d || d.points.length < 3) {
    showError("No-fire zone: a zone needs at least 3 vertices (" +
              (d ? d.points.length : 0) + " so far)");
    return;
  }
  const body = { camera: d.camera, points: d.points.map((q) => [round3(q[0]), round3(q[1])]) };
  S.zoneClosing = true;
  let r;
  try {
    r = await command("No-fire zone", "zone_add", body);
  } finally {
    S.zoneClosing = false;
  }
  if (r) {
    cancelZone();
  } else {
    S.zoneDraft = null; // refused (self-crossing, ...): draw it again
    updateZoneInfo();
  }
}

export function renderZoneList(zones) {
  const key = JSON.stringify(zones.map((z) => [z.id, z.camera, z.points.length]));
  if (key === S.zonesKey) return;
  S.zonesKey = key;
  const list = $("zone-list");
  list.replaceChildren(...zones.map((z) => {
    const li = document.createElement("li");
    li.dataset.zoneId = String(z.id);
    const label = document.createElement("span");
    label.textContent = `Zone ${z.id} (${z.camera}, ${z.points.length} vertices)`;
    const del = document.createElement("button");
    del.type = "button";
    del.textContent = "Delete";
    del.title = `Delete no-fire zone ${z.id}`;
    del.dataset.testid = "zone-delete";
    del.addEventListener("click", () => command(`Delete zone ${z.id}`, "zone_delete", { zone: z.id }));
    li.append(label, del);
    return li;
  }));
  $("btn-zones-clear").disabled = zones.length === 0;
  updateZoneInfo();
}

export function updateZoneInfo() {
  const info = $("zone-info");
  const btn = $("btn-zone-draw");
  btn.textContent = S.zoneMode ? "Cancel zone (Esc)" : "Draw no-fire zone";
  btn.classList.toggle("drawing", S.zoneMode);
  info.classList.toggle("drawing", S.zoneMode);
  if (S.zoneMode) {
    const n = S.zoneDraft ? S.zoneDraft.points.length : 0;
    info.textContent = `Drawing a no-fire zone: ${n} vertex(es)` +
      (S.zoneDraft ? ` in the ${S.zoneDraft.camera} image` : "") +
      ". Click to add vertices; double-click or Enter closes it (3 or more), Esc cancels.";
  } else {
    const n = S.tel && S.tel.zones ? S.tel.zones.length : 0;
    info.textContent = n ? `${n} zone(s): the laser does not fire there and targets are refused.`
                         : "No zones.";
  }
}
