/* Laser servo console: the page logic (plain JS, no build step, no external resources).
 *
 * - Telemetry arrives over the WebSocket /ws (~40 Hz); overlays and plots are redrawn every
 *   animation frame from the latest records.
 * - Commands go through the REST API (fetch with "Authorization: Bearer <token>" and
 *   "X-Client-Id: <this page's id>"); refused commands show the server's message ("detail").
 * - The page names itself with a client id made once per load ("page-" + 8 random
 *   characters): the X-Client-Id header on REST calls and ?client= on the WebSocket.
 * - Operator presence: a heartbeat {"type": "heartbeat", "fire": bool} goes over the
 *   WebSocket every 100 ms while the page is open and visible (the console drops the
 *   treatment laser to STANDBY 300 ms after the last one). fire is true only while the
 *   HOLD TO FIRE button is pressed (mouse / touch) or the F key is held; release, blur,
 *   hiding the page or leaving the button send fire=false at once. The page only asks: the
 *   servo loop decides whether the laser emits.
 * - Image pixel convention: (0, 0) is the centre of the top-left pixel, so a pixel (u, v) is
 *   drawn on the 640x480 overlay canvas at (u + 0.5, v + 0.5).
 */
(function () {
  "use strict";

  const TOKEN_KEY = "laserConsoleToken";
  const CAMERAS = ["left", "right"];
  const DRAG_THRESHOLD_PX = 6; // image px: a press that moves farther draws a path
  const TRAIL_S = 2.0;
  const PLOT_WINDOW_S = 5.0;
  const HISTORY_S = 6.0;
  const MAX_SENT_POINTS = 1500;
  const HEARTBEAT_MS = 100;
  const ZONE_MIN_VERTEX_PX = 3; // image px: a click this close to the last vertex is ignored
  const LASER_TEXT = { standby: "STANDBY", ready: "READY", emitting: "EMITTING" };

  const COLORS = {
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

  // -- pure helpers (exposed on window.consoleDebug for the browser tests) -------------------

  /** Client (CSS px, viewport) coordinates -> image pixel (u, v).
   * rect: the element's getBoundingClientRect(); border: {left, top, right, bottom} CSS px;
   * size: {width, height} intrinsic image size. Pixel (0, 0) is the centre of the top-left
   * pixel, hence the -0.5. */
  function clientToImage(clientX, clientY, rect, border, size) {
    const cw = rect.width - border.left - border.right;
    const ch = rect.height - border.top - border.bottom;
    return {
      u: ((clientX - rect.left - border.left) * size.width) / cw - 0.5,
      v: ((clientY - rect.top - border.top) * size.height) / ch - 0.5,
    };
  }

  /** Inverse of clientToImage. */
  function imageToClient(u, v, rect, border, size) {
    const cw = rect.width - border.left - border.right;
    const ch = rect.height - border.top - border.bottom;
    return {
      x: rect.left + border.left + ((u + 0.5) * cw) / size.width,
      y: rect.top + border.top + ((v + 0.5) * ch) / size.height,
    };
  }

  function borderOf(el) {
    const cs = getComputedStyle(el);
    return {
      left: parseFloat(cs.borderLeftWidth) || 0,
      top: parseFloat(cs.borderTopWidth) || 0,
      right: parseFloat(cs.borderRightWidth) || 0,
      bottom: parseFloat(cs.borderBottomWidth) || 0,
    };
  }

  /** Epipolar line [a, b, c] (a u + b v + c = 0) in the other image of a pixel p in
   * `fromCamera`, with p_right^T F p_left = 0: left p -> F p (in right), right p -> F^T p. */
  function epipolarLine(F, fromCamera, p) {
    const x = [p[0], p[1], 1];
    const l = [0, 0, 0];
    for (let i = 0; i < 3; i++) {
      for (let j = 0; j < 3; j++) {
        l[i] += (fromCamera === "left" ? F[i][j] : F[j][i]) * x[j];
      }
    }
    return l;
  }

  /** Clip the line a u + b v + c = 0 to the image [-0.5, w - 0.5] x [-0.5, h - 0.5];
   * returns [[u0, v0], [u1, v1]] or null. */
  function clipLine(l, width, height) {
    const [a, b, c] = l;
    const u0 = -0.5, u1 = width - 0.5, v0 = -0.5, v1 = height - 0.5;
    const pts = [];
    const eps = 1e-9;
    if (Math.abs(b) > eps) {
      for (const u of [u0, u1]) {
        const v = -(a * u + c) / b;
        if (v >= v0 - eps && v <= v1 + eps) pts.push([u, v]);
      }
    }
    if (Math.abs(a) > eps) {
      for (const v of [v0, v1]) {
        const u = -(b * v + c) / a;
        if (u >= u0 - eps && u <= u1 + eps) pts.push([u, v]);
      }
    }
    if (pts.length < 2) return null;
    // The two farthest apart (corners can appear twice).
    let best = null, bestD = -1;
    for (let i = 0; i < pts.length; i++) {
      for (let j = i + 1; j < pts.length; j++) {
        const d = Math.hypot(pts[i][0] - pts[j][0], pts[i][1] - pts[j][1]);
        if (d > bestD) { bestD = d; best = [pts[i], pts[j]]; }
      }
    }
    return bestD > 0 ? best : null;
  }

  function polylineLength(points) {
    let s = 0;
    for (let i = 1; i < points.length; i++) {
      s += Math.hypot(points[i][0] - points[i - 1][0], points[i][1] - points[i - 1][1]);
    }
    return s;
  }

  /** At most `maxN` points, first and last kept. */
  function decimate(points, maxN) {
    if (points.length <= maxN) return points.slice();
    const out = [];
    const step = (points.length - 1) / (maxN - 1);
    for (let k = 0; k < maxN; k++) out.push(points[Math.round(k * step)]);
    return out;
  }

  /** A client id for this page load: "page-" + 8 random characters of [a-z0-9]. */
  function makeClientId() {
    const chars = "abcdefghijklmnopqrstuvwxyz0123456789";
    const bytes = new Uint8Array(8);
    if (window.crypto && crypto.getRandomValues) crypto.getRandomValues(bytes);
    else for (let i = 0; i < 8; i++) bytes[i] = Math.floor(Math.random() * 256);
    return "page-" + Array.from(bytes, (b) => chars[b % chars.length]).join("");
  }

  function errorMessage(status, data, statusText) {
    const d = data && data.detail;
    if (typeof d === "string") return d;
    if (Array.isArray(d)) {
      return d.map((e) => {
        const loc = Array.isArray(e.loc) ? e.loc.filter((x) => x !== "body").join(".") : "";
        return (loc ? loc + ": " : "") + (e.msg || JSON.stringify(e));
      }).join("; ");
    }
    return `HTTP ${status}${statusText ? " " + statusText : ""}`;
  }

  // -- state ------------------------------------------------------------------------------

  const S = {
    token: null,
    clientId: makeClientId(),
    fire: { pointer: false, key: false }, // hold-to-fire inputs currently held
    fireSent: false,    // fire value of the last heartbeat sent
    hb: { sent: 0, refused: 0, lastError: null, lastSent: 0, maxGapMs: 0, longGaps: [], timer: null },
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
  };

  const $ = (id) => document.getElementById(id);
  const panes = {};
  for (const cam of CAMERAS) {
    const pane = document.querySelector(`.pane[data-camera="${cam}"]`);
    panes[cam] = { pane, img: pane.querySelector("img"), canvas: pane.querySelector("canvas") };
    panes[cam].ctx = panes[cam].canvas.getContext("2d");
  }

  function camerasOfMode() {
    return S.mode === "mono" ? ["left"] : ["left", "right"];
  }

  // -- token & HTTP ---------------------------------------------------------------------------

  function readToken() {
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

  class ApiError extends Error {
    constructor(status, message) {
      super(message);
      this.status = status;
    }
  }

  async function api(method, path, body) {
    const headers = { "X-Client-Id": S.clientId };
    if (S.token) headers.Authorization = "Bearer " + S.token;
    if (body !== undefined) headers["Content-Type"] = "application/json";
    let res;
    try {
      res = await fetch(path, {
        method, headers, cache: "no-store",
        body: body === undefined ? undefined : JSON.stringify(body),
      });
    } catch (e) {
      throw new ApiError(0, "console not reachable (" + e.message + ")");
    }
    let data = null;
    try { data = await res.json(); } catch (_) { data = null; }
    if (!res.ok) {
      const msg = errorMessage(res.status, data, res.statusText);
      if (res.status === 401 || res.status === 403) showAuthProblem(res.status, msg);
      throw new ApiError(res.status, msg);
    }
    return data;
  }

  function showAuthProblem(status, msg) {
    let text;
    if (status === 401 || !S.token) {
      text = "No access token. Open the link printed by the console (http://…/?token=…) " +
             "or paste the token here.";
    } else {
      text = "Access token rejected (" + msg + "). Open the link printed by the console " +
             "or paste the right token.";
    }
    S.authProblem = text;
    $("auth-message").textContent = text;
    $("auth-banner").hidden = false;
  }

  function hideAuthProblem() {
    S.authProblem = null;
    $("auth-banner").hidden = true;
  }

  function showError(text) {
    const when = new Date().toLocaleTimeString();
    S.lastError = text;
    $("last-error-text").textContent = `${when} — ${text}`;
    $("last-error-text").title = text;
    $("last-error").hidden = false;
  }

  /** Run a command; show its refusal. Returns the result or undefined. */
  async function command(label, method, path, body) {
    try {
      return await api(method, path, body);
    } catch (e) {
      showError(`${label}: ${e.message}`);
      return undefined;
    }
  }

  // -- start-up ----------------------------------------------------------------------------

  async function boot() {
    S.token = readToken();
    if (!S.token) {
      showAuthProblem(401, "missing token");
      return;
    }
    let info;
    try {
      info = await api("GET", "/api/info");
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
    setupViser(info.viser_url);
    updateStreams();
    try {
      const cfg = await api("GET", "/api/config");
      applyConfig(cfg);
    } catch (_) { /* telemetry will tell */ }
    connectWs();
    if (!S.started) {
      S.started = true;
      requestAnimationFrame(frame);
    }
  }

  function setupViser(url) {
    const frameEl = $("viser"), link = $("viser-link");
    if (!url) {
      link.textContent = "(3D view not running)";
      link.removeAttribute("href");
      return;
    }
    // The server reports a loopback address; seen from another machine, use the page's host.
    try {
      const u = new URL(url);
      const loop = ["127.0.0.1", "localhost", "::1", "[::1]"];
      if (loop.includes(u.hostname) && !loop.includes(location.hostname)) {
        u.hostname = location.hostname;
        url = u.toString();
      }
    } catch (_) { /* keep as is */ }
    link.href = url;
    link.textContent = "open in a new tab ↗";
    if (frameEl.getAttribute("src") !== url) frameEl.src = url;
  }

  function streamUrl(cam) {
    return `/api/stream/${cam}?token=${encodeURIComponent(S.token)}`;
  }

  function updateStreams() {
    const used = camerasOfMode();
    for (const cam of CAMERAS) {
      const img = panes[cam].img;
      if (used.includes(cam) && S.token) {
        if (!img.dataset.live) {
          img.dataset.live = "1";
          img.src = streamUrl(cam);
        }
      } else if (img.dataset.live) {
        delete img.dataset.live;
        img.removeAttribute("src"); // closes the MJPEG connection
      }
    }
  }

  for (const cam of CAMERAS) {
    panes[cam].img.addEventListener("error", () => {
      const img = panes[cam].img;
      if (!img.dataset.live) return;
      // Stream dropped (console restarted?): reconnect shortly.
      setTimeout(() => {
        if (img.dataset.live) img.src = streamUrl(cam) + "&r=" + Date.now();
      }, 1000);
    });
  }

  // -- WebSocket telemetry ---------------------------------------------------------------------

  function connectWs() {
    if (S.ws && (S.ws.readyState === WebSocket.OPEN || S.ws.readyState === WebSocket.CONNECTING)) return;
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const ws = new WebSocket(`${proto}//${location.host}/ws?token=${encodeURIComponent(S.token)}` +
                             `&client=${encodeURIComponent(S.clientId)}`);
    S.ws = ws;
    setConn("connecting");
    ws.onopen = () => {
      S.wsRetryMs = 500;
      setConn("open");
      sendHeartbeat();
      backfill();
    };
    ws.onmessage = (ev) => {
      let msg;
      try { msg = JSON.parse(ev.data); } catch (_) { return; }
      if (msg.type === "telemetry") onTelemetry(msg);
      else if (msg.type === "reply") onReply(msg);
    };
    ws.onclose = (ev) => {
      if (S.ws !== ws) return;
      S.ws = null;
      setConn("closed");
      releaseFire(); // no link, no presence: the console drops the laser to standby
      if (ev.code === 1008) {
        // Token or origin refused: ask the REST API which one, it shows the banner.
        api("GET", "/api/state").catch(() => {});
      }
      setTimeout(connectWs, S.wsRetryMs);
      S.wsRetryMs = Math.min(S.wsRetryMs * 2, 5000);
    };
  }

  async function backfill() {
    try {
      const data = await api("GET", "/api/telemetry?max_records=400");
      const recs = (data && data.records) || [];
      const newest = S.hist.length ? S.hist[0].t : Infinity;
      const older = recs.filter((r) => r.t < newest);
      S.hist = older.concat(S.hist);
    } catch (_) { /* live telemetry is enough */ }
  }

  function setConn(state) {
    S.wsState = state;
    const el = $("conn");
    el.dataset.state = state;
    el.textContent = { open: "live", connecting: "connecting", closed: "disconnected",
                       stale: "no telemetry" }[state] || state;
  }

  // -- operator presence: heartbeats and hold-to-fire ---------------------------------------------

  function pageVisible() {
    return document.visibilityState === "visible";
  }

  function fireWanted() {
    return S.fire.pointer || S.fire.key;
  }

  /** One heartbeat over the WebSocket (fire = hold-to-fire held). Not while the page is
   * hidden, except `release`: the fire=false that goes out at once when firing ends. */
  function sendHeartbeat(release = false) {
    const ws = S.ws;
    if (!ws || ws.readyState !== WebSocket.OPEN) return;
    if (!pageVisible() && !release) return;
    const fire = fireWanted() && pageVisible();
    const now = performance.now();
    if (S.hb.lastSent) {
      const gap = now - S.hb.lastSent;
      S.hb.maxGapMs = Math.max(S.hb.maxGapMs, gap);
      if (gap > 250) S.hb.longGaps.push(Math.round(gap));
      if (S.hb.longGaps.length > 20) S.hb.longGaps.shift();
    }
    S.hb.lastSent = now;
    S.hb.sent += 1;
    S.fireSent = fire;
    try {
      ws.send(JSON.stringify({ type: "heartbeat", fire, id: "hb-" + S.hb.sent }));
    } catch (_) { /* closing: onclose handles it */ }
  }

  function startHeartbeats() {
    if (S.hb.timer === null) S.hb.timer = setInterval(() => sendHeartbeat(), HEARTBEAT_MS);
  }

  function onReply(msg) {
    const id = String(msg.id ?? "");
    if (id.startsWith("hb-")) {
      if (!msg.ok) {
        S.hb.refused += 1;
        S.hb.lastError = msg.error || `HTTP ${msg.status}`;
        // Refused fire (another client holds control, too many heartbeats): let go.
        if (fireWanted()) releaseFire();
      } else {
        S.hb.lastError = null;
      }
    }
  }

  /** Whether this page may fire now: laser READY or EMITTING, and no one else in control. */
  function fireAllowed() {
    const t = S.tel;
    return !!t && (t.laser === "ready" || t.laser === "emitting") && !watching() &&
           S.wsState === "open" && pageVisible();
  }

  function setFire(source, on) {
    if (on && !fireAllowed()) return;
    const before = fireWanted();
    S.fire[source] = on;
    if (fireWanted() !== before) {
      sendHeartbeat(!on); // at once, not at the next tick
      renderFireButton();
    }
  }

  function releaseFire() {
    const before = fireWanted();
    S.fire.pointer = false;
    S.fire.key = false;
    if (before) sendHeartbeat(true);
    renderFireButton();
  }

  function watching() {
    const c = S.tel && S.tel.control;
    return !!(c && c.holder && c.holder !== S.clientId);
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

  // -- status & controls ---------------------------------------------------------------------

  function fmt(x, digits) {
    return typeof x === "number" && isFinite(x) ? x.toFixed(digits) : "–";
  }

  function renderStatus() {
    const t = S.tel;
    if (S.wsState === "open" && t && performance.now() - S.telWall > 1500) setConn("stale");
    else if (S.wsState === "stale" && t && performance.now() - S.telWall < 1500) setConn("open");
    if (!t) return;
    const servo = $("st-servo");
    if (servo.dataset.state !== t.servo) {
      servo.dataset.state = t.servo;
      servo.textContent = t.servo.replace("_", " ");
    }
    $("st-mode").textContent = t.mode;
    $("st-error").textContent = fmt(t.error_px, 2);
    $("st-loop").textContent = fmt(t.loop_hz, 0);
    $("st-fps").textContent = fmt(t.fps, 1);
    $("st-goals").textContent = String(t.pending_goals ?? 0);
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

  function renderFireButton() {
    const btn = $("btn-fire");
    const allowed = fireAllowed();
    if (btn.disabled === allowed) btn.disabled = !allowed;
    btn.classList.toggle("pressed", fireWanted());
  }

  /** Laser indicator, fault banner, control (watching) banner, zone list: from telemetry. */
  function renderSafety(t) {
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

  function renderZoneList(zones) {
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
      del.addEventListener("click", () => command(`Delete zone ${z.id}`, "DELETE",
                                                  `/api/zones/${z.id}`));
      li.append(label, del);
      return li;
    }));
    $("btn-zones-clear").disabled = zones.length === 0;
    updateZoneInfo();
  }

  function updateZoneInfo() {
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

  /** After a config change, telemetry produced before it still carries the old value: do
   * not let it flip the controls back until the new value shows up (or 3 s have passed). */
  function settled(key, value) {
    const p = S.pendingCfg[key];
    if (!p) return true;
    if (p.value === value || performance.now() > p.until) {
      delete S.pendingCfg[key];
      return true;
    }
    return false;
  }

  function syncControls(t) {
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

  function applyConfig(cfg) {
    if (!cfg) return;
    if (cfg.law) $("sel-law").value = cfg.law;
    if (typeof cfg.gain === "number") $("in-gain").value = String(cfg.gain);
    if (cfg.mode) { $("sel-mode").value = cfg.mode; setMode(cfg.mode); }
  }

  function setMode(mode) {
    S.mode = mode;
    const mono = mode === "mono";
    panes.right.pane.hidden = mono;
    $("panes").classList.toggle("mono", mono);
    $("plot-right-box").hidden = mono;
    updateStreams();
  }

  function updateButtons() {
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

  // -- commands ------------------------------------------------------------------------------

  async function setTarget(cam, p, correct) {
    const body = { camera: cam, u: round3(p.u), v: round3(p.v) };
    if (correct) body.correct = true;
    const r = await command(correct ? "Correct match" : "Target", "POST", "/api/target", body);
    if (r) {
      S.active = null;
      S.visiting = null;
      S.preview = null;
    }
    return r;
  }

  async function previewPath(cam, points) {
    const pts = decimate(points, MAX_SENT_POINTS).map((q) => [round3(q[0]), round3(q[1])]);
    if (pts.length < 2 || polylineLength(pts) <= 0) {
      showError("Path: draw a longer path");
      return;
    }
    const speed = Number($("in-speed").value);
    const r = await command("Path preview", "POST", "/api/path",
                            { camera: cam, points: pts, speed_px_s: speed, preview: true });
    if (!r) { S.preview = null; updateButtons(); return; }
    S.preview = { camera: cam, points: pts, speed, result: r };
    updateButtons();
    if (S.autostart) await followPreview();
  }

  async function followPreview() {
    const p = S.preview;
    if (!p) return;
    const speed = Number($("in-speed").value);
    const r = await command("Follow path", "POST", "/api/path",
                            { camera: p.camera, points: p.points, speed_px_s: speed });
    if (r) {
      S.preview = null;
      S.active = { camera: p.camera, paths: r.paths };
      S.visiting = null;
    }
    updateButtons();
  }

  async function visitTargets() {
    const list = S.targetList;
    if (!list || !list.points.length) return;
    const pts = list.points.map((q) => [round3(q[0]), round3(q[1])]);
    const r = await command("Visit targets", "POST", "/api/targets", { camera: list.camera, points: pts });
    if (r) {
      S.targetList = null;
      S.visiting = { camera: list.camera, targets: r.targets };
      S.active = null;
      S.preview = null;
    }
    updateButtons();
  }

  async function undo() {
    if (S.clickPath) {
      S.clickPath.points.pop();
      if (!S.clickPath.points.length) S.clickPath = null;
    } else if (S.targetList) {
      S.targetList.points.pop();
      if (!S.targetList.points.length) S.targetList = null;
    } else if (S.preview) {
      S.preview = null;
    } else {
      const r = await command("Undo", "POST", "/api/undo");
      if (r && r.pending_goals === 0) { S.active = null; S.visiting = null; }
    }
    updateButtons();
  }

  function clearLocal() {
    S.drawing = null;
    S.clickPath = null;
    S.targetList = null;
    S.preview = null;
    S.active = null;
    S.visiting = null;
    updateButtons();
  }

  async function clearAll() {
    clearLocal();
    await command("Clear", "POST", "/api/clear");
  }

  async function emergencyStop() {
    const btn = $("btn-estop");
    btn.classList.remove("flash");
    void btn.offsetWidth; // restart the animation
    btn.classList.add("flash");
    releaseFire();
    cancelZone();
    clearLocal();
    try {
      await api("POST", "/api/stop");
    } catch (e) {
      // Try the WebSocket as well before giving up.
      if (S.ws && S.ws.readyState === WebSocket.OPEN) {
        S.ws.send(JSON.stringify({ type: "stop", id: Date.now() }));
      }
      showError("STOP: " + e.message);
    }
  }

  function round3(x) {
    return Math.round(x * 1000) / 1000;
  }

  async function arm() {
    await command("ARM", "POST", "/api/laser/arm");
  }

  async function disarm() {
    releaseFire();
    try {
      await api("POST", "/api/laser/disarm");
    } catch (e) {
      if (S.ws && S.ws.readyState === WebSocket.OPEN) {
        S.ws.send(JSON.stringify({ type: "disarm", id: "disarm-" + Date.now() }));
      }
      showError("DISARM: " + e.message);
    }
  }

  async function resetFaults() {
    const r = await command("RESET", "POST", "/api/stop/reset");
    if (r) { $("last-error").hidden = true; S.lastError = null; }
  }

  // -- no-fire zones ------------------------------------------------------------------------------

  function startZone() {
    S.zoneMode = true;
    S.zoneDraft = null;
    S.drawing = null;
    S.clickPath = null;
    S.targetList = null;
    updateButtons();
    updateZoneInfo();
  }

  function cancelZone() {
    S.zoneMode = false;
    S.zoneDraft = null;
    updateZoneInfo();
  }

  function addZoneVertex(cam, p) {
    const q = clampToImage(cam, p);
    if (!S.zoneDraft || S.zoneDraft.camera !== cam) S.zoneDraft = { camera: cam, points: [] };
    const pts = S.zoneDraft.points;
    const last = pts[pts.length - 1];
    // The clicks of a double-click land on the same pixel: one vertex.
    if (!last || Math.hypot(q[0] - last[0], q[1] - last[1]) >= ZONE_MIN_VERTEX_PX) pts.push(q);
    updateZoneInfo();
  }

  async function closeZone() {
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
      r = await command("No-fire zone", "POST", "/api/zones", body);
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

  // -- pointer interaction -------------------------------------------------------------------

  function toImage(cam, clientX, clientY) {
    const c = panes[cam].canvas;
    return clientToImage(clientX, clientY, c.getBoundingClientRect(), borderOf(c), S.size[cam]);
  }

  function inImage(cam, p) {
    const s = S.size[cam];
    return p.u >= -0.5 && p.u <= s.width - 0.5 && p.v >= -0.5 && p.v <= s.height - 0.5;
  }

  function clampToImage(cam, p) {
    const s = S.size[cam];
    return [Math.min(Math.max(p.u, 0), s.width - 1), Math.min(Math.max(p.v, 0), s.height - 1)];
  }

  function onClick(cam, p, shift) {
    if (!inImage(cam, p)) return;
    if (S.zoneMode) {
      addZoneVertex(cam, p);
      return;
    }
    const correct = shift || S.correct;
    if (correct) {
      setTarget(cam, p, true);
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

  for (const cam of CAMERAS) {
    const canvas = panes[cam].canvas;

    canvas.addEventListener("pointerdown", (e) => {
      if (e.button !== 0) return;
      e.preventDefault();
      const p = toImage(cam, e.clientX, e.clientY);
      if (!inImage(cam, p)) return;
      canvas.setPointerCapture(e.pointerId);
      S.drawing = { camera: cam, pointerId: e.pointerId, start: p, points: [clampToImage(cam, p)],
                    dragging: false, shift: e.shiftKey };
    });

    canvas.addEventListener("pointermove", (e) => {
      const p = toImage(cam, e.clientX, e.clientY);
      S.cursor = inImage(cam, p) ? { camera: cam, u: p.u, v: p.v } : null;
      const readout = $("cursor-" + cam);
      readout.textContent = S.cursor ? `u ${p.u.toFixed(1)}  v ${p.v.toFixed(1)}` : "";
      const d = S.drawing;
      if (!d || d.pointerId !== e.pointerId || d.camera !== cam) return;
      if (!d.dragging && !S.zoneMode &&
          Math.hypot(p.u - d.start.u, p.v - d.start.v) > DRAG_THRESHOLD_PX) {
        d.dragging = true;
      }
      if (d.dragging) {
        const q = clampToImage(cam, p);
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
        const q = clampToImage(cam, toImage(cam, e.clientX, e.clientY));
        const last = d.points[d.points.length - 1];
        if (Math.hypot(q[0] - last[0], q[1] - last[1]) > 0.01) d.points.push(q);
        S.clickPath = null;
        previewPath(cam, d.points);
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

  // -- controls wiring --------------------------------------------------------------------------

  $("btn-estop").addEventListener("click", emergencyStop);
  $("btn-arm").addEventListener("click", arm);
  $("btn-disarm").addEventListener("click", disarm);
  $("btn-reset").addEventListener("click", resetFaults);
  $("btn-recover").addEventListener("click", () => command("Recover mirror", "POST", "/api/mirror/recover"));
  $("btn-zone-draw").addEventListener("click", () => (S.zoneMode ? cancelZone() : startZone()));
  $("btn-zones-clear").addEventListener("click", () => command("Delete all zones", "DELETE", "/api/zones"));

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
  document.addEventListener("visibilitychange", () => {
    if (!pageVisible()) releaseFire(); // sends fire=false, then heartbeats pause
    else sendHeartbeat();
  });
  window.addEventListener("pagehide", releaseFire);
  $("btn-start").addEventListener("click", () => command("Start servo", "POST", "/api/servo/start"));
  $("btn-stop-servo").addEventListener("click", () => command("Stop servo", "POST", "/api/servo/stop"));
  $("btn-undo").addEventListener("click", undo);
  $("btn-clear").addEventListener("click", clearAll);
  $("btn-follow").addEventListener("click", followPreview);
  $("btn-visit").addEventListener("click", visitTargets);
  $("btn-finish-path").addEventListener("click", () => {
    const cp = S.clickPath;
    if (!cp || cp.points.length < 2) return;
    S.clickPath = null;
    previewPath(cp.camera, cp.points);
  });
  $("last-error-dismiss").addEventListener("click", () => {
    $("last-error").hidden = true;
    S.lastError = null;
  });

  async function patchConfig(label, body) {
    const until = performance.now() + 3000;
    for (const [k, v] of Object.entries(body)) S.pendingCfg[k] = { value: v, until };
    const r = await command(label, "PATCH", "/api/config", body);
    if (r) applyConfig(r);
    else {
      for (const k of Object.keys(body)) delete S.pendingCfg[k];
      try { applyConfig(await api("GET", "/api/config")); } catch (_) { /* shown */ }
    }
  }

  $("sel-mode").addEventListener("change", (e) => {
    clearLocal();
    patchConfig("Mode", { mode: e.target.value });
  });
  $("sel-law").addEventListener("change", (e) => patchConfig("Control law", { law: e.target.value }));
  $("in-gain").addEventListener("change", (e) => {
    const g = Number(e.target.value);
    if (!(g > 0)) { showError("Gain: must be a positive number"); return; }
    patchConfig("Gain", { gain: g });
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
    try { sessionStorage.setItem(TOKEN_KEY, t); } catch (_) { /* ignore */ }
    S.token = t;
    $("token-input").value = "";
    for (const cam of CAMERAS) delete panes[cam].img.dataset.live;
    if (S.ws) { const ws = S.ws; S.ws = null; ws.close(); }
    boot();
  });

  function typing(el) {
    return el && (el.tagName === "INPUT" || el.tagName === "SELECT" || el.tagName === "TEXTAREA");
  }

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
      if (!e.repeat) emergencyStop();
    } else if ((e.ctrlKey || e.metaKey) && e.key === "z" && !typing(document.activeElement)) {
      e.preventDefault();
      undo();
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

  // -- drawing: overlays -------------------------------------------------------------------

  function px(p) { return [p[0] + 0.5, p[1] + 0.5]; }

  function strokePolyline(ctx, pts, color, width, dash) {
    if (!pts || pts.length < 2) return;
    ctx.save();
    ctx.strokeStyle = color;
    ctx.lineWidth = width;
    ctx.lineJoin = "round";
    ctx.lineCap = "round";
    if (dash) ctx.setLineDash(dash);
    ctx.beginPath();
    const a = px(pts[0]);
    ctx.moveTo(a[0], a[1]);
    for (let i = 1; i < pts.length; i++) {
      const b = px(pts[i]);
      ctx.lineTo(b[0], b[1]);
    }
    ctx.stroke();
    ctx.restore();
  }

  function drawRing(ctx, u, v, color) {
    const [x, y] = px([u, v]);
    ctx.save();
    ctx.strokeStyle = "rgba(0,0,0,0.6)";
    ctx.lineWidth = 4;
    ctx.beginPath(); ctx.arc(x, y, 9, 0, 2 * Math.PI); ctx.stroke();
    ctx.strokeStyle = color;
    ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(x, y, 9, 0, 2 * Math.PI); ctx.stroke();
    ctx.restore();
  }

  function drawCross(ctx, u, v, color, r = 8) {
    const [x, y] = px([u, v]);
    ctx.save();
    for (const [w, c] of [[4, "rgba(0,0,0,0.6)"], [2, color]]) {
      ctx.strokeStyle = c;
      ctx.lineWidth = w;
      ctx.beginPath();
      ctx.moveTo(x - r, y - r); ctx.lineTo(x + r, y + r);
      ctx.moveTo(x - r, y + r); ctx.lineTo(x + r, y - r);
      ctx.stroke();
    }
    ctx.restore();
  }

  function drawDot(ctx, u, v, color, label) {
    const [x, y] = px([u, v]);
    ctx.save();
    ctx.fillStyle = color;
    ctx.strokeStyle = "rgba(0,0,0,0.7)";
    ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(x, y, 4, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
    if (label !== undefined) {
      ctx.font = "bold 13px system-ui, sans-serif";
      ctx.lineWidth = 3;
      ctx.strokeText(String(label), x + 6, y - 6);
      ctx.fillText(String(label), x + 6, y - 6);
    }
    ctx.restore();
  }

  function drawBanner(ctx, text, color) {
    ctx.save();
    ctx.font = "bold 22px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.fillStyle = "rgba(0,0,0,0.55)";
    ctx.fillRect(170, 14, 300, 34);
    ctx.fillStyle = color;
    ctx.fillText(text, 320, 39);
    ctx.restore();
  }

  let hatchPattern = null;
  function zoneHatch(ctx) {
    if (!hatchPattern) {
      const c = document.createElement("canvas");
      c.width = 10; c.height = 10;
      const g = c.getContext("2d");
      g.strokeStyle = COLORS.zoneHatch;
      g.lineWidth = 2;
      g.beginPath();
      g.moveTo(-2, 12); g.lineTo(12, -2);
      g.moveTo(-2, 2); g.lineTo(2, -2);
      g.moveTo(8, 12); g.lineTo(12, 8);
      g.stroke();
      hatchPattern = ctx.createPattern(c, "repeat");
    }
    return hatchPattern;
  }

  function tracePolygon(ctx, pts) {
    ctx.beginPath();
    pts.forEach((q, i) => {
      const [x, y] = px(q);
      if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y);
    });
    ctx.closePath();
  }

  function drawZone(ctx, zone) {
    const pts = zone.points;
    if (!pts || pts.length < 3) return;
    ctx.save();
    tracePolygon(ctx, pts);
    ctx.fillStyle = COLORS.zoneFill;
    ctx.fill();
    ctx.fillStyle = zoneHatch(ctx);
    ctx.fill();
    ctx.strokeStyle = COLORS.zone;
    ctx.lineWidth = 2;
    ctx.stroke();
    // Label at the top-most vertex.
    let top = pts[0];
    for (const q of pts) if (q[1] < top[1]) top = q;
    const [x, y] = px(top);
    ctx.font = "bold 13px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.lineWidth = 3;
    ctx.strokeStyle = "rgba(0,0,0,0.8)";
    ctx.fillStyle = "#ff8080";
    const label = `no-fire ${zone.id}`;
    ctx.strokeText(label, x, y - 6);
    ctx.fillText(label, x, y - 6);
    ctx.restore();
  }

  function drawZoneDraft(ctx, cam) {
    const d = S.zoneDraft;
    if (!S.zoneMode || !d || d.camera !== cam || !d.points.length) return;
    const pts = d.points.slice();
    if (S.cursor && S.cursor.camera === cam) pts.push([S.cursor.u, S.cursor.v]);
    if (pts.length >= 3) {
      ctx.save();
      tracePolygon(ctx, pts);
      ctx.fillStyle = COLORS.zoneFill;
      ctx.fill();
      ctx.restore();
    }
    strokePolyline(ctx, pts.concat([pts[0]]), COLORS.zone, 2, [6, 4]);
    d.points.forEach((q, i) => drawDot(ctx, q[0], q[1], COLORS.zone, i + 1));
  }

  function drawPane(cam) {
    const { canvas, ctx } = panes[cam];
    const size = S.size[cam];
    if (canvas.width !== size.width) canvas.width = size.width;
    if (canvas.height !== size.height) canvas.height = size.height;
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    const t = S.tel;

    // Epipolar line of the cursor in the other image.
    if (S.F && S.mode === "stereo" && S.cursor && S.cursor.camera !== cam) {
      const l = epipolarLine(S.F, S.cursor.camera, [S.cursor.u, S.cursor.v]);
      const seg = clipLine(l, size.width, size.height);
      if (seg) strokePolyline(ctx, seg, COLORS.epipolar, 1.5, [8, 5]);
    }

    // No-fire zones of this camera, and the one being drawn.
    if (t && t.zones) for (const z of t.zones) if (z.camera === cam) drawZone(ctx, z);
    drawZoneDraft(ctx, cam);

    // Path being followed, preview, drafts.
    if (S.active && S.active.paths && S.active.paths[cam]) {
      strokePolyline(ctx, S.active.paths[cam], COLORS.path, 2.5);
    }
    if (S.preview && S.preview.result.paths[cam]) {
      const pts = S.preview.result.paths[cam];
      strokePolyline(ctx, pts, COLORS.preview, 2.5, [10, 6]);
      drawDot(ctx, pts[0][0], pts[0][1], COLORS.preview, "start");
      const e = pts[pts.length - 1];
      drawDot(ctx, e[0], e[1], COLORS.preview, "end");
    }
    if (S.drawing && S.drawing.dragging && S.drawing.camera === cam) {
      strokePolyline(ctx, S.drawing.points, COLORS.draft, 2, [4, 4]);
    }
    if (S.clickPath && S.clickPath.camera === cam) {
      strokePolyline(ctx, S.clickPath.points, COLORS.draft, 2, [4, 4]);
      S.clickPath.points.forEach((q, i) => drawDot(ctx, q[0], q[1], COLORS.draft, i + 1));
    }
    if (S.targetList && S.targetList.camera === cam) {
      S.targetList.points.forEach((q, i) => drawDot(ctx, q[0], q[1], COLORS.queued, i + 1));
    }
    if (S.visiting) {
      S.visiting.targets.forEach((tg, i) => {
        const q = tg[cam];
        if (q) drawDot(ctx, q.u, q.v, COLORS.queued, i + 1);
      });
    }

    if (!t) return;

    // Spot trail (last TRAIL_S seconds).
    const trail = [];
    const t0 = t.t - TRAIL_S;
    for (const r of S.hist) {
      if (r.t < t0) continue;
      const s = r.spots && r.spots[cam];
      if (s) trail.push([s.u, s.v]);
      else if (trail.length) { strokePolyline(ctx, trail.splice(0), COLORS.trail, 2); }
    }
    strokePolyline(ctx, trail, COLORS.trail, 2);

    const target = t.targets && t.targets[cam];
    if (target) drawCross(ctx, target.u, target.v, COLORS.target);
    const spot = t.spots && t.spots[cam];
    if (spot) drawRing(ctx, spot.u, spot.v, COLORS.spot);
    else if (t.spots && cam in t.spots) drawBanner(ctx, "SPOT LOST", "#ff6b6b");
  }

  // -- drawing: plots --------------------------------------------------------------------------

  function niceMax(m, floor) {
    m = Math.max(m, floor);
    const p = Math.pow(10, Math.floor(Math.log10(m)));
    for (const k of [1, 2, 2.5, 5, 10]) if (k * p >= m) return k * p;
    return 10 * p;
  }

  function fmtTick(x) {
    const a = Math.abs(x);
    if (a === 0) return "0";
    if (a >= 100) return x.toFixed(0);
    if (a >= 1) return x.toFixed(1).replace(/\.0$/, "");
    return x.toPrecision(2);
  }

  /** series: [{color, get(record) -> number|null}] plotted over the last PLOT_WINDOW_S. */
  function drawPlot(canvas, series, unit, floor) {
    const dpr = window.devicePixelRatio || 1;
    const cw = Math.max(50, Math.round(canvas.clientWidth * dpr));
    const chh = Math.max(30, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== cw) canvas.width = cw;
    if (canvas.height !== chh) canvas.height = chh;
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    const W = cw / dpr, H = chh / dpr;
    ctx.clearRect(0, 0, W, H);
    const left = 48, right = 8, top = 6, bottom = 18;
    const pw = W - left - right, ph = H - top - bottom;
    const t = S.tel;
    const tNow = t ? t.t : 0;
    const tMin = tNow - PLOT_WINDOW_S;

    let m = 0;
    const recs = S.hist.filter((r) => r.t >= tMin);
    for (const s of series) {
      for (const r of recs) {
        const y = s.get(r);
        if (y !== null && isFinite(y)) m = Math.max(m, Math.abs(y));
      }
    }
    const yMax = niceMax(m * 1.05, floor);
    const X = (tt) => left + ((tt - tMin) / PLOT_WINDOW_S) * pw;
    const Y = (y) => top + ph / 2 - (y / yMax) * (ph / 2);

    // Axes and grid.
    ctx.strokeStyle = "#2c353f";
    ctx.lineWidth = 1;
    ctx.font = "10px system-ui, sans-serif";
    ctx.fillStyle = "#8a97a4";
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    for (const f of [-1, -0.5, 0, 0.5, 1]) {
      const y = Math.round(Y(f * yMax)) + 0.5;
      ctx.strokeStyle = f === 0 ? "#46525e" : "#252d36";
      ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(left + pw, y); ctx.stroke();
      if (f !== 0.5 && f !== -0.5) ctx.fillText(fmtTick(f * yMax), left - 4, y);
    }
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    for (let k = 0; k <= PLOT_WINDOW_S; k++) {
      const tt = Math.ceil(tMin) + k;
      if (tt > tNow) break;
      const x = Math.round(X(tt)) + 0.5;
      ctx.strokeStyle = "#252d36";
      ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, top + ph); ctx.stroke();
      ctx.fillText(tt.toFixed(0) + " s", x, top + ph + 3);
    }
    ctx.save();
    ctx.translate(10, top + ph / 2);
    ctx.rotate(-Math.PI / 2);
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.fillText(unit, 0, 0);
    ctx.restore();

    // Curves (gaps where a value is missing).
    ctx.save();
    ctx.beginPath();
    ctx.rect(left, top, pw, ph);
    ctx.clip();
    for (const s of series) {
      ctx.strokeStyle = s.color;
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      let pen = false;
      for (const r of recs) {
        const y = s.get(r);
        if (y === null || !isFinite(y)) { pen = false; continue; }
        const x = X(r.t), yy = Y(y);
        if (pen) ctx.lineTo(x, yy); else ctx.moveTo(x, yy);
        pen = true;
      }
      ctx.stroke();
    }
    ctx.restore();
  }

  const errGet = (cam, k) => (r) => (r.errors && r.errors[cam] ? r.errors[cam][k] : null);
  const omegaGet = (i) => (r) => (Array.isArray(r.omega) ? r.omega[i] : null);

  function drawPlots() {
    drawPlot($("plot-err-left"), [
      { color: COLORS.x, get: errGet("left", "x") },
      { color: COLORS.y, get: errGet("left", "y") },
    ], "px", 1);
    if (S.mode === "stereo") {
      drawPlot($("plot-err-right"), [
        { color: COLORS.x, get: errGet("right", "x") },
        { color: COLORS.y, get: errGet("right", "y") },
      ], "px", 1);
    }
    drawPlot($("plot-omega"), [
      { color: COLORS.x, get: omegaGet(0) },
      { color: COLORS.y, get: omegaGet(1) },
      { color: COLORS.z, get: omegaGet(2) },
    ], "rad/s", 1e-3);
  }

  function frame() {
    try {
      renderStatus();
      renderFireButton();
      for (const cam of camerasOfMode()) drawPane(cam);
      drawPlots();
    } catch (e) {
      console.warn("redraw failed", e); // eslint-disable-line no-console
    }
    requestAnimationFrame(frame);
  }

  // -- test hooks ----------------------------------------------------------------------------

  window.consoleDebug = {
    clientToImage,
    imageToClient,
    epipolarLine,
    clipLine,
    borderOf,
    /** Image pixel -> client coordinates for the live pane of `camera`. */
    paneImageToClient(camera, u, v) {
      const c = panes[camera].canvas;
      return imageToClient(u, v, c.getBoundingClientRect(), borderOf(c), S.size[camera]);
    },
    paneClientToImage(camera, x, y) { return toImage(camera, x, y); },
    state() {
      return {
        mode: S.mode, tool: S.tool, wsState: S.wsState, hasInfo: !!S.info,
        preview: S.preview ? { camera: S.preview.camera, result: S.preview.result } : null,
        active: S.active, clickPath: S.clickPath, targetList: S.targetList,
        lastError: S.lastError, authProblem: S.authProblem,
        telemetry: S.tel, historyLength: S.hist.length,
        clientId: S.clientId,
        laser: S.tel ? S.tel.laser : null,
        control: S.tel ? S.tel.control : null,
        watching: watching(),
        fire: fireWanted(), fireSent: S.fireSent,
        heartbeats: { sent: S.hb.sent, refused: S.hb.refused, lastError: S.hb.lastError,
                      maxGapMs: S.hb.maxGapMs, longGaps: S.hb.longGaps.slice() },
        zoneMode: S.zoneMode, zoneDraft: S.zoneDraft,
      };
    },
    /** Forget the heartbeat gaps seen so far (tests measure a window). */
    resetHeartbeatStats() {
      S.hb.maxGapMs = 0;
      S.hb.longGaps = [];
      S.hb.lastSent = 0;
    },
  };

  updateButtons();
  updateZoneInfo();
  startHeartbeats();
  boot();
})();
