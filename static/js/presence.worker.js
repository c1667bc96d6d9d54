/* Operator presence: the heartbeat sender (a dedicated module Web Worker).
 *
 * This file is the safety-relevant part of the page; it is meant to be reviewed on its own.
 * The console drops the treatment laser to STANDBY 300 ms after the last heartbeat of the
 * control holder, and emits only while the last heartbeat said fire=true (and every other
 * fire condition holds: the servo loop decides, the page only asks).
 *
 * Rules:
 *  1. Own connection: the worker opens its own WebSocket (the URL the page gives it:
 *     /ws?token=…&client=<the page's client id>&role=presence, or the loop process's
 *     presence socket, ws://<host>:<presence_port>/presence?token=…&client=…) and sends
 *     {"type": "heartbeat", "fire": bool, "id": "hb-N"} every 100 ms from its own timer
 *     (worker timers are not delayed by the page's rendering or layout). It reconnects with
 *     a backoff (250 ms doubling to 2 s) when the socket closes.
 *  2. Fire follows the page at once: {type: "fire", on} from the page (every press and
 *     release) sends a heartbeat immediately when the fire value changes.
 *  3. Hidden page, no presence: {type: "visible", visible: false} sends one fire=false at
 *     once and then no heartbeat at all while hidden, so that the console sees the
 *     operator's presence lapse; visible again resumes at once.
 *  4. A frozen page cannot keep the laser emitting: fire=true is sent only while the page's
 *     last {type: "alive"} or {type: "fire"} message is less than 300 ms old. When it is
 *     older, fire falls back to false (laser READY) and stays false until the page sends a
 *     new press; plain presence (fire=false heartbeats) continues, because the worker alone
 *     keeps the surgeon's presence while the page renders slowly.
 *  5. A closed socket or a refused fire heartbeat ends the press: fire is false until a new
 *     press (the page is told, and releases its button).
 *  6. Telemetry that the server pushes on this socket is ignored (role=presence sockets get
 *     none once the server knows the role); only replies to heartbeats are read.
 *
 * Messages to the page: {type: "stats", …} after every heartbeat sent or reply received
 * (sent, refused, lastError, lastGapMs, maxGapMs, longGaps, socket, endpoint: the socket's
 * URL without its query, fireSent) and
 * {type: "fireEnded", reason} when rule 4 or 5 ended a press; {type: "gapReport", n, p50, p99,
 * max} (ms, the gaps between the heartbeats it sent) when the page asks.
 */

const HEARTBEAT_MS = 100;
const ALIVE_MAX_MS = 300;     // rule 4
const LONG_GAP_MS = 250;      // gaps longer than this are listed in longGaps
const RETRY_MIN_MS = 250;
const RETRY_MAX_MS = 2000;

let url = null;               // the WebSocket URL (set by the page's "start")
let ws = null;
let retryMs = RETRY_MIN_MS;
let retryTimer = null;
let fireWanted = false;       // the page's hold-to-fire, as last told
let visible = true;
let lastPageMsg = -Infinity;  // performance.now() of the page's last alive / fire message
let fireSent = false;
const GAPS_KEPT = 2000;      // the last gaps, for the percentiles a test or benchmark asks for
let gaps = [];
const stats = { sent: 0, refused: 0, lastError: null, lastSent: 0, lastGapMs: null,
                maxGapMs: 0, longGaps: [], socket: "connecting" };

function now() { return performance.now(); }

function pageAlive() { return now() - lastPageMsg < ALIVE_MAX_MS; }

function postStats() {
  postMessage({ type: "stats", sent: stats.sent, refused: stats.refused,
                lastError: stats.lastError, lastGapMs: stats.lastGapMs,
                maxGapMs: stats.maxGapMs, longGaps: stats.longGaps.slice(),
                socket: stats.socket, endpoint: url ? url.split("?")[0] : null,
                fireSent, fireWanted });
}

function endPress(reason) {
  if (!fireWanted) return;
  fireWanted = false;
  postMessage({ type: "fireEnded", reason });
}

/** One heartbeat. `release`: the fire=false sent at once when hiding (rule 3). */
function beat(release = false) {
  if (!visible && !release) return;
  if (!ws || ws.readyState !== WebSocket.OPEN) return;
  if (fireWanted && !pageAlive()) endPress("page not responding (no alive message for " +
                                          `${Math.round(now() - lastPageMsg)} ms)`);
  const fire = fireWanted && visible && pageAlive();
  const t = now();
  if (stats.lastSent) {
    const gap = t - stats.lastSent;
    stats.lastGapMs = gap;
    gaps.push(gap);
    if (gaps.length > GAPS_KEPT) gaps = gaps.slice(-GAPS_KEPT);
    stats.maxGapMs = Math.max(stats.maxGapMs, gap);
    if (gap > LONG_GAP_MS) {
      stats.longGaps.push(Math.round(gap));
      if (stats.longGaps.length > 20) stats.longGaps.shift();
    }
  }
  stats.lastSent = t;
  stats.sent += 1;
  fireSent = fire;
  try {
    ws.send(JSON.stringify({ type: "heartbeat", fire, id: "hb-" + stats.sent }));
  } catch (_) { /* closing: onclose handles it */ }
  postStats();
}

function connect() {
  retryTimer = null;
  if (!url) return;
  if (ws && (ws.readyState === WebSocket.OPEN || ws.readyState === WebSocket.CONNECTING)) return;
  const sock = new WebSocket(url);
  ws = sock;
  stats.socket = "connecting";
  postStats();
  sock.onopen = () => {
    retryMs = RETRY_MIN_MS;
    stats.socket = "open";
    stats.lastSent = 0; // a gap across a reconnection is not a timer gap
    beat();
  };
  sock.onmessage = (ev) => {
    let msg;
    try { msg = JSON.parse(ev.data); } catch (_) { return; }
    if (!msg || msg.type !== "reply") return; // rule 6
    const id = String(msg.id ?? "");
    if (!id.startsWith("hb-")) return;
    if (msg.ok) {
      stats.lastError = null;
    } else {
      stats.refused += 1;
      stats.lastError = msg.error || `HTTP ${msg.status}`;
      // Refused (another client holds control, too many heartbeats): let go (rule 5).
      endPress("heartbeat refused: " + stats.lastError);
    }
    postStats();
  };
  sock.onclose = () => {
    if (ws !== sock) return;
    ws = null;
    stats.socket = "closed";
    endPress("presence link closed"); // rule 5
    postStats();
    if (url && retryTimer === null) {
      retryTimer = setTimeout(connect, retryMs);
      retryMs = Math.min(retryMs * 2, RETRY_MAX_MS);
    }
  };
}

onmessage = (ev) => {
  const m = ev.data || {};
  switch (m.type) {
    case "start":
      url = m.url;
      if (typeof m.visible === "boolean") visible = m.visible;
      lastPageMsg = now();
      if (ws) { const old = ws; ws = null; old.close(); }
      if (retryTimer !== null) { clearTimeout(retryTimer); retryTimer = null; }
      retryMs = RETRY_MIN_MS;
      connect();
      break;
    case "alive":
      lastPageMsg = now();
      break;
    case "fire": {
      lastPageMsg = now();
      const on = !!m.on && visible;
      if (on !== fireWanted) {
        fireWanted = on;
        beat(!on); // rule 2: at once, not at the next tick
      }
      break;
    }
    case "visible":
      if (!!m.visible === visible) break;
      visible = !!m.visible;
      if (!visible) {
        fireWanted = false;
        beat(true); // rule 3: one fire=false at once, then silence
      } else {
        lastPageMsg = now();
        stats.lastSent = 0; // the silence while hidden was on purpose: not a timer gap
        beat();
      }
      break;
    case "resetStats":
      stats.maxGapMs = 0;
      stats.longGaps = [];
      stats.lastSent = 0;
      stats.lastGapMs = null;
      gaps = [];
      postStats();
      break;
    case "gapReport": {
      const sorted = gaps.slice().sort((a, b) => a - b);
      const q = (f) => (sorted.length ? sorted[Math.min(sorted.length - 1,
                                                         Math.floor(f * sorted.length))] : null);
      postMessage({ type: "gapReport", id: m.id, n: sorted.length, p50: q(0.5), p99: q(0.99),
                    max: sorted.length ? sorted[sorted.length - 1] : null });
      break;
    }
    default:
      break;
  }
};

setInterval(() => beat(), HEARTBEAT_MS);
