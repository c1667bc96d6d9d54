/* The embedded 3D bench view (the viser client in an <iframe>), kept from starving the page:
 *
 * - collapsible, the choice remembered in localStorage; collapsed, the iframe shows
 *   about:blank, so the 3D client is not running at all;
 * - software WebGL (SwiftShader, llvmpipe, ...: detected with a throwaway context) gets
 *   viser's `fixedDpr` URL parameter, a lower pixel ratio (fewer pixels to shade on the CPU);
 * - loaded from the other loopback name than the page's (page on 127.0.0.1 -> 3D view on
 *   localhost and vice versa): another site for the browser, so site isolation runs it in
 *   its own renderer process with its own main thread instead of the page's;
 * - hidden pages: viser renders on demand and stops with requestAnimationFrame, nothing to
 *   do here.
 */
import { S, VIEW3D_KEY } from "./state.js";
import { $ } from "./dom.js";

export const SOFTWARE_DPR = 0.5;
const LOOPBACK = ["127.0.0.1", "localhost", "::1", "[::1]"];

let viewUrl = null;      // what the iframe loads when expanded
let renderer = undefined;

/** The WebGL renderer's name (UNMASKED_RENDERER_WEBGL), or null when unknown. */
export function webglRenderer() {
  if (renderer !== undefined) return renderer;
  renderer = null;
  try {
    const canvas = document.createElement("canvas");
    const gl = canvas.getContext("webgl") || canvas.getContext("experimental-webgl");
    if (gl) {
      const ext = gl.getExtension("WEBGL_debug_renderer_info");
      renderer = String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
      const lose = gl.getExtension("WEBGL_lose_context");
      if (lose) lose.loseContext();
    }
  } catch (_) { renderer = null; }
  return renderer;
}

export function softwareWebgl() {
  const r = webglRenderer();
  return r === null || /swiftshader|llvmpipe|software|softpipe/i.test(r);
}

/** The 3D view's URL as this page loads it (see the module comment). */
export function viewUrlFor(url, pageHost = location.hostname, software = softwareWebgl()) {
  const u = new URL(url);
  if (LOOPBACK.includes(u.hostname)) {
    if (pageHost === "127.0.0.1") u.hostname = "localhost";
    else if (pageHost === "localhost") u.hostname = "127.0.0.1";
    else if (!LOOPBACK.includes(pageHost)) u.hostname = pageHost; // seen from another machine
  }
  if (software) u.searchParams.set("fixedDpr", String(SOFTWARE_DPR));
  return u.toString();
}

export function collapsed() {
  try { return localStorage.getItem(VIEW3D_KEY) === "1"; } catch (_) { return false; }
}

function apply() {
  const box = $("bench3d"), frameEl = $("viser"), btn = $("btn-3d-toggle");
  const hide = collapsed();
  box.classList.toggle("collapsed", hide);
  frameEl.hidden = hide;
  btn.textContent = hide ? "Show 3D view" : "Hide 3D view";
  btn.setAttribute("aria-expanded", String(!hide));
  const want = hide || !viewUrl ? "about:blank" : viewUrl;
  if (frameEl.getAttribute("src") !== want) frameEl.setAttribute("src", want);
}

export function setCollapsed(hide) {
  try { localStorage.setItem(VIEW3D_KEY, hide ? "1" : "0"); } catch (_) { /* private mode */ }
  apply();
}

export function setupView3d(url) {
  const link = $("viser-link");
  if (!url) {
    viewUrl = null;
    link.textContent = "(3D view not running)";
    link.removeAttribute("href");
    apply();
    return;
  }
  try { viewUrl = viewUrlFor(url); } catch (_) { viewUrl = url; }
  // The link opens a full-size view in a tab: the server's address (the page's host when
  // seen from another machine), no lowered ratio.
  let href = url;
  try {
    const u = new URL(url);
    if (LOOPBACK.includes(u.hostname) && !LOOPBACK.includes(location.hostname)) {
      u.hostname = location.hostname;
      href = u.toString();
    }
  } catch (_) { /* keep as is */ }
  link.href = href;
  link.textContent = "open in a new tab ↗";
  apply();
}

export function wireView3d() {
  $("btn-3d-toggle").addEventListener("click", () => setCollapsed(!collapsed()));
  apply();
}

export function view3dState() {
  return { collapsed: collapsed(), url: viewUrl, src: $("viser").getAttribute("src"),
           renderer: webglRenderer(), software: softwareWebgl(), hasInfo: !!S.info };
}
