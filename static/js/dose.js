/* The dose on the tissue: the heat map over each image (GET /api/dose/overlay/{camera}.png,
 * refreshed at most once a second while the deposited energy changes), the readout from
 * the telemetry's `dose`, and the settings (PATCH /api/dose, DELETE /api/dose). */
import { CAMERAS, S, camerasOfMode } from "./state.js";
import { $, panes, setData, setText, setTitle } from "./dom.js";
import { send, showError } from "./api.js";

const REFRESH_MS = 1000;
let shownKey = null;     // what the overlays show: energy + settings + mode
let lastFetch = 0;
let formFilled = false;

function fmt(x, digits = 2) {
  return x === null || x === undefined ? "–" : Number(x).toFixed(digits);
}

/** Readout and, at most once a second, the overlays: from the latest telemetry. */
export function renderDose(now) {
  const d = S.tel && S.tel.dose;
  const box = $("dose-readout");
  if (!d) return;
  if (!d.available) {
    setText(box, d.problem || "no dose counted");
    setData(box, "state", "off");
    for (const cam of CAMERAS) if (!panes[cam].dose.hidden) panes[cam].dose.hidden = true;
    return;
  }
  setData(box, "state", d.limit_reached || d.unplaced ? "limit" : "ok");
  setText(box, `${fmt(d.energy_j)} J in ${fmt(d.emitting_s, 1)} s · peak ` +
    `${fmt(d.peak_j_cm2, 0)} J/cm² · here ${fmt(d.at_spot_j_cm2, 0)} J/cm²` +
    (d.max_fluence_j_cm2 ? ` · limit ${fmt(d.max_fluence_j_cm2, 0)}` : "") +
    (d.limit_reached ? " — LIMIT REACHED here" : "") +
    (d.unplaced ? " — spot not placed on the map: no emission under the limit" : ""));
  setTitle(box, d.problem || "");
  if (!formFilled) {
    formFilled = true;
    $("in-power").value = d.power_w;
    $("in-spot").value = d.spot_diameter_mm;
    $("in-limit").value = d.max_fluence_j_cm2 === null ? "" : d.max_fluence_j_cm2;
  }
  const show = $("chk-dose").checked && d.energy_j > 0;
  const used = camerasOfMode();
  const key = [d.energy_j, d.power_w, d.spot_diameter_mm, d.max_fluence_j_cm2,
               used.join()].join("/");
  for (const cam of CAMERAS) panes[cam].dose.hidden = !(show && used.includes(cam));
  if (show && key !== shownKey && now - lastFetch >= REFRESH_MS) {
    shownKey = key;
    lastFetch = now;
    for (const cam of used) loadOverlay(cam, d.energy_j);
  }
}

/** Fetch the heat map of `cam` and swap it in once decoded, so the shown one never blinks
 * out while the next loads; `data-energy` says which dose the shown one is. */
async function loadOverlay(cam, energy) {
  const img = panes[cam].dose;
  try {
    const res = await fetch(`/api/dose/overlay/${cam}.png`, {
      cache: "no-store",
      headers: { Authorization: "Bearer " + S.token, "X-Client-Id": S.clientId },
    });
    if (!res.ok) return;  // 409 without lengths: the readout says why
    const url = URL.createObjectURL(await res.blob());
    const next = new Image();
    next.src = url;
    await next.decode();
    const old = img.dataset.url;
    img.src = url;
    img.dataset.url = url;
    img.dataset.energy = String(energy);
    if (old) URL.revokeObjectURL(old);
  } catch (_) { /* the next refresh tries again */ }
}

async function apply() {
  const limitText = $("in-limit").value.trim();
  const body = { power_w: Number($("in-power").value),
                 spot_diameter_mm: Number($("in-spot").value),
                 max_fluence_j_cm2: limitText === "" ? null : Number(limitText) };
  try {
    await send("dose_set", body);
    shownKey = null;
  } catch (e) {
    showError("Dose settings refused: " + e.message);
  }
}

export function wireDose() {
  $("btn-dose-apply").addEventListener("click", apply);
  $("btn-dose-clear").addEventListener("click", async () => {
    try {
      await send("dose_clear");
      shownKey = null;
    } catch (e) {
      showError("Clearing the dose map refused: " + e.message);
    }
  });
  $("chk-dose").addEventListener("change", () => { shownKey = null; });
}
