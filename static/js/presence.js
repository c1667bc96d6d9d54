/* Operator presence, the page side: hold-to-fire inputs and the presence worker.
 *
 * Heartbeats are sent by presence.worker.js (its rules are in its header), over its own
 * WebSocket. This module tells it every press and release at once, the page's visibility,
 * and that the page's main thread is alive (every 100 ms: a frozen page cannot keep the
 * laser emitting); it shows the worker's statistics (link health next to the emission
 * indicator) and releases the press when the worker ends it.
 */
import { READOUT_MIN_MS, S, watching } from "./state.js";
import { $ } from "./dom.js";

const ALIVE_MS = 100;
const STATS_STALE_MS = 400;  // no stats from the worker this long: the link is lost
const HEALTH_AMBER_MS = 200;

let worker = null;
let aliveTimer = null;

export function pageVisible() {
  return document.visibilityState === "visible";
}

export function fireWanted() {
  return S.fire.pointer || S.fire.key;
}

function post(msg) {
  if (worker) worker.postMessage(msg);
}

/** Where the heartbeats go: the loop process's own presence socket when the console has
 * one (`--loop-process`: `presence_port` in /api/info, so that the web server is not in the
 * heartbeats' path), else the web server's /ws with role=presence. */
function presenceUrl() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const auth = `token=${encodeURIComponent(S.token)}&client=${encodeURIComponent(S.clientId)}`;
  const port = S.info && S.info.presence_port;
  if (port) return `${proto}//${location.hostname}:${port}/presence?${auth}`;
  return `${proto}//${location.host}/ws?${auth}&role=presence`;
}

/** Start (or, with a new token, restart the connection of) the presence worker. */
export function startPresence() {
  if (!worker) {
    worker = new Worker(new URL("./presence.worker.js", import.meta.url), { type: "module" });
    S.hb.worker = "running";
    worker.onmessage = (ev) => onWorkerMessage(ev.data || {});
    worker.onerror = (ev) => {
      S.hb.worker = "error";
      S.hb.lastError = "presence worker: " + (ev.message || "error");
      releaseFire();
    };
  }
  post({ type: "start", url: presenceUrl(), visible: pageVisible() });
  if (aliveTimer === null) aliveTimer = setInterval(() => post({ type: "alive" }), ALIVE_MS);
}

/** For the tests: kill the worker (its heartbeats stop, its socket closes). */
export function terminatePresenceWorker() {
  if (!worker) return false;
  worker.terminate();
  worker = null;
  S.hb.worker = "terminated";
  S.hb.socket = "closed";
  releaseFire();
  return true;
}

export function resetHeartbeatStats() {
  S.hb.maxGapMs = 0;
  S.hb.longGaps = [];
  S.hb.lastGapMs = null;
  post({ type: "resetStats" });
}

const gapReports = new Map();
let gapReportId = 0;

/** The gaps between the heartbeats the worker sent since the stats were reset:
 * Promise of {n, p50, p99, max} (ms). */
export function heartbeatGaps() {
  if (!worker) return Promise.resolve(null);
  const id = ++gapReportId;
  return new Promise((resolve) => {
    gapReports.set(id, resolve);
    post({ type: "gapReport", id });
    setTimeout(() => { if (gapReports.delete(id)) resolve(null); }, 2000);
  });
}

function onWorkerMessage(m) {
  if (m.type === "gapReport") {
    const resolve = gapReports.get(m.id);
    if (resolve) { gapReports.delete(m.id); resolve({ n: m.n, p50: m.p50, p99: m.p99, max: m.max }); }
  } else if (m.type === "stats") {
    const hb = S.hb;
    hb.sent = m.sent;
    hb.refused = m.refused;
    hb.lastError = m.lastError;
    hb.lastGapMs = m.lastGapMs;
    hb.maxGapMs = m.maxGapMs;
    hb.longGaps = m.longGaps;
    hb.socket = m.socket;
    hb.endpoint = m.endpoint;
    hb.fireSent = m.fireSent;
    hb.statsAt = performance.now();
    if (m.socket !== "open" && fireWanted()) releaseFire();
  } else if (m.type === "fireEnded") {
    // The worker let go (refused, link closed, page too slow): a new press is needed.
    if (fireWanted()) releaseFire();
  }
}

/** The presence link as shown: "ok" | "slow" | "lost", with the last gap. */
export function presenceHealth() {
  const hb = S.hb;
  if (!worker || hb.socket !== "open") return { state: "lost", gapMs: hb.lastGapMs };
  if (pageVisible() && performance.now() - hb.statsAt > STATS_STALE_MS) {
    return { state: "lost", gapMs: performance.now() - hb.statsAt };
  }
  if (hb.lastGapMs !== null && hb.lastGapMs > HEALTH_AMBER_MS) {
    return { state: "slow", gapMs: hb.lastGapMs };
  }
  return { state: "ok", gapMs: hb.lastGapMs };
}

let healthAt = -Infinity;

export function renderPresenceHealth() {
  const el = $("heartbeat-health");
  if (!el) return;
  const h = presenceHealth();
  let text;
  if (!pageVisible()) text = "link paused (page hidden)";
  else if (h.state === "lost") text = S.hb.worker === "terminated" ? "link stopped" : "link lost";
  else text = h.gapMs === null ? "link …" : `link ${Math.round(h.gapMs)} ms`;
  const now = performance.now();
  // A change of state shows at once; the gap's figure (new with every heartbeat) at most
  // every READOUT_MIN_MS.
  if (el.dataset.state !== h.state || (text !== el.textContent &&
                                       now - healthAt >= READOUT_MIN_MS)) {
    el.dataset.state = h.state;
    el.textContent = text;
    healthAt = now;
  }
}

/** Whether this page may fire now: laser READY or EMITTING, no one else in control, both
 * links up, the page visible. */
export function fireAllowed() {
  const t = S.tel;
  return !!t && (t.laser === "ready" || t.laser === "emitting") && !watching() &&
         S.wsState === "open" && S.hb.socket === "open" && pageVisible();
}

export function renderFireButton() {
  const btn = $("btn-fire");
  const allowed = fireAllowed();
  if (btn.disabled === allowed) btn.disabled = !allowed;
  btn.classList.toggle("pressed", fireWanted());
}

export function setFire(source, on) {
  if (on && !fireAllowed()) return;
  const before = fireWanted();
  S.fire[source] = on;
  if (fireWanted() !== before) {
    post({ type: "fire", on: fireWanted() }); // the worker sends a heartbeat at once
    renderFireButton();
  }
}

export function releaseFire() {
  const before = fireWanted();
  S.fire.pointer = false;
  S.fire.key = false;
  if (before) post({ type: "fire", on: false });
  renderFireButton();
}

export function onVisibilityChange() {
  if (!pageVisible()) releaseFire(); // fire=false at once, then the worker pauses
  post({ type: "visible", visible: pageVisible() });
}
