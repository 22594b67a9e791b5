// The help panel: every mouse action, every shortcut (the table the key handler uses), and
// what to label in each scenario.

export const MOUSE = [
  ["click", "Polygon A / B: add a vertex after the last one (it becomes the selection)"],
  ["click a vertex", "Polygon A / B: select it"],
  ["drag a vertex", "Polygon A / B: move it"],
  ["right-click a vertex", "Polygon A / B: delete it"],
  ["shift-click inside a polygon", "Polygon A / B: select the whole polygon"],
  ["shift-drag inside a polygon", "Polygon A / B: move the whole polygon"],
  ["click", "Pair: A point / B point: put the active pair's A or B point here (a new pair if none is active)"],
  ["click, click", "Line 1 / 2 / 3: the two ends of an edge along that direction"],
  ["shift-click a line", "Line 1 / 2 / 3: select it"],
  ["right-click a line", "Line 1 / 2 / 3: delete it"],
  ["click a line", "Remove pairs: exclude a green automatic pair, or restore a grey excluded one"],
  ["drag (elsewhere)", "pan the image"],
  ["wheel", "zoom about the cursor"],
  ["click a thumbnail", "show that image"],
  ["Propose outlines (button)", "moving: recon's outline of the moved object, dashed, in every photo left without one"],
  ["Accept (button)", "a dashed proposed outline becomes this image's polygon"],
];

export const SCENARIOS = {
  similar: [
    "A and B: two objects of one shape up to scale (two copies; a block and a box). Outline each in every image that shows it.",
    "Find pairs matches their texture; remove wrong pairs, and click manual pairs (the same corner on A and on B) where texture is scarce.",
  ],
  affine: [
    "A and B: two objects related by a 3-D affine map (one a stretched or sheared copy of the other). Outline each in every image that shows it.",
    "Find pairs matches their texture; remove wrong pairs, and click manual pairs where texture is scarce.",
  ],
  mirror: [
    "A: an object; B: its mirror image (in a mirror, or the other half of a symmetric facade). Outline both in the same images.",
    "Pairs are found between the two outlines of one image; a manual pair is a point and its mirror image.",
  ],
  moving: [
    "images/before/ and images/after/ hold photos from the same fixed cameras. Outline the object as A in the before photos and as B in the after photos, the static background left out.",
    "Or press Propose outlines and Accept recon's (dashed) where it fits; recon run proposes one for any photo left without. A manual pair is one point of the object before and after the motion.",
  ],
  vanishing: [
    "Three scene directions at right angles (a building's edges): draw two or more edges per direction with Line 1 / 2 / 3, in two or more images,",
    "or outline the building as A in every image and press Find lines, which fills Line 1 / 2 / 3 with the edges recon finds.",
  ],
};

const el = (tag, text, cls) => { const e = document.createElement(tag); if (text !== undefined) e.textContent = text; if (cls) e.className = cls; return e; };

function table(rows) {
  const t = el("table");
  for (const [keys, what] of rows) {
    const tr = el("tr");
    const th = el("th");
    keys.split(" / ").forEach((k, i) => { if (i) th.append(" / "); th.append(el("kbd", k)); });
    tr.append(th, el("td", what));
    t.append(tr);
  }
  return t;
}

// fills the #help panel; shortcuts [{label, what}] (label "Ctrl-Z / Ctrl-Y"), scenario the current one
export function renderHelp(panel, shortcuts, scenario) {
  panel.replaceChildren(el("h2", "Help"), el("p", "Press ? or Escape to close. Shortcuts work whatever has focus, except in text fields."));
  panel.append(el("h3", "Mouse"), table(MOUSE));
  panel.append(el("h3", "Keys"), table(shortcuts.map((s) => [s.label, s.what])));
  panel.append(el("h3", "What to label"));
  const dl = el("dl");
  for (const [s, lines] of Object.entries(SCENARIOS)) {
    const dt = el("dt", s, s === scenario ? "current" : "");
    const dd = el("dd", undefined, s === scenario ? "current" : "");
    dd.dataset.scenario = s;
    lines.forEach((line, i) => { if (i) dd.append(el("br")); dd.append(line); });
    dl.append(dt, dd);
  }
  panel.append(dl);
}

// the current scenario's two lines, for the side panel
export function scenarioLines(box, scenario) {
  box.replaceChildren();
  (SCENARIOS[scenario] || []).forEach((line, i) => { if (i) box.append(el("br")); box.append(line); });
}
