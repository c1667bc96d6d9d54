/* Laser servo console: the page's entry point (plain ES modules, no build step, no external
 * resources). One concern per module:
 *
 *   state.js      constants and the page state S
 *   dom.js        element lookup, the camera panes
 *   geometry.js   pure helpers (image <-> client pixels, epipolar lines, polylines)
 *   protocol.js   the command table, generated from the server's (python -m app.protocol)
 *   api.js        HTTP client: token, send(name, body), error messages
 *   telemetry.js  the telemetry WebSocket and its history
 *   presence.js   hold-to-fire and the presence worker (presence.worker.js: the heartbeats)
 *   controls.js   status, emission indicator, banners, control panel wiring
 *   commands.js   what clicks and buttons do
 *   zones.js      no-fire zones
 *   pointer.js    pointer interaction on the panes
 *   overlay.js    the overlay canvases
 *   plots.js      the time plots
 *   streams.js    the live images and the fps they are displayed at
 *   view3d.js     the embedded 3D view (collapsible, lighter when software-rendered)
 *
 * - Telemetry arrives over the WebSocket /ws (~40 Hz); overlays and plots are redrawn every
 *   animation frame from the latest records.
 * - Commands go through the REST API (fetch with "Authorization: Bearer <token>" and
 *   "X-Client-Id: <this page's id>"); refused commands show the server's message ("detail").
 * - The page names itself with a client id made once per load ("page-" + 8 random
 *   characters): the X-Client-Id header on REST calls and ?client= on the WebSockets.
 * - Operator presence: heartbeats every 100 ms from a Web Worker over its own WebSocket (see
 *   presence.worker.js for its rules). The page only asks: the servo loop decides whether
 *   the laser emits.
 */
import { CAMERAS, S, TOKEN_KEY, camerasOfMode, watching } from "./state.js";
import { panes } from "./dom.js";
import * as geometry from "./geometry.js";
import { COMMAND_NAMES } from "./protocol.js";
import { get, hideAuthProblem, readToken, showAuthProblem, showError } from "./api.js";
import { connectWs } from "./telemetry.js";
import { fireWanted, heartbeatGaps, presenceHealth, renderFireButton, resetHeartbeatStats, startPresence,
         terminatePresenceWorker } from "./presence.js";
import { applyConfig, renderStatus, updateButtons, wireControls } from "./controls.js";
import { updateZoneInfo } from "./zones.js";
import { toImage, wirePointer } from "./pointer.js";
import { drawPane } from "./overlay.js";
import { drawPlots } from "./plots.js";
import { renderDose, wireDose } from "./dose.js";
import { measurePaneFps, paneFps, sampleStreams, updateStreams, wireStreams } from "./streams.js";
import { setCollapsed, setupView3d, view3dState, wireView3d } from "./view3d.js";

async function boot() {
  S.token = readToken();
  if (!S.token) {
    showAuthProblem(401, "missing token");
    return;
  }
  let info;
  try {
    info = await get("info");
  } catch (e) {
    if (e.status === 401 || e.status === 403) return; // banner shown
    showError("Cannot load the console info: " + e.message + " (retrying)");
    setTimeout(boot, 2000);
    return;
  }
  hideAuthProblem();
  S.info = info;
  S.F = info.F_left_right || null;
  for (const cam of CAMERAS) {
    if (info.cameras && info.cameras[cam]) S.size[cam] = info.cameras[cam];
  }
  setupView3d(info.viser_url);
  updateStreams();
  try {
    applyConfig(await get("config"));
  } catch (_) { /* telemetry will tell */ }
  connectWs();
  startPresence();
  if (!S.started) {
    S.started = true;
    requestAnimationFrame(frame);
  }
}

// Redraw the overlays only when something they show changed: new telemetry (~40 Hz) or an
// input event (cursor, drawing, keys); the plots at most every PLOT_MIN_MS. On a page
// without a GPU every redrawn canvas is rasterised and composited on the CPU.
const PLOT_MIN_MS = 40;
let inputDirty = true;
let drawnTel = null;
let plottedTel = null;
let plottedAt = 0;
for (const type of ["pointermove", "pointerdown", "pointerup", "keydown", "keyup", "click",
                    "change", "dblclick"]) {
  document.addEventListener(type, () => { inputDirty = true; }, { capture: true, passive: true });
}

function frame(now) {
  try {
    sampleStreams(now);
    renderStatus();
    renderFireButton();
    renderDose(now);
    // Every new record, not at a capped rate: the markers must be where the telemetry
    // says now (a target anchored to moving tissue moves ~1.5 px in 50 ms).
    if (inputDirty || S.tel !== drawnTel) {
      inputDirty = false;
      drawnTel = S.tel;
      for (const cam of camerasOfMode()) drawPane(cam);
    }
    if (S.tel !== plottedTel && now - plottedAt >= PLOT_MIN_MS) {
      plottedTel = S.tel;
      plottedAt = now;
      drawPlots();
    }
  } catch (e) {
    console.warn("redraw failed", e); // eslint-disable-line no-console
  }
  requestAnimationFrame(frame);
}

// -- test hooks ------------------------------------------------------------------------------

window.consoleDebug = {
  clientToImage: geometry.clientToImage,
  imageToClient: geometry.imageToClient,
  epipolarLine: geometry.epipolarLine,
  clipLine: geometry.clipLine,
  borderOf: geometry.borderOf,
  polylineLength: geometry.polylineLength,
  decimate: geometry.decimate,
  commandNames: COMMAND_NAMES,
  /** Image pixel -> client coordinates for the live pane of `camera`. */
  paneImageToClient(camera, u, v) {
    const c = panes[camera].canvas;
    return geometry.imageToClient(u, v, c.getBoundingClientRect(), geometry.borderOf(c),
                                  S.size[camera]);
  },
  paneClientToImage(camera, x, y) { return toImage(camera, x, y); },
  state() {
    const hb = S.hb;
    return {
      mode: S.mode, tool: S.tool, wsState: S.wsState, wsRenewals: S.wsRenewals,
      hasInfo: !!S.info,
      preview: S.preview ? { camera: S.preview.camera, result: S.preview.result,
                             pattern: S.preview.pattern || null } : null,
      active: S.active, clickPath: S.clickPath, targetList: S.targetList,
      lastError: S.lastError, authProblem: S.authProblem,
      telemetry: S.tel, historyLength: S.hist.length,
      clientId: S.clientId,
      laser: S.tel ? S.tel.laser : null,
      control: S.tel ? S.tel.control : null,
      watching: watching(),
      fire: fireWanted(), fireSent: hb.fireSent,
      heartbeats: { sent: hb.sent, refused: hb.refused, lastError: hb.lastError,
                    lastGapMs: hb.lastGapMs, maxGapMs: hb.maxGapMs,
                    longGaps: hb.longGaps.slice(), socket: hb.socket,
                    endpoint: hb.endpoint, worker: hb.worker,
                    health: presenceHealth().state },
      paneFps: paneFps(),
      plotFrames: S.plotFrames,
      view3d: view3dState(),
      zoneMode: S.zoneMode, zoneDraft: S.zoneDraft,
      dose: Object.fromEntries(CAMERAS.map((c) => [c, {
        shown: !panes[c].dose.hidden, energy: panes[c].dose.dataset.energy || null,
        loaded: panes[c].dose.complete && panes[c].dose.naturalWidth > 0 }])),
    };
  },
  /** Forget the heartbeat gaps seen so far (tests measure a window). */
  resetHeartbeatStats,
  /** Promise of the worker's heartbeat gap percentiles {n, p50, p99, max} (ms). */
  heartbeatGaps,
  /** Promise of the panes' displayed fps over `seconds` {left, right, seconds}; the result
   * is also state().paneFps afterwards. */
  measurePaneFps,
  /** Kill the presence worker (tests: its heartbeats stop). */
  terminatePresenceWorker,
  setView3dCollapsed: setCollapsed,
};

wireStreams();
wireDose();
wirePointer();
wireView3d();
wireControls((token) => {
  try { sessionStorage.setItem(TOKEN_KEY, token); } catch (_) { /* ignore */ }
  S.token = token;
  boot();
});
updateButtons();
updateZoneInfo();
boot();
