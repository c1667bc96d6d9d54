/* The page's state: constants and the one mutable state object S that the other modules
 * read and write. No behaviour here. */

export const TOKEN_KEY = "laserConsoleToken";
export const VIEW3D_KEY = "laserConsole3dCollapsed";
export const CAMERAS = ["left", "right"];
export const DRAG_THRESHOLD_PX = 6; // image px: a press that moves farther draws a path
export const TRAIL_S = 2.0;
export const PLOT_WINDOW_S = 5.0;
export const HISTORY_S = 6.0;
export const MAX_SENT_POINTS = 1500;
export const ZONE_MIN_VERTEX_PX = 3; // image px: a click this close to the last vertex is ignored
// Read-outs that change with every telemetry record or heartbeat (figures, the link's gap)
// are rewritten at most this often: a person reads them, and each new text costs a layout.
export const READOUT_MIN_MS = 250;
export const LASER_TEXT = { standby: "STANDBY", ready: "READY", emitting: "EMITTING" };

export const COLORS = {
  spot: "#39ff88",
  target: "#ff4df0",
  trail: "#ffd24a",
  path: "#4fb3ff",
  preview: "#9fd6ff",
  draft: "#ffffff",
  epipolar: "rgba(240, 240, 240, 0.75)",
  queued: "#ff9f43",
  zone: "#ff3b3b",
  zoneFill: "rgba(255, 40, 40, 0.16)",
  zoneHatch: "rgba(255, 70, 70, 0.55)",
  x: "#ff6b6b",
  y: "#4fd1ff",
  z: "#c9a0ff",
};

/** A client id for this page load: "page-" + 8 random characters of [a-z0-9]. */
export function makeClientId() {
  const chars = "abcdefghijklmnopqrstuvwxyz0123456789";
  const bytes = new Uint8Array(8);
  if (window.crypto && crypto.getRandomValues) crypto.getRandomValues(bytes);
  else for (let i = 0; i < 8; i++) bytes[i] = Math.floor(Math.random() * 256);
  return "page-" + Array.from(bytes, (b) => chars[b % chars.length]).join("");
}

export const S = {
  token: null,
  clientId: makeClientId(),
  fire: { pointer: false, key: false }, // hold-to-fire inputs currently held
  // Presence (fed by the worker's stats, see presence.js)
  hb: { sent: 0, refused: 0, lastError: null, lastGapMs: null, maxGapMs: 0, longGaps: [],
        socket: "connecting", endpoint: null, fireSent: false, statsAt: 0,
        worker: "starting" },
  zoneMode: false,    // drawing a no-fire zone
  zoneDraft: null,    // {camera, points}
  zoneClosing: false, // its POST is on the way
  zonesKey: "",
  faultsKey: "",
  info: null,
  F: null,
  size: { left: { width: 640, height: 480 }, right: { width: 640, height: 480 } },
  mode: "stereo",
  tel: null,          // latest telemetry record
  telWall: 0,         // performance.now() of its arrival
  hist: [],           // recent telemetry records (sim time t)
  ws: null,
  wsState: "connecting",
  wsRetryMs: 500,
  wsOpenedAt: 0,      // performance.now() of the socket's open event
  wsRenewals: 0,      // sockets closed by the page for carrying no telemetry (SILENT_WS_MS)
  tool: "target",
  correct: false,
  autostart: false,
  drawing: null,      // {camera, pointerId, start, points, dragging, shift}
  clickPath: null,    // {camera, points}
  targetList: null,   // {camera, points}
  preview: null,      // {camera, points, speed, result}
  active: null,       // {camera, paths} path being followed
  visiting: null,     // {camera, targets: [{left, right}]}
  cursor: null,       // {camera, u, v}
  lastError: null,
  authProblem: null,
  pendingCfg: {},     // config key -> {value, until}: changed here, not yet in telemetry
  started: false,
  plotFrames: 0,      // plot redraws (the tests check that they keep coming)
};

export function camerasOfMode() {
  return S.mode === "mono" ? ["left"] : ["left", "right"];
}

/** Another client holds the control lease: this page only watches. */
export function watching() {
  const c = S.tel && S.tel.control;
  return !!(c && c.holder && c.holder !== S.clientId);
}

/** The access token: from ?token= (then kept in sessionStorage and removed from the
 * address bar), else the one this tab kept. Shared by every page of the console. */
export function readToken() {
  const params = new URLSearchParams(location.search);
  const fromUrl = params.get("token");
  if (fromUrl) {
    try { sessionStorage.setItem(TOKEN_KEY, fromUrl); } catch (_) { /* private mode */ }
    // Keep the token out of the address bar (screens in an OR are seen by many).
    params.delete("token");
    const q = params.toString();
    history.replaceState(null, "", location.pathname + (q ? "?" + q : "") + location.hash);
    return fromUrl;
  }
  try { return sessionStorage.getItem(TOKEN_KEY); } catch (_) { return null; }
}
