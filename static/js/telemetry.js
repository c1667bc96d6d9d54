/* The telemetry WebSocket (/ws, ~40 Hz records) and the history the overlays and plots draw
 * from. It also carries the page's fallback STOP / DISARM when REST fails. Heartbeats do
 * not go over it: see presence.worker.js. */
import { HISTORY_S, S, watching } from "./state.js";
import { $ } from "./dom.js";
import { get, send } from "./api.js";
import { fireWanted, releaseFire, renderFireButton } from "./presence.js";
import { renderSafety, setMode, settled, syncControls, updateButtons } from "./controls.js";

// An open socket that carries no telemetry for this long is replaced by a new one: whatever
// silenced it (a stalled connection, a proxy, a server-side sender that ended), the page must
// not sit on a picture that no longer moves. The server says in its log why it went silent.
const SILENT_WS_MS = 4000;
let watchdog = null;

function checkSilentWs() {
  const ws = S.ws;
  if (!ws || ws.readyState !== WebSocket.OPEN) return;
  const last = Math.max(S.wsOpenedAt, S.tel ? S.telWall : 0);
  if (performance.now() - last < SILENT_WS_MS) return;
  S.wsRenewals += 1;
  console.warn(`no telemetry for ${SILENT_WS_MS} ms on an open socket: reconnecting`); // eslint-disable-line no-console
  // Let go of it now (its close handshake may wait on the same stall), then open a new one.
  ws.onmessage = null;
  ws.onclose = null;
  ws.close(4000, "no telemetry");
  socketLost();
  connectWs();
}

/** The telemetry socket is gone (closed, or given up on): no telemetry, no trustworthy
 * picture, so a fire press is let go. */
function socketLost() {
  S.ws = null;
  setConn("closed");
  releaseFire();
}

export function connectWs() {
  if (watchdog === null) watchdog = setInterval(checkSilentWs, 500);
  if (S.ws && (S.ws.readyState === WebSocket.OPEN || S.ws.readyState === WebSocket.CONNECTING)) return;
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${proto}//${location.host}/ws?token=${encodeURIComponent(S.token)}` +
                           `&client=${encodeURIComponent(S.clientId)}`);
  S.ws = ws;
  setConn("connecting");
  ws.onopen = () => {
    S.wsOpenedAt = performance.now();
    S.wsRetryMs = 500;
    setConn("open");
    renderFireButton();
    backfill();
  };
  ws.onmessage = (ev) => {
    let msg;
    try { msg = JSON.parse(ev.data); } catch (_) { return; }
    if (msg.type === "telemetry") onTelemetry(msg);
  };
  ws.onclose = (ev) => {
    if (S.ws !== ws) return;
    socketLost();
    if (ev.code === 1008) {
      // Token or origin refused: ask the REST API which one, it shows the banner.
      send("state").catch(() => {});
    }
    setTimeout(connectWs, S.wsRetryMs);
    S.wsRetryMs = Math.min(S.wsRetryMs * 2, 5000);
  };
}

/** Close the telemetry socket without reconnecting (a new token: boot() opens a new one). */
export function dropWs() {
  if (S.ws) { const ws = S.ws; S.ws = null; ws.close(); }
}

/** Send a command over the WebSocket (fallback when REST fails); false if not open. */
export function wsSend(type, id) {
  if (!S.ws || S.ws.readyState !== WebSocket.OPEN) return false;
  S.ws.send(JSON.stringify({ type, id }));
  return true;
}

async function backfill() {
  try {
    const data = await get("telemetry", "?max_records=400");
    const recs = (data && data.records) || [];
    const newest = S.hist.length ? S.hist[0].t : Infinity;
    const older = recs.filter((r) => r.t < newest);
    S.hist = older.concat(S.hist);
  } catch (_) { /* live telemetry is enough */ }
}

export function setConn(state) {
  S.wsState = state;
  const el = $("conn");
  el.dataset.state = state;
  el.textContent = { open: "live", connecting: "connecting", closed: "disconnected",
                     stale: "no telemetry" }[state] || state;
}

function onTelemetry(msg) {
  if (S.tel && msg.t < S.tel.t - 0.5) S.hist = []; // console restarted
  S.tel = msg;
  S.telWall = performance.now();
  S.hist.push(msg);
  const cut = msg.t - HISTORY_S;
  let k = 0;
  while (k < S.hist.length && S.hist[k].t < cut) k++;
  if (k) S.hist.splice(0, k);
  if (msg.mode && msg.mode !== S.mode && settled("mode", msg.mode)) setMode(msg.mode);
  if (S.visiting && msg.pending_goals === 0) S.visiting = null;
  if (S.active && msg.pending_goals === 0 && msg.servo !== "servoing") S.active = null;
  syncControls(msg);
  // Standby (disarmed, a fault, presence lost) ends a press: firing again needs a new one.
  if (msg.laser === "standby" && fireWanted()) releaseFire();
  if (watching() && fireWanted()) releaseFire();
  renderSafety(msg);
  if (S.active) updateButtons();
}
