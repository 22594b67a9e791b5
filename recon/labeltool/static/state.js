// The page's state: the labels document being edited, the automatic pairs of the last search,
// the view and the selection. Coordinates are image pixels (x right, y down).

export const S = {
  images: [], current: 0,
  // the document (what labels.json holds; what undo and redo restore)
  scenario: "affine", polygons: {}, pairs: [], excluded: [], lines: {},
  auto: [],        // the last search's pairs {A, B, tracks}: green unless excluded
  proposed: {},    // {image: {A|B: polygon}}: outlines offered to the user (dashed; Accept)
  pending: null,   // the first end of a line being drawn {image, d, p}
  mode: "A",
  active: -1,      // the manual pair that pair clicks go to
  sel: null,       // what Delete acts on: {kind: vertex|polygon|pair|line, ...}, drawn highlighted
  view: { scale: 1, ox: 0, oy: 0, fitted: true },
  press: null,     // the mouse press being followed
  saved: "",       // documentSnapshot() as last saved (or loaded)
  problem: null,   // why the document cannot be saved (from the server), or null
  refusal: null,   // why `recon run` would refuse it (from the server), or null
  job: null,       // the running job {id, kind}, or null
  labelsPath: "", out: "",
};

export const GROUPS = ["A", "B"];
export const name = () => S.images[S.current].name;
export const round2 = (v) => Math.round(v * 100) / 100;

export function polygon(g, create, image) {
  const n = image || name();
  if (create) {
    S.polygons[n] = S.polygons[n] || {};
    S.polygons[n][g] = S.polygons[n][g] || [];
  }
  return (S.polygons[n] || {})[g];
}

// the document, as "unsaved changes" compares it
export const documentSnapshot = () => JSON.stringify({
  scenario: S.scenario, polygons: S.polygons, pairs: S.pairs, excluded: S.excluded, lines: S.lines,
});
export const dirty = () => documentSnapshot() !== S.saved;

// what undo and redo restore: the document and the outlines proposed
export const snapshot = () => JSON.stringify({ doc: documentSnapshot(), proposed: S.proposed });

export function restore(snap) {
  const { doc, proposed } = JSON.parse(snap);
  Object.assign(S, JSON.parse(doc), { proposed });
  S.sel = null;
  S.pending = null;
  S.active = Math.min(S.active, S.pairs.length - 1);
}

export const pairKey = (p) => (p.tracks ? p.tracks.join("-") : null);

export function isExcluded(p) {
  const k = pairKey(p);
  return k !== null && S.excluded.some((e) => e.key === k);
}

export function labelsDocument() {
  const images = [];
  for (const im of S.images) {
    const p = S.polygons[im.name] || {};
    const polygons = {};
    for (const g of GROUPS) if (p[g] && p[g].length) polygons[g] = p[g];
    const entry = { name: im.name };
    if (Object.keys(polygons).length) entry.polygons = polygons;
    const lines = S.lines[im.name];
    if (lines && lines.some((d) => d.length)) entry.lines = lines;
    if (entry.polygons || entry.lines) images.push(entry);
  }
  const doc = { version: 1, scenario: S.scenario, images };
  const pairs = S.pairs.filter((pr) => Object.keys(pr.A).length || Object.keys(pr.B).length);
  if (pairs.length) doc.pairs = pairs.map((pr) => ({ A: pr.A, B: pr.B }));
  if (S.excluded.length) doc.excluded_pairs = S.excluded.map((e) => ({ A: e.A, B: e.B }));
  return doc;
}

export function load(labels) {
  if (!labels) return;
  S.scenario = labels.scenario || S.scenario;
  for (const e of labels.images || []) {
    if (e.polygons) S.polygons[e.name] = JSON.parse(JSON.stringify(e.polygons));
    if (e.lines) S.lines[e.name] = JSON.parse(JSON.stringify(e.lines));
  }
  S.pairs = (labels.pairs || []).map((p) => ({ A: { ...p.A }, B: { ...p.B } }));
  S.excluded = (labels.excluded_pairs || []).map((p) => ({ A: { ...p.A }, B: { ...p.B } }));
}

// a sentence's count of things: "no image", "1 image", "3 images"
export const count = (n, one, many) => (n === 0 ? `no ${one}` : n === 1 ? `1 ${one}` : `${n} ${many || one + "s"}`);
// how many pairs are excluded now, as the end of a sentence
export const excludedNow = () => (S.excluded.length ? `${count(S.excluded.length, "pair")} excluded` : "none excluded now");
