// Editing the document: every edit goes through edit() (undo, redo, "unsaved"), and Delete
// acts on the selection alone, which is always drawn highlighted.
import { History } from "./history.js";
import { GROUPS, S, excludedNow, name, pairKey, polygon, restore, round2, snapshot } from "./state.js";
import { draw, toCanvas, toImage } from "./view.js";

export const history = new History();
// filled by label.js: after any change of the document (lists, the check, the buttons)
export const hooks = { changed: () => {}, say: () => {} };
const HIT_PX = 8;

export function edit(what, fn) {
  history.push(snapshot(), what);
  fn();
  hooks.changed();
}

export function undo() {
  const e = history.undo(snapshot());
  if (!e) { hooks.say("Nothing to undo."); return; }
  restore(e.snap);
  hooks.changed();
  hooks.say(`Undone: ${e.what}.`);
}

export function redo() {
  const e = history.redo(snapshot());
  if (!e) { hooks.say("Nothing to redo."); return; }
  restore(e.snap);
  hooks.changed();
  hooks.say(`Redone: ${e.what}.`);
}

// ---- what is under the cursor -------------------------------------------------------------
export function vertexAt(c, g) {
  const P = polygon(g) || [];
  for (let k = P.length - 1; k >= 0; k--) {
    const v = toCanvas(P[k]);
    if (Math.hypot(v[0] - c[0], v[1] - c[1]) <= HIT_PX) return k;
  }
  return -1;
}

export function insidePolygon(P, p) {
  let inside = false;
  for (let i = 0, j = P.length - 1; i < P.length; j = i++) {
    if ((P[i][1] > p[1]) !== (P[j][1] > p[1]) &&
        p[0] < ((P[j][0] - P[i][0]) * (p[1] - P[i][1])) / (P[j][1] - P[i][1]) + P[i][0]) inside = !inside;
  }
  return inside;
}

function segmentDistance(p, a, b) {
  const dx = b[0] - a[0], dy = b[1] - a[1];
  const t = Math.max(0, Math.min(1, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / (dx * dx + dy * dy || 1)));
  return Math.hypot(p[0] - a[0] - t * dx, p[1] - a[1] - t * dy);
}

// the index of the segment in `segs` ([[x1, y1, x2, y2], ...] or [[a, b], ...]) nearest to canvas point c, or -1
function nearest(c, segs) {
  let best = -1, bestD = HIT_PX;
  segs.forEach((sg, k) => {
    if (!sg) return;
    const d = segmentDistance(c, toCanvas(sg[0]), toCanvas(sg[1]));
    if (d < bestD) { bestD = d; best = k; }
  });
  return best;
}

export function lineAt(c, d) {
  const segs = ((S.lines[name()] || [[], [], []])[d]).map((s) => [[s[0], s[1]], [s[2], s[3]]]);
  return nearest(c, segs);
}

// onto the image's pixel centres, 0 .. width - 1 (a click on a border pixel's outer half)
export function clampToImage(p) {
  const im = S.images[S.current];
  return [round2(Math.min(im.width - 1, Math.max(0, p[0]))), round2(Math.min(im.height - 1, Math.max(0, p[1])))];
}

// ---- the selection ------------------------------------------------------------------------
export function describe(sel) {
  if (!sel) return "";
  if (sel.kind === "vertex") return `vertex ${sel.k + 1} of polygon ${sel.g} in ${sel.image}`;
  if (sel.kind === "polygon") return `polygon ${sel.g} in ${sel.image}`;
  if (sel.kind === "pair") return `manual pair ${sel.k + 1}`;
  return `line ${sel.k + 1} of direction ${sel.d + 1} in ${sel.image}`;
}

export function select(sel) {
  S.sel = sel;
  if (sel && sel.kind === "pair") S.active = sel.k;
  hooks.changed(false);
}

// Delete: the selection, and nothing else
export function deleteSelection() {
  const sel = S.sel;
  if (!sel) {
    hooks.say("Nothing is selected: click a vertex, shift-click inside a polygon or a line, or select a pair first.", "error");
    return;
  }
  const what = describe(sel);
  edit(`delete ${what}`, () => {
    if (sel.kind === "vertex") {
      const P = polygon(sel.g, false, sel.image);
      P.splice(sel.k, 1);
      if (!P.length) delete S.polygons[sel.image][sel.g];
    } else if (sel.kind === "polygon") {
      delete S.polygons[sel.image][sel.g];
    } else if (sel.kind === "pair") {
      S.pairs.splice(sel.k, 1);
      if (S.active >= sel.k) S.active = S.active === sel.k ? -1 : S.active - 1;
    } else {
      S.lines[sel.image][sel.d].splice(sel.k, 1);
    }
    S.sel = null;
  });
  hooks.say(`Deleted ${what}.`);
}

// ---- edits by the mouse -------------------------------------------------------------------
export function newPair() {
  edit("new pair", () => {
    S.pairs.push({ A: {}, B: {} });
    S.active = S.pairs.length - 1;
    S.sel = { kind: "pair", k: S.active };
  });
}

function togglePair(c) {
  const n = name();
  const shown = S.auto.filter((p) => p.A[n] && p.B[n] && !S.excluded.some((e) => e.key === pairKey(p)));
  const greys = S.excluded.map((e) => (e.A[n] && e.B[n] ? [e.A[n], e.B[n]] : null));
  const g = nearest(c, greys);
  if (g >= 0) {  // a grey (excluded) pair under the cursor: restore it
    edit("restore an excluded pair", () => { S.excluded.splice(g, 1); });
    hooks.say(`Restored an excluded pair; ${excludedNow()}.`);
    return;
  }
  const k = nearest(c, shown.map((p) => [p.A[n], p.B[n]]));
  if (k < 0) { hooks.say("No automatic pair there: click on a green (or grey) line.", "error"); return; }
  const p = shown[k];
  edit("exclude an automatic pair", () => { S.excluded.push({ A: p.A, B: p.B, key: pairKey(p) }); });
  hooks.say(`Excluded an automatic pair (now grey); ${excludedNow()}.`);
}

function addLineEnd(q) {
  const d = Number(S.mode.slice(4));
  const n = name();
  if (S.pending && S.pending.image === n && S.pending.d === d) {
    const a = S.pending.p;
    edit(`draw a line of direction ${d + 1}`, () => {
      S.lines[n] = S.lines[n] || [[], [], []];
      S.lines[n][d].push([...a, ...q]);
      S.sel = { kind: "line", image: n, d, k: S.lines[n][d].length - 1 };
      S.pending = null;
    });
  } else {
    S.pending = { image: n, d, p: q };
    hooks.say("First end placed: click the other end of the edge.");
    draw();
  }
}

// a click (press and release without moving) at canvas point c; shift: select instead of add
export function click(c, shift) {
  const im = S.images[S.current];
  const p = toImage(c[0], c[1]);
  const n = name();
  if (S.mode === "prune") { togglePair(c); return; }
  if (S.mode.startsWith("line") && shift) {
    const d = Number(S.mode.slice(4)), k = lineAt(c, d);
    if (k >= 0) select({ kind: "line", image: n, d, k });
    else hooks.say(`No line of direction ${d + 1} there to select.`, "error");
    return;
  }
  if (GROUPS.includes(S.mode) && shift) {
    const P = polygon(S.mode);
    if (P && P.length >= 3 && insidePolygon(P, p)) select({ kind: "polygon", image: n, g: S.mode });
    else hooks.say(`Shift-click inside polygon ${S.mode} to select it.`, "error");
    return;
  }
  if (p[0] < -0.5 || p[1] < -0.5 || p[0] > im.width - 0.5 || p[1] > im.height - 0.5) {
    hooks.say("That click is outside the image.", "error");
    return;
  }
  const q = clampToImage(p);
  if (GROUPS.includes(S.mode)) {
    const g = S.mode;
    edit(`add a vertex to polygon ${g}`, () => {
      const P = polygon(g, true);
      P.push(q);
      S.sel = { kind: "vertex", image: n, g, k: P.length - 1 };
    });
  } else if (S.mode === "pairA" || S.mode === "pairB") {
    const g = S.mode === "pairA" ? "A" : "B";
    edit(`place the ${g} point of a pair`, () => {
      if (S.active < 0) { S.pairs.push({ A: {}, B: {} }); S.active = S.pairs.length - 1; }
      S.pairs[S.active][g][n] = q;
      S.sel = { kind: "pair", k: S.active };
    });
  } else if (S.mode.startsWith("line")) {
    addLineEnd(q);
  }
}

// right-click: delete the vertex (polygon modes) or the line (line modes) under the cursor
export function rightClick(c) {
  const n = name();
  if (S.mode.startsWith("line")) {
    const d = Number(S.mode.slice(4)), k = lineAt(c, d);
    if (k < 0) { hooks.say(`No line of direction ${d + 1} there to delete.`, "error"); return; }
    edit(`delete line ${k + 1} of direction ${d + 1} in ${n}`, () => { S.lines[n][d].splice(k, 1); S.sel = null; });
    return;
  }
  if (!GROUPS.includes(S.mode)) return;
  const g = S.mode, k = vertexAt(c, g);
  if (k < 0) { hooks.say(`No vertex of polygon ${g} there to delete.`, "error"); return; }
  edit(`delete vertex ${k + 1} of polygon ${g} in ${n}`, () => {
    const P = polygon(g);
    P.splice(k, 1);
    if (!P.length) delete S.polygons[n][g];
    S.sel = null;
  });
}

// the proposed outline of this image (dashed) becomes its polygon
export function acceptProposal() {
  const n = name();
  const prop = S.proposed[n] || {};
  const groups = Object.keys(prop);
  if (!groups.length) { hooks.say("This image has no proposed outline to accept.", "error"); return; }
  edit(`accept the proposed polygon ${groups.join(" and ")}`, () => {
    for (const g of groups) polygon(g, true).splice(0, Infinity, ...prop[g].map((p) => clampToImage(p)));
    delete S.proposed[n];
  });
  hooks.say(`Accepted the proposed polygon ${groups.join(" and ")} in ${n}.`);
}
