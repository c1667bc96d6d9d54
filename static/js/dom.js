/* DOM handles: element lookup and the two camera panes (image + overlay canvas). */
import { CAMERAS } from "./state.js";

export const $ = (id) => document.getElementById(id);

// Writes that leave the DOM alone when nothing changed: any text written, even the same,
// makes the browser lay the page out again at the next frame (without a GPU, the layout
// and the repaint it causes are drawn by the CPU that the page's heartbeats also need).
export function setText(el, text) {
  if (el.textContent !== text) el.textContent = text;
}

export function setData(el, key, value) {
  if (el.dataset[key] !== value) el.dataset[key] = value;
}

export function setTitle(el, title) {
  if (el.title !== title) el.title = title;
}

export const panes = {};
for (const cam of CAMERAS) {
  const pane = document.querySelector(`.pane[data-camera="${cam}"]`);
  panes[cam] = { pane, img: pane.querySelector("img.stream"), dose: pane.querySelector("img.dose"),
                 canvas: pane.querySelector("canvas") };
  panes[cam].ctx = panes[cam].canvas.getContext("2d");
}
