/* Pure helpers: image <-> client coordinates, epipolar lines, polylines. No DOM state, no
 * module state (exposed on window.consoleDebug for the browser tests).
 *
 * Image pixel convention: (0, 0) is the centre of the top-left pixel, so a pixel (u, v) is
 * drawn on the overlay canvas at (u + 0.5, v + 0.5).
 */

/** Client (CSS px, viewport) coordinates -> image pixel (u, v).
 * rect: the element's getBoundingClientRect(); border: {left, top, right, bottom} CSS px;
 * size: {width, height} intrinsic image size. Pixel (0, 0) is the centre of the top-left
 * pixel, hence the -0.5. */
export function clientToImage(clientX, clientY, rect, border, size) {
  const cw = rect.width - border.left - border.right;
  const ch = rect.height - border.top - border.bottom;
  return {
    u: ((clientX - rect.left - border.left) * size.width) / cw - 0.5,
    v: ((clientY - rect.top - border.top) * size.height) / ch - 0.5,
  };
}

/** Inverse of clientToImage. */
export function imageToClient(u, v, rect, border, size) {
  const cw = rect.width - border.left - border.right;
  const ch = rect.height - border.top - border.bottom;
  return {
    x: rect.left + border.left + ((u + 0.5) * cw) / size.width,
    y: rect.top + border.top + ((v + 0.5) * ch) / size.height,
  };
}

/** The CSS border widths of an element (they shift click coordinates on a canvas). */
export function borderOf(el) {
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
export function epipolarLine(F, fromCamera, p) {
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
export function clipLine(l, width, height) {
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

export function polylineLength(points) {
  let s = 0;
  for (let i = 1; i < points.length; i++) {
    s += Math.hypot(points[i][0] - points[i - 1][0], points[i][1] - points[i - 1][1]);
  }
  return s;
}

/** At most `maxN` points, first and last kept. */
export function decimate(points, maxN) {
  if (points.length <= maxN) return points.slice();
  const out = [];
  const step = (points.length - 1) / (maxN - 1);
  for (let k = 0; k < maxN; k++) out.push(points[Math.round(k * step)]);
  return out;
}

/** Whether image pixel p = {u, v} lies in an image of `size` = {width, height}. */
export function inImage(size, p) {
  return p.u >= -0.5 && p.u <= size.width - 0.5 && p.v >= -0.5 && p.v <= size.height - 0.5;
}

/** p = {u, v} clamped to the pixel centres of the image: [u, v]. */
export function clampToImage(size, p) {
  return [Math.min(Math.max(p.u, 0), size.width - 1), Math.min(Math.max(p.v, 0), size.height - 1)];
}

export function round3(x) {
  return Math.round(x * 1000) / 1000;
}
