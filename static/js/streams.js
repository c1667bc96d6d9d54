/* The live camera images (MJPEG streams in the panes' <img>) and, on request, the frame
 * rate they are displayed at, measured on the page: at each animation frame a 24 x 24 pixel
 * patch of each image is read back, and a changed patch counts as a new frame (the
 * simulated sensor noise changes every frame). Reading an <img> back decodes its JPEG once
 * more on the main thread (~30 % of the page's script time when always on), so the meter
 * runs only while a measurement (measurePaneFps) is under way. */
import { CAMERAS, S, camerasOfMode } from "./state.js";
import { panes } from "./dom.js";

const PATCH = 24;

function streamUrl(cam) {
  return `/api/stream/${cam}?token=${encodeURIComponent(S.token)}`;
}

export function updateStreams() {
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

export function wireStreams() {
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
}

const meters = {};
for (const cam of CAMERAS) meters[cam] = { key: null, times: [] };
let probe = null;
let measuring = null;   // {until, resolve}
let lastMeasured = null;

function patchKey(img) {
  if (!probe) {
    const c = document.createElement("canvas");
    c.width = PATCH; c.height = PATCH;
    probe = c.getContext("2d", { willReadFrequently: true });
  }
  const sx = Math.max(0, Math.floor(img.naturalWidth / 2 - PATCH / 2));
  const sy = Math.max(0, Math.floor(img.naturalHeight / 2 - PATCH / 2));
  probe.drawImage(img, sx, sy, PATCH, PATCH, 0, 0, PATCH, PATCH);
  const d = probe.getImageData(0, 0, PATCH, PATCH).data;
  let h = 0;
  for (let i = 0; i < d.length; i += 4) h = (h * 31 + d[i] + (d[i + 1] << 8) + (d[i + 2] << 16)) | 0;
  return h;
}

/** Call once per animation frame: counts the new images each pane shows (while measuring). */
export function sampleStreams(now) {
  if (!measuring) return;
  for (const cam of CAMERAS) {
    const m = meters[cam];
    const img = panes[cam].img;
    if (!img.dataset.live || !img.naturalWidth || panes[cam].pane.hidden) continue;
    let key;
    try { key = patchKey(img); } catch (_) { continue; }
    if (key !== m.key) {
      if (m.key !== null) m.times.push(now);
      m.key = key;
    }
  }
  if (now >= measuring.until) {
    const secs = (now - measuring.start) / 1000;
    const out = { seconds: Math.round(secs * 100) / 100 };
    for (const cam of CAMERAS) {
      out[cam] = meters[cam].key === null ? null
        : Math.round((meters[cam].times.length / secs) * 10) / 10;
    }
    lastMeasured = out;
    const done = measuring.resolve;
    measuring = null;
    done(out);
  }
}

/** Measure the displayed frames per second of each pane over `seconds`: Promise of
 * {left, right, seconds} (null for a pane without a live image). */
export function measurePaneFps(seconds = 3) {
  if (measuring) return measuring.promise;
  for (const cam of CAMERAS) { meters[cam].key = null; meters[cam].times = []; }
  const start = performance.now();
  let resolve;
  const promise = new Promise((r) => { resolve = r; });
  measuring = { start, until: start + seconds * 1000, resolve, promise };
  return promise;
}

/** The last measurement (see measurePaneFps), or null. */
export function paneFps() {
  return lastMeasured;
}
