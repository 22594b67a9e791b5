// The canvas: the view, following the window's size, and everything drawn on it. Image
// coordinates are OpenCV's (labels.json's): pixel (0, 0)'s centre is at (0, 0), so image point x
// is at canvas point o + (x + 0.5) * scale, and the image spans o .. o + width * scale.
import { GROUPS, S, isExcluded, name } from "./state.js";

export const canvas = document.getElementById("canvas");
const ctx = canvas.getContext("2d");
export const COLOR = { A: "#e0402a", B: "#2a6ee0", auto: "#18c84a", excluded: "#b4b4b4", selected: "#ffd400" };
export const LINE_COLORS = ["#ff2d2d", "#2dd12d", "#3d7dff"];
const bitmaps = {};  // {image: {preview: Image, full: Image (once zoomed in past the preview)}}
let size = [0, 0];  // the canvas's CSS size the view was made for

export const toCanvas = (p) => [S.view.ox + (p[0] + 0.5) * S.view.scale, S.view.oy + (p[1] + 0.5) * S.view.scale];
export const toImage = (cx, cy) => [(cx - S.view.ox) / S.view.scale - 0.5, (cy - S.view.oy) / S.view.scale - 0.5];
export const local = (ev) => { const r = canvas.getBoundingClientRect(); return [ev.clientX - r.left, ev.clientY - r.top]; };
export const imageToClient = (x, y) => { const r = canvas.getBoundingClientRect(); const c = toCanvas([x, y]); return [r.left + c[0], r.top + c[1]]; };

export function fit() {
  const im = S.images[S.current];
  const [w, h] = size;
  S.view.scale = Math.min(w / im.width, h / im.height);
  S.view.ox = (w - im.width * S.view.scale) / 2;
  S.view.oy = (h - im.height * S.view.scale) / 2;
  S.view.fitted = true;
  draw();
}

export function zoom(factor, cx, cy) {
  if (cx === undefined) { cx = size[0] / 2; cy = size[1] / 2; }
  const v = S.view;
  const s = Math.min(40, Math.max(0.02, v.scale * factor));
  v.ox = cx - (cx - v.ox) * (s / v.scale);
  v.oy = cy - (cy - v.oy) * (s / v.scale);
  v.scale = s;
  v.fitted = false;
  draw();
}

export function pan(ox, oy) {
  S.view.ox = ox;
  S.view.oy = oy;
  S.view.fitted = false;
  draw();
}

// The canvas follows its box (window resize, the header wrapping): a fitted view is fitted
// again; a zoomed one keeps its zoom and the image point at the centre stays at the centre.
export function resize() {
  const r = canvas.getBoundingClientRect();
  const d = window.devicePixelRatio || 1;
  canvas.width = Math.max(1, Math.round(r.width * d));
  canvas.height = Math.max(1, Math.round(r.height * d));
  ctx.setTransform(d, 0, 0, d, 0, 0);
  const old = size;
  size = [r.width, r.height];
  canvas.dataset.size = `${Math.round(r.width)}x${Math.round(r.height)}`;  // what the view follows (tests wait for it)
  if (!S.images.length) return;
  if (S.view.fitted || !old[0]) { fit(); return; }
  S.view.ox += (size[0] - old[0]) / 2;
  S.view.oy += (size[1] - old[1]) / 2;
  draw();
}

function loaded(url) {
  const img = new Image();
  img.onload = draw;
  img.src = url;
  return img;
}

const ready = (img) => img && img.complete && img.naturalWidth > 0;

export function showImage(i) {
  S.current = i;
  const im = S.images[i];
  bitmaps[im.name] = bitmaps[im.name] || { preview: loaded(im.preview || im.url), full: null };
  for (const k of [i + 1, i - 1]) {  // the neighbours' previews, for the arrow keys
    const nb = S.images[(k + S.images.length) % S.images.length];
    bitmaps[nb.name] = bitmaps[nb.name] || { preview: loaded(nb.preview || nb.url), full: null };
  }
  fit();
}

// the picture of the image shown at the view's zoom: its preview (any size, drawn over the
// image's whole extent) until the zoom asks for more pixels than it has, then the photo itself
function picture(im) {
  const b = bitmaps[im.name];
  if (!b) return null;
  const short = ready(b.preview) && b.preview.naturalWidth < im.width * S.view.scale * (window.devicePixelRatio || 1);
  if (short && !b.full) b.full = loaded(im.url);
  if (ready(b.full)) return b.full;
  return ready(b.preview) ? b.preview : null;
}

function dot(p, color, r, label, ring) {
  const c = toCanvas(p);
  ctx.beginPath();
  ctx.arc(c[0], c[1], r, 0, 2 * Math.PI);
  ctx.fillStyle = color;
  ctx.fill();
  ctx.lineWidth = ring ? 3 : 1.5;
  ctx.strokeStyle = ring ? COLOR.selected : "#fff";
  ctx.stroke();
  if (label) {
    ctx.font = "bold 12px system-ui, sans-serif";
    ctx.lineWidth = 3;
    ctx.strokeStyle = "#000";
    ctx.strokeText(label, c[0] + r + 2, c[1] - r - 2);
    ctx.fillStyle = "#fff";
    ctx.fillText(label, c[0] + r + 2, c[1] - r - 2);
  }
}

function segment(a, b, color, width, dash) {
  const ca = toCanvas(a), cb = toCanvas(b);
  ctx.beginPath();
  ctx.moveTo(ca[0], ca[1]);
  ctx.lineTo(cb[0], cb[1]);
  ctx.setLineDash(dash || []);
  ctx.strokeStyle = color;
  ctx.lineWidth = width;
  ctx.stroke();
  ctx.setLineDash([]);
}

function drawPairs(n) {
  for (const p of S.auto) {
    if (p.A[n] && p.B[n] && !isExcluded(p)) segment(p.A[n], p.B[n], COLOR.auto, 1.2);
  }
  for (const e of S.excluded) {  // grey: a click in Remove pairs mode restores one
    if (e.A[n] && e.B[n]) segment(e.A[n], e.B[n], COLOR.excluded, 2);
    else if (e.A[n] || e.B[n]) dot(e.A[n] || e.B[n], COLOR.excluded, 3);
  }
}

function outline(P, color, width, dash) {
  ctx.beginPath();
  P.forEach((p, k) => { const c = toCanvas(p); k ? ctx.lineTo(c[0], c[1]) : ctx.moveTo(c[0], c[1]); });
  ctx.closePath();
  ctx.setLineDash(dash || []);
  ctx.lineWidth = width;
  ctx.strokeStyle = color;
  ctx.stroke();
  ctx.setLineDash([]);
}

function drawPolygon(n, g) {
  const P = (S.polygons[n] || {})[g];
  if (!P || !P.length) return;
  const sel = S.sel && S.sel.image === n && S.sel.g === g ? S.sel : null;
  const active = S.mode === g;
  ctx.beginPath();
  P.forEach((p, k) => { const c = toCanvas(p); k ? ctx.lineTo(c[0], c[1]) : ctx.moveTo(c[0], c[1]); });
  ctx.closePath();
  ctx.globalAlpha = 0.18;
  ctx.fillStyle = COLOR[g];
  ctx.fill();
  ctx.globalAlpha = 1;
  if (sel && sel.kind === "polygon") outline(P, COLOR.selected, 6);
  outline(P, COLOR[g], active ? 2.5 : 1.5);
  P.forEach((p, k) => {
    const c = toCanvas(p);
    const big = sel && sel.kind === "vertex" && sel.k === k;
    const h = big ? 6 : 4;
    ctx.fillStyle = big ? COLOR.selected : active ? "#fff" : COLOR[g];
    ctx.fillRect(c[0] - h, c[1] - h, 2 * h, 2 * h);
    ctx.strokeStyle = COLOR[g];
    ctx.lineWidth = 1.5;
    ctx.strokeRect(c[0] - h, c[1] - h, 2 * h, 2 * h);
  });
  const c = toCanvas(P[0]);
  ctx.font = "bold 16px system-ui, sans-serif";
  ctx.fillStyle = COLOR[g];
  ctx.fillText(g, c[0] + 8, c[1] - 8);
}

function drawLines(n) {
  (S.lines[n] || [[], [], []]).forEach((segs, d) => {
    segs.forEach((sg, k) => {
      if (S.sel && S.sel.kind === "line" && S.sel.image === n && S.sel.d === d && S.sel.k === k) {
        segment([sg[0], sg[1]], [sg[2], sg[3]], COLOR.selected, 7);
      }
      segment([sg[0], sg[1]], [sg[2], sg[3]], LINE_COLORS[d], S.mode === `line${d}` ? 3 : 2);
    });
  });
  if (S.pending && S.pending.image === n) dot(S.pending.p, LINE_COLORS[S.pending.d], 4, "");
}

export function draw() {
  const [w, h] = size;
  ctx.clearRect(0, 0, w, h);
  if (!S.images.length) return;
  const im = S.images[S.current];
  const n = name();
  const bm = picture(im);
  if (bm) {
    ctx.imageSmoothingEnabled = S.view.scale * (bm.naturalWidth / im.width) < 2;
    ctx.drawImage(bm, S.view.ox, S.view.oy, im.width * S.view.scale, im.height * S.view.scale);
    canvas.dataset.drawn = bm === bitmaps[n].full || bm.src.endsWith(im.url) ? "photo" : "preview";
  }
  drawPairs(n);
  for (const [g, P] of Object.entries(S.proposed[n] || {})) outline(P, COLOR[g], 2, [8, 5]);
  for (const g of GROUPS) drawPolygon(n, g);
  drawLines(n);
  S.pairs.forEach((pr, k) => {
    const sel = S.sel && S.sel.kind === "pair" && S.sel.k === k;
    const big = k === S.active || sel ? 6 : 4.5;
    if (pr.A[n]) dot(pr.A[n], COLOR.A, big, `${k + 1}A`, sel);
    if (pr.B[n]) dot(pr.B[n], COLOR.B, big, `${k + 1}B`, sel);
  });
}
