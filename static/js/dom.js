/* DOM handles: element lookup and the two camera panes (image + overlay canvas). */
import { CAMERAS } from "./state.js";

export const $ = (id) => document.getElementById(id);

export const panes = {};
for (const cam of CAMERAS) {
  const pane = document.querySelector(`.pane[data-camera="${cam}"]`);
  panes[cam] = { pane, img: pane.querySelector("img.stream"), dose: pane.querySelector("img.dose"),
                 canvas: pane.querySelector("canvas") };
  panes[cam].ctx = panes[cam].canvas.getContext("2d");
}
