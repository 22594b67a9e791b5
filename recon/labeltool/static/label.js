// recon label: outline objects A and B, click manual pairs, review the automatic pairs, save
// labels.json and run `recon run` on it. Plain JavaScript modules, no network beyond this
// tool's own server.
import { acceptProposal, click, clampToImage, deleteSelection, describe, edit, history, hooks, insidePolygon,
  newPair, redo, rightClick, select, undo, vertexAt } from "./edit.js";
import { renderHelp, scenarioLines } from "./help.js";
import { GROUPS, S, count, dirty, documentSnapshot, excludedNow, labelsDocument, load, name, polygon,
  snapshot } from "./state.js";
import { canvas, draw, fit, imageToClient, local, pan, resize, showImage, toImage, zoom } from "./view.js";

const $ = (id) => document.getElementById(id);
const SEARCH = { pairs: "pair search", lines: "line search", outlines: "outline proposal", run: "run" };

// ---- the status line: the message of the last action, cleared by the next one -------------
let said = 0;
function say(text, kind) {
  const el = $("status");
  el.textContent = text;
  el.className = kind || "";
  return ++said;
}
// a later message of the action that said `token`, unless another action has spoken since
const sayIf = (token, text, kind) => { if (token === said) say(text, kind); };
hooks.say = say;

// an action of the user: the previous action's message goes
const act = (fn) => (...args) => { say(""); return fn(...args); };

// ---- keys: one table for the handler and the help ---------------------------------------
const lineMode = () => setMode(S.mode.startsWith("line") ? `line${(Number(S.mode.slice(4)) + 1) % 3}` : "line0");
const step = (d) => showImageAt((S.current + d + S.images.length) % S.images.length);
const SHORTCUTS = [
  { keys: ["a"], label: "a", what: "Polygon A mode", run: () => setMode("A") },
  { keys: ["b"], label: "b", what: "Polygon B mode", run: () => setMode("B") },
  { keys: ["1"], label: "1", what: "Pair: A point mode", run: () => setMode("pairA") },
  { keys: ["2"], label: "2", what: "Pair: B point mode", run: () => setMode("pairB") },
  { keys: ["l"], label: "l", what: "Line 1 mode; again: Line 2, Line 3", run: lineMode },
  { keys: ["r"], label: "r", what: "Remove pairs mode", run: () => setMode("prune") },
  { keys: ["n"], label: "n", what: "new manual pair (Pair: A point mode)", run: () => { newPair(); if (!S.mode.startsWith("pair")) setMode("pairA"); } },
  { keys: ["Delete", "Backspace"], label: "Delete / Backspace", what: "delete the selection (drawn in yellow)", run: deleteSelection },
  { keys: ["Escape"], label: "Escape", what: "clear the selection and a line's first end; close the help", run: escape },
  { keys: ["Ctrl+z"], label: "Ctrl-Z", what: "undo the last edit", run: undo },
  { keys: ["Ctrl+Shift+z", "Ctrl+y"], label: "Ctrl-Shift-Z / Ctrl-Y", what: "redo", run: redo },
  { keys: ["Ctrl+s"], label: "Ctrl-S", what: "save labels.json", run: () => save() },
  { keys: ["Ctrl+Enter"], label: "Ctrl-Enter", what: "run recon run (saves first)", run: () => runPipeline() },
  { keys: ["f"], label: "f", what: "fit the image to the window", run: fit },
  { keys: ["+", "="], label: "+", what: "zoom in", run: () => zoom(1.25) },
  { keys: ["-"], label: "-", what: "zoom out", run: () => zoom(0.8) },
  { keys: ["ArrowRight", "ArrowDown", "PageDown"], label: "→ / ↓", what: "next image", run: () => step(1) },
  { keys: ["ArrowLeft", "ArrowUp", "PageUp"], label: "← / ↑", what: "previous image", run: () => step(-1) },
  { keys: ["?"], label: "?", what: "show or hide this help", run: () => toggleHelp() },
];

function combo(ev) {
  const ctrl = ev.ctrlKey || ev.metaKey;
  const k = ev.key.length === 1 ? ev.key.toLowerCase() : ev.key;
  return (ctrl ? "Ctrl+" : "") + (ev.shiftKey && (ctrl || ev.key.length > 1) ? "Shift+" : "") + k;
}

const isTextField = (t) => t && (t.isContentEditable || t.tagName === "TEXTAREA" ||
  (t.tagName === "INPUT" && !["button", "checkbox", "radio", "range", "submit", "reset", "file", "color"].includes(t.type)));

// on the document, first: a shortcut works whatever has focus (the scenario menu, a button), but
// not while typing in a text field
document.addEventListener("keydown", (ev) => {
  if (isTextField(ev.target) || !S.images.length) return;
  const c = combo(ev);
  const s = SHORTCUTS.find((x) => x.keys.includes(c));
  if (!s) return;
  ev.preventDefault();
  ev.stopPropagation();
  if (ev.target instanceof HTMLElement && ev.target.tagName === "SELECT") ev.target.blur();
  act(s.run)();
}, true);

// ---- after every change ---------------------------------------------------------------------
function changed(documentChanged = true) {
  draw();
  listPairs();
  listImages();
  showButtons();
  if (documentChanged) scheduleCheck();
}
hooks.changed = changed;

function setMode(m) {
  S.mode = m;
  S.pending = null;
  document.querySelectorAll("[data-mode]").forEach((b) => b.classList.toggle("active", b.dataset.mode === m));
  draw();
}

function showImageAt(i) {
  if (S.sel && S.sel.image !== undefined && S.sel.image !== S.images[i].name) S.sel = null;  // no longer visible
  S.pending = null;
  showImage(i);
  changed(false);
}

function escape() {
  if (!$("help").hidden) { toggleHelp(false); return; }
  S.sel = null;
  S.pending = null;
  changed(false);
}

function toggleHelp(show) {
  const h = $("help");
  h.hidden = show === undefined ? !h.hidden : !show;
  if (!h.hidden) renderHelp(h, SHORTCUTS, S.scenario);
}

function showButtons() {
  $("undo").disabled = !history.canUndo;
  $("undo").title = history.canUndo ? `undo: ${history.nextUndo} (Ctrl-Z)` : "nothing to undo (Ctrl-Z)";
  $("redo").disabled = !history.canRedo;
  $("redo").title = history.canRedo ? `redo: ${history.nextRedo} (Ctrl-Shift-Z)` : "nothing to redo (Ctrl-Shift-Z)";
  const what = describe(S.sel);
  $("delete").disabled = !S.sel;
  $("delete").title = S.sel ? `delete ${what} (Delete)` : "select a vertex, polygon, pair or line first";
  $("selection").textContent = S.sel ? `selected: ${what}` : "";
  $("accept").hidden = !Object.keys(S.proposed[name()] || {}).length;
  const busy = S.job ? `the ${SEARCH[S.job.kind]} is running` : null;
  $("find-pairs").disabled = !!busy;
  $("find-pairs").textContent = S.scenario === "vanishing" ? "Find lines" : "Find pairs";
  $("propose").hidden = S.scenario !== "moving";
  $("propose").disabled = !!busy;
  const blocked = busy || S.problem || S.refusal;
  $("run").disabled = !!blocked;
  $("run").title = blocked || `run recon run on the labels (saved first) into ${S.out} (Ctrl-Enter)`;
  scenarioLines($("scenario-help"), S.scenario);
  document.title = `${dirty() ? "* " : ""}recon label`;
}

// ---- the mouse ------------------------------------------------------------------------------
canvas.addEventListener("mousedown", act((ev) => {
  if (ev.button !== 0) return;
  const c = local(ev);
  const g = GROUPS.includes(S.mode) ? S.mode : null;
  const k = g ? vertexAt(c, g) : -1;
  const P = g ? polygon(g) : null;
  let kind = "pan";
  if (k >= 0) kind = "vertex";
  else if (ev.shiftKey && P && P.length >= 3 && insidePolygon(P, toImage(c[0], c[1]))) kind = "polygon";
  S.press = { kind, g, k, start: c, last: c, moved: false, shift: ev.shiftKey, ox: S.view.ox, oy: S.view.oy };
}));

window.addEventListener("mousemove", (ev) => {
  const pr = S.press;
  if (!pr) return;
  const c = local(ev);
  if (!pr.moved && Math.hypot(c[0] - pr.start[0], c[1] - pr.start[1]) > 3) {
    pr.moved = true;
    if (pr.kind !== "pan") {  // one undo step for the whole drag
      const what = pr.kind === "vertex" ? `move vertex ${pr.k + 1} of polygon ${pr.g}` : `move polygon ${pr.g}`;
      history.push(snapshot(), what);
      S.sel = pr.kind === "vertex" ? { kind: "vertex", image: name(), g: pr.g, k: pr.k } : { kind: "polygon", image: name(), g: pr.g };
    }
  }
  if (!pr.moved) return;
  if (pr.kind === "vertex") {
    polygon(pr.g)[pr.k] = clampToImage(toImage(c[0], c[1]));
    draw();
  } else if (pr.kind === "polygon") {
    const dx = (c[0] - pr.last[0]) / S.view.scale, dy = (c[1] - pr.last[1]) / S.view.scale;
    const P = polygon(pr.g);
    P.forEach((v, i) => { P[i] = clampToImage([v[0] + dx, v[1] + dy]); });
    draw();
  } else {
    pan(pr.ox + c[0] - pr.start[0], pr.oy + c[1] - pr.start[1]);
  }
  pr.last = c;
});

window.addEventListener("mouseup", () => {
  const pr = S.press;
  S.press = null;
  if (!pr) return;
  if (!pr.moved && pr.kind === "vertex") select({ kind: "vertex", image: name(), g: pr.g, k: pr.k });
  else if (!pr.moved) click(pr.start, pr.shift);
  else if (pr.kind !== "pan") changed();
});

canvas.addEventListener("contextmenu", act((ev) => { ev.preventDefault(); rightClick(local(ev)); }));
canvas.addEventListener("wheel", (ev) => {
  ev.preventDefault();
  const c = local(ev);
  zoom(Math.exp(-ev.deltaY * 0.0015), c[0], c[1]);
}, { passive: false });

// ---- side panels ----------------------------------------------------------------------------
function listImages() {
  const nav = $("images");
  if (nav.children.length !== S.images.length) {
    nav.replaceChildren();
    S.images.forEach((im, i) => {
      const b = document.createElement("button");
      b.dataset.index = i;
      b.title = im.name;
      b.innerHTML = `<img loading="lazy" alt="" src="${im.thumb || im.url}"><small></small>`;
      b.onclick = act(() => showImageAt(i));
      nav.appendChild(b);
    });
  }
  [...nav.children].forEach((b, i) => {
    const n = S.images[i].name;
    const p = S.polygons[n] || {};
    const marks = GROUPS.filter((g) => p[g] && p[g].length).join(" ");
    b.className = i === S.current ? "current" : "";
    b.querySelector("small").textContent = `${n}${marks ? "  [" + marks + "]" : ""}`;
  });
}

function button(text, title, fn) {
  const b = document.createElement("button");
  b.textContent = text;
  b.title = title;
  b.onclick = act(fn);
  return b;
}

function listPairs() {
  const ol = $("pairs");
  ol.replaceChildren();
  S.pairs.forEach((pr, k) => {
    const na = Object.keys(pr.A).length, nb = Object.keys(pr.B).length;
    const li = document.createElement("li");
    const sel = S.sel && S.sel.kind === "pair" && S.sel.k === k;
    li.className = [k === S.active ? "active" : "", sel ? "selected" : "", na < 2 || nb < 2 ? "incomplete" : ""].join(" ").trim();
    li.append(`A in ${count(na, "image")}, B in ${count(nb, "image")} `);
    li.append(button("select", "select this pair: pair clicks go to it, Delete removes it", () => {
      select({ kind: "pair", k });
      if (!S.mode.startsWith("pair")) setMode("pairA");
    }), " ", button("delete", "delete this pair", () => { select({ kind: "pair", k }); deleteSelection(); }));
    ol.appendChild(li);
  });
  const shown = S.auto.filter((p) => !S.excluded.some((e) => e.key && p.tracks && e.key === p.tracks.join("-"))).length;
  $("auto-summary").textContent = (S.auto.length ? `${count(shown, "automatic pair")} (green)` : "no search yet: press Find pairs") +
    `; ${excludedNow()}${S.excluded.length ? " (grey)" : ""}`;
  $("restore-all").hidden = !S.excluded.length;
  const ex = $("excluded");
  ex.replaceChildren();
  S.excluded.forEach((e, k) => {
    const li = document.createElement("li");
    const seen = [...new Set([...Object.keys(e.A), ...Object.keys(e.B)])];
    li.append(`in ${seen.join(", ")} `);
    li.append(button("restore", "restore this pair: recon run uses it again", () => {
      edit("restore an excluded pair", () => { S.excluded.splice(k, 1); });
      say(`Restored an excluded pair; ${excludedNow()}.`);
    }));
    ex.appendChild(li);
  });
}

// ---- the server -----------------------------------------------------------------------------
async function post(url, body) {
  const r = await fetch(url, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
  let data = {};
  try { data = await r.json(); } catch (e) { data = { error: `${r.status} ${r.statusText}` }; }
  if (!r.ok) throw new Error(data.error || `${r.status} ${r.statusText}`);
  return data;
}

// whether the document can be saved and run, as the server (recon run's own checks) says
let checks = 0, checkTimer = null;
function scheduleCheck() {
  clearTimeout(checkTimer);
  document.body.dataset.checking = "1";  // until the answer is shown (tests wait for it)
  checkTimer = setTimeout(async () => {
    const n = ++checks;
    try {
      const r = await post("/api/check", labelsDocument());
      if (n !== checks) return;  // a later check is on its way
      S.problem = r.problem;
      S.refusal = r.refusal;
    } catch (e) {
      S.problem = `The server did not answer (${e.message}).`;
    }
    showButtons();
    delete document.body.dataset.checking;
  }, 150);
}

async function save() {
  const doc = labelsDocument(), snap = documentSnapshot();
  const t = say("Saving ...");
  try {
    const r = await post("/api/labels", doc);
    S.saved = snap;
    S.problem = null;
    S.refusal = r.refusal;
    showButtons();
    sayIf(t, r.refusal ? `Saved ${r.saved}, but ${r.refusal}` : `Saved ${r.saved}.`, r.refusal ? "warn" : "ok");
    return true;
  } catch (e) {
    sayIf(t, `Not saved: ${e.message}`, "error");
    return false;
  }
}

function progress(text, kind, log) {
  $("progress").textContent = text;
  $("progress").className = kind || "";
  if (log) {
    $("log").textContent = log.join("\n");
    $("log").scrollTop = $("log").scrollHeight;  // the latest line in view
  }
}

async function follow(job, kind) {
  S.job = { id: job, kind };
  showButtons();
  progress(`${SEARCH[kind]}: starting ...`, "", []);
  try {
    for (;;) {
      await new Promise((ok) => setTimeout(ok, 400));
      const j = await (await fetch(`/api/jobs/${job}`)).json();
      if (j.state === "running") { progress(`${SEARCH[kind]}: ${j.message}`, "", j.log); continue; }
      progress("", "", j.log);
      return j;
    }
  } finally {
    S.job = null;
    showButtons();
  }
}

// a job that failed or was cancelled
function ended(kind, j) {
  progress(j.state === "error" ? `The ${SEARCH[kind]} failed: ${j.message}` : `The ${SEARCH[kind]} was cancelled.`, "error");
}

async function findPairs() {
  const kind = S.scenario === "vanishing" ? "lines" : "pairs";
  let job;
  try {
    job = (await post("/api/pairs", labelsDocument())).job;
  } catch (e) {
    say(`The ${SEARCH[kind]} did not start: ${e.message}`, "error");
    return;
  }
  const j = await follow(job, kind);
  if (j.state !== "done") { ended(kind, j); return; }
  if (kind === "lines") {
    const drawn = Object.values(S.lines).some((l) => l.some((d) => d.length));
    if (drawn && !window.confirm("Replace the lines drawn with those recon finds?")) { progress("Lines found; the drawn ones are kept."); return; }
    edit("replace the lines with those found", () => { S.lines = j.lines; S.sel = null; });
    const n = Object.entries(j.lines).map(([im, l]) => `${im}: ${l.map((d) => d.length).join("/")}`).join(", ");
    progress(`Lines found (segments per direction: ${n}); right-click a wrong one to delete it, then save.`, "ok");
    return;
  }
  S.auto = j.pairs;
  setMode("prune");
  changed(false);
  progress(S.auto.length ? `${count(S.auto.length, "automatic pair")} found (green); a click on one in Remove pairs mode excludes it.`
    : "No automatic pair found: outline the objects more generously, or click manual pairs.", S.auto.length ? "ok" : "error");
}

// moving: recon's outline of the moved object in each photo left without one, drawn dashed
// until the user accepts it (one undo step, so that undoing an earlier edit keeps it)
async function proposeOutlines() {
  let job;
  try {
    job = (await post("/api/outlines", labelsDocument())).job;
  } catch (e) {
    say(`The outline proposal did not start: ${e.message}`, "error");
    return;
  }
  const j = await follow(job, "outlines");
  if (j.state !== "done") { ended("outlines", j); return; }
  const photos = Object.keys(j.outlines);
  if (!photos.length) {
    progress("recon found no outline of a moved object in the photos left without one: outline it yourself.", "error");
    return;
  }
  edit("propose outlines", () => {
    for (const [n, o] of Object.entries(j.outlines)) S.proposed[n] = { ...(S.proposed[n] || {}), ...o };
  });
  if (!S.proposed[name()]) showImageAt(S.images.findIndex((im) => im.name === photos[0]));
  progress(`Outlines proposed in ${count(photos.length, "photo")} (dashed): Accept makes one the photo's polygon; ` +
    "or draw your own.", "ok");
}

async function runPipeline() {
  if (S.job) { say(`Wait for the ${SEARCH[S.job.kind]} to finish.`, "error"); return; }
  if (dirty() && !(await save())) return;
  if (S.refusal) { say(S.refusal, "error"); return; }
  let job;
  try {
    job = (await post("/api/run", {})).job;
  } catch (e) {
    say(`The run did not start: ${e.message}`, "error");
    return;
  }
  const j = await follow(job, "run");
  if (j.state !== "done") { ended("run", j); return; }
  const k = j.log.find((l) => l.startsWith("recon: K = ")) || "finished";
  progress(`Run finished: ${k.replace(/^recon: /, "")}`, "ok");
  showReport("/results/report.html");
}

function showReport(url) {
  $("report").hidden = !url;
  if (url) $("report").href = `${url}?t=${Date.now()}`;
}

// ---- start ----------------------------------------------------------------------------------
document.querySelectorAll("[data-mode]").forEach((b) => { b.onclick = act(() => setMode(b.dataset.mode)); });
$("delete").onclick = act(deleteSelection);
$("undo").onclick = act(undo);
$("redo").onclick = act(redo);
$("new-pair").onclick = act(() => { newPair(); if (!S.mode.startsWith("pair")) setMode("pairA"); });
$("accept").onclick = act(acceptProposal);
$("find-pairs").onclick = act(findPairs);
$("propose").onclick = act(proposeOutlines);
$("save").onclick = act(save);
$("run").onclick = act(runPipeline);
$("help-button").onclick = act(() => toggleHelp());
$("restore-all").onclick = act(() => {
  const n = S.excluded.length;
  edit("restore every excluded pair", () => { S.excluded = []; });
  say(`Restored ${count(n, "excluded pair")}.`);
});
$("zoom-in").onclick = () => zoom(1.25);
$("zoom-out").onclick = () => zoom(0.8);
$("zoom-fit").onclick = () => fit();
$("scenario").onchange = act((ev) => {
  const s = ev.target.value;
  edit(`choose the ${s} scenario`, () => { S.scenario = s; });
  ev.target.blur();  // the keys are the page's again
  if (!$("help").hidden) renderHelp($("help"), SHORTCUTS, S.scenario);
});
new ResizeObserver(() => resize()).observe($("stage"));
window.addEventListener("beforeunload", (ev) => { if (dirty()) { ev.preventDefault(); ev.returnValue = ""; } });

fetch("/api/scene").then((r) => r.json()).then((scene) => {
  S.images = scene.images;
  S.labelsPath = scene.labels_path;
  S.out = scene.out;
  const sel = $("scenario");
  for (const s of scene.scenarios) sel.add(new Option(s, s));
  load(scene.labels);
  S.proposed = scene.proposed || {};  // {image: {A|B: polygon}} a server may offer (issue 22)
  S.saved = documentSnapshot();
  S.refusal = scene.refusal;
  sel.value = S.scenario;
  $("labels-path").textContent = scene.labels_path;
  $("out-path").textContent = scene.out;
  showReport(scene.report);
  setMode("A");
  listImages();
  resize();
  showImageAt(0);
  if (scene.labels_problem) say(`labels.json not loaded: ${scene.labels_problem}`, "error");
  scheduleCheck();
  document.body.dataset.ready = "1";
});

// for scripted use and tests: where an image pixel is on the screen, and the state
window.recon = { state: S, labelsDocument, imageToClient, shortcuts: SHORTCUTS, history,
  propose(image, g, P) { S.proposed[image] = { ...(S.proposed[image] || {}), [g]: P }; changed(false); } };
