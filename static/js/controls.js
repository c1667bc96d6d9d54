/* Status line, emission indicator, fault / watching banners and the control panel: what
 * telemetry shows, and the wiring of buttons, inputs and keys to the commands. */
import { CAMERAS, LASER_TEXT, READOUT_MIN_MS, S, watching } from "./state.js";
import { $, panes, setData, setText, setTitle } from "./dom.js";
import { showError } from "./api.js";
import { renderZoneList, startZone, cancelZone, closeZone } from "./zones.js";
import { onVisibilityChange, releaseFire, renderFireButton, renderPresenceHealth,
         setFire } from "./presence.js";
import * as cmd from "./commands.js";
import { setConn, dropWs } from "./telemetry.js";
import { updateStreams } from "./streams.js";

function fmt(x, digits) {
  return typeof x === "number" && isFinite(x) ? x.toFixed(digits) : "–";
}

let figuresAt = -Infinity;

export function renderStatus() {
  const t = S.tel;
  if (S.wsState === "open" && t && performance.now() - S.telWall > 1500) setConn("stale");
  else if (S.wsState === "stale" && t && performance.now() - S.telWall < 1500) setConn("open");
  renderPresenceHealth();
  if (!t) return;
  const servo = $("st-servo");
  if (servo.dataset.state !== t.servo) {
    servo.dataset.state = t.servo;
    servo.textContent = t.servo.replace("_", " ");
  }
  setText($("st-mode"), t.mode);
  setText($("st-goals"), String(t.pending_goals ?? 0));
  // The figures that change with every record (~40 Hz): see READOUT_MIN_MS.
  const now = performance.now();
  if (now - figuresAt >= READOUT_MIN_MS) {
    figuresAt = now;
    setText($("st-error"), fmt(t.error_px, 2));
    setText($("st-loop"), fmt(t.loop_hz, 0));
    setText($("st-fps"), fmt(t.fps, 1));
    renderCameraHealth(t.cameras || {});
    renderCalibrationHealth(t.calibration_health);
  }
  const warnEl = $("warnings");
  const warnings = t.warnings || [];
  const key = warnings.join("\n");
  if (warnEl.dataset.key !== key) {
    warnEl.dataset.key = key;
    warnEl.replaceChildren(...warnings.map((w) => {
      const s = document.createElement("span");
      s.className = "warning";
      s.textContent = "⚠ " + w;
      s.title = w;
      return s;
    }));
  }
}

/** The running calibration check: residual, and the fix when it drifted. */
function renderCalibrationHealth(h) {
  const el = document.getElementById("calibration-health");
  if (!el || !h) return;
  const r = h.residual_px === null ? "–" : fmt(h.residual_px, 2);
  const text = h.ok ? `calib ${r} px` : `CALIBRATION DRIFTED ${r} px`;
  setText(el, text);
  setData(el, "state", h.ok ? "ok" : "drifted");
  setTitle(el, (h.ok ? h.message : h.hint) || "");
}

/** Per camera: dropped and late frames, pair skew, frame age (from the bench's pairing). */
function renderCameraHealth(cameras) {
  for (const [cam, h] of Object.entries(cameras)) {
    const el = document.getElementById(`camhealth-${cam}`);
    if (!el) continue;
    const text = `dropped ${h.dropped} · late ${h.late} · skew ${fmt(h.skew_ms, 1)} ms · ` +
      `age ${h.age_ms === null ? "–" : fmt(h.age_ms, 0)} ms`;
    setText(el, text);
    setData(el, "state", h.dropped > 0 || h.late > 0 ? "warn" : "ok");
    renderSpotExposure(cam, h.spot);
  }
}

/** The exposure advice of a camera's spot ("spot saturated 62 %", "spot too dim 0.12"). */
function renderSpotExposure(cam, spot) {
  const el = document.getElementById(`spotexp-${cam}`);
  if (!el) return;
  const advice = spot ? spot.advice : null;
  let text = "";
  if (advice === "saturated") text = `spot saturated ${fmt(100 * spot.saturation, 0)} %`;
  else if (advice === "too_dim") text = `spot too dim: contrast ${fmt(spot.contrast, 2)}`;
  setText(el, text);
  setData(el, "advice", advice || "none");
  if (el.hidden !== !advice) el.hidden = !advice;
}

/** Laser indicator, fault banner, control (watching) banner, zone list: from telemetry. */
export function renderSafety(t) {
  const laser = t.laser || "unknown";
  const ind = $("laser-indicator");
  if (ind.dataset.state !== laser) ind.dataset.state = laser;
  const stateText = LASER_TEXT[laser] || String(laser).toUpperCase();
  if ($("laser-state").textContent !== stateText) $("laser-state").textContent = stateText;
  let detail;
  const cond = t.fire_conditions || {};
  if (laser === "emitting") {
    detail = "treatment laser ON";
  } else if (laser === "ready") {
    const unmet = Object.keys(cond).filter((k) => !cond[k]);
    detail = unmet.length ? "waiting for: " + unmet.join(", ") : "all fire conditions met";
  } else if (t.faults && t.faults.length) {
    detail = "treatment laser off — reset the latched fault, then ARM";
  } else {
    detail = "treatment laser off — ARM to make it ready";
  }
  const det = $("laser-detail");
  if (det.textContent !== detail) det.textContent = detail;

  renderFireButton();

  // Latched faults and stop.
  const faults = t.fault_list || (t.faults || []).map((code) => ({ code, message: "" }));
  const fkey = JSON.stringify(faults.map((f) => [f.code, f.message]));
  if (fkey !== S.faultsKey) {
    S.faultsKey = fkey;
    const list = $("fault-list");
    list.replaceChildren(...faults.map((f) => {
      const li = document.createElement("li");
      const code = document.createElement("code");
      code.textContent = f.code;
      li.append(code, document.createTextNode(f.message ? ": " + f.message : ""));
      return li;
    }));
    $("fault-banner").hidden = faults.length === 0;
    $("btn-recover").hidden = !faults.some((f) => f.code === "spot_lost");
  }

  // Control lease.
  const holder = t.control && t.control.holder;
  const watch = watching();
  const wb = $("watch-banner");
  if (wb.hidden === watch) wb.hidden = !watch;
  if (watch && $("watch-holder").textContent !== holder) $("watch-holder").textContent = holder;

  renderZoneList(t.zones || []);
}

/** After a config change, telemetry produced before it still carries the old value: do
 * not let it flip the controls back until the new value shows up (or 3 s have passed). */
export function settled(key, value) {
  const p = S.pendingCfg[key];
  if (!p) return true;
  if (p.value === value || performance.now() > p.until) {
    delete S.pendingCfg[key];
    return true;
  }
  return false;
}

export function syncControls(t) {
  const active = document.activeElement;
  const law = $("sel-law"), gain = $("in-gain"), mode = $("sel-mode");
  if (t.law && active !== law && law.value !== t.law && settled("law", t.law)) {
    law.value = t.law;
  }
  if (typeof t.gain === "number" && active !== gain && Number(gain.value) !== t.gain &&
      settled("gain", t.gain)) {
    gain.value = String(t.gain);
  }
  if (t.mode && active !== mode && mode.value !== t.mode && settled("mode", t.mode)) {
    mode.value = t.mode;
  }
}

export function applyConfig(cfg) {
  if (!cfg) return;
  if (cfg.law) $("sel-law").value = cfg.law;
  if (typeof cfg.gain === "number") $("in-gain").value = String(cfg.gain);
  if (cfg.mode) { $("sel-mode").value = cfg.mode; setMode(cfg.mode); }
}

export function setMode(mode) {
  S.mode = mode;
  const mono = mode === "mono";
  panes.right.pane.hidden = mono;
  $("panes").classList.toggle("mono", mono);
  $("plot-right-box").hidden = mono;
  updateStreams();
}

export function updateButtons() {
  $("btn-finish-path").disabled = !(S.clickPath && S.clickPath.points.length >= 2);
  $("btn-visit").disabled = !(S.targetList && S.targetList.points.length >= 1);
  $("btn-follow").disabled = !S.preview;
  const info = $("path-info");
  if (S.preview) {
    const r = S.preview.result;
    info.textContent = `Preview: ${r.length_px.toFixed(0)} px, ${r.duration_s.toFixed(1)} s ` +
                       `at ${r.speed_px_s.toFixed(0)} px/s.` +
                       (S.autostart ? "" : " Press Follow path.");
  } else if (S.active) {
    info.textContent = S.tel && S.tel.servo === "converged"
      ? "Path followed: the spot is at its end." : "Following the path…";
  } else if (S.clickPath) {
    info.textContent = `${S.clickPath.points.length} point(s) in the ${S.clickPath.camera} image.`;
  } else if (S.targetList) {
    info.textContent = `${S.targetList.points.length} target(s) in the ${S.targetList.camera} image.`;
  } else {
    info.textContent = "No path.";
  }
}

function typing(el) {
  return el && (el.tagName === "INPUT" || el.tagName === "SELECT" || el.tagName === "TEXTAREA");
}

/** Wire the buttons, inputs and keys; `reboot(token)` restarts with a pasted token. */
export function wireControls(reboot) {
  $("btn-estop").addEventListener("click", cmd.emergencyStop);
  $("btn-arm").addEventListener("click", cmd.arm);
  $("btn-disarm").addEventListener("click", cmd.disarm);
  $("btn-reset").addEventListener("click", cmd.resetFaults);
  $("btn-recover").addEventListener("click", () => cmd.command("Recover mirror", "recover"));
  $("btn-zone-draw").addEventListener("click", () => (S.zoneMode ? cancelZone() : startZone()));
  $("btn-zones-clear").addEventListener("click", () => cmd.command("Delete all zones", "zones_clear"));

  // Hold to fire: pressed only while the pointer is down on the button.
  const fireBtn = $("btn-fire");
  fireBtn.addEventListener("pointerdown", (e) => {
    if (e.pointerType === "mouse" && e.button !== 0) return;
    e.preventDefault(); // no focus, no text selection, no emulated mouse events
    setFire("pointer", true);
  });
  for (const type of ["pointerup", "pointerleave", "pointercancel", "lostpointercapture"]) {
    fireBtn.addEventListener(type, () => setFire("pointer", false));
  }
  fireBtn.addEventListener("contextmenu", (e) => e.preventDefault()); // touch long-press
  window.addEventListener("pointerup", () => setFire("pointer", false));
  window.addEventListener("blur", releaseFire);
  document.addEventListener("visibilitychange", onVisibilityChange);
  window.addEventListener("pagehide", releaseFire);

  $("btn-start").addEventListener("click", () => cmd.command("Start servo", "servo_start"));
  $("btn-stop-servo").addEventListener("click", () => cmd.command("Stop servo", "servo_stop"));
  $("btn-undo").addEventListener("click", cmd.undo);
  $("btn-clear").addEventListener("click", cmd.clearAll);
  $("btn-follow").addEventListener("click", cmd.followPreview);
  $("btn-visit").addEventListener("click", cmd.visitTargets);
  $("btn-finish-path").addEventListener("click", () => {
    const cp = S.clickPath;
    if (!cp || cp.points.length < 2) return;
    S.clickPath = null;
    cmd.previewPath(cp.camera, cp.points);
  });
  $("last-error-dismiss").addEventListener("click", () => {
    $("last-error").hidden = true;
    S.lastError = null;
  });

  $("sel-mode").addEventListener("change", (e) => {
    cmd.clearLocal();
    cmd.patchConfig("Mode", { mode: e.target.value });
  });
  $("sel-law").addEventListener("change", (e) => cmd.patchConfig("Control law", { law: e.target.value }));
  $("in-gain").addEventListener("change", (e) => {
    const g = Number(e.target.value);
    if (!(g > 0)) { showError("Gain: must be a positive number"); return; }
    cmd.patchConfig("Gain", { gain: g });
  });
  $("in-speed").addEventListener("change", (e) => {
    const v = Number(e.target.value);
    if (!(v > 0 && v <= 2000)) showError("Path speed: must be in (0, 2000] px/s");
  });
  for (const r of document.querySelectorAll('input[name="tool"]')) {
    r.addEventListener("change", () => {
      if (!r.checked) return;
      S.tool = r.value;
      S.clickPath = null;
      S.targetList = null;
      updateButtons();
    });
  }
  $("chk-correct").addEventListener("change", (e) => { S.correct = e.target.checked; });
  $("chk-autostart").addEventListener("change", (e) => { S.autostart = e.target.checked; updateButtons(); });

  $("token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const t = $("token-input").value.trim();
    if (!t) return;
    $("token-input").value = "";
    for (const cam of CAMERAS) delete panes[cam].img.dataset.live;
    dropWs();
    reboot(t);
  });

  document.addEventListener("keydown", (e) => {
    if (e.code === "KeyF" && !e.ctrlKey && !e.metaKey && !e.altKey &&
        !typing(document.activeElement)) {
      e.preventDefault();
      if (!e.repeat) setFire("key", true);
      return;
    }
    if (e.key === "Enter" && S.zoneMode && !typing(document.activeElement)) {
      e.preventDefault();
      closeZone();
      return;
    }
    if (e.code === "Space" && !typing(document.activeElement)) {
      e.preventDefault();
      if (!e.repeat) cmd.emergencyStop();
    } else if ((e.ctrlKey || e.metaKey) && e.key === "z" && !typing(document.activeElement)) {
      e.preventDefault();
      cmd.undo();
    } else if (e.key === "Escape") {
      S.drawing = null;
      S.clickPath = null;
      S.targetList = null;
      cancelZone();
      updateButtons();
    }
  });
  document.addEventListener("keyup", (e) => {
    if (e.code === "KeyF") setFire("key", false);
    if (e.code === "Space" && !typing(document.activeElement)) e.preventDefault();
  });
}
