// recon label: outline objects A and B, click manual pairs, review the automatic pairs, save labels.json.
// Plain JavaScript, no network beyond this tool's own server. Coordinates are image pixels
// (x right, y down); the view maps them to canvas pixels as ox + x * scale.
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const canvas = $("canvas");
  const ctx = canvas.getContext("2d");
  const COLOR = { A: "#e0402a", B: "#2a6ee0", auto: "#18c84a", removed: "#999999" };
  const LINE_COLORS = ["#ff2d2d", "#2dd12d", "#3d7dff"];
  const HIT_PX = 8;
  const S = {
    images: [], current: 0, scenario: "affine", polygons: {}, pairs: [], excluded: [], auto: [],
    lines: {}, pending: null,
    mode: "A", active: -1, scale: 1, ox: 0, oy: 0, press: null, dirty: false,
  };
  const bitmaps = {};

  const name = () => S.images[S.current].name;
  const round2 = (v) => Math.round(v * 100) / 100;
  const polygon = (g, create) => {
    const n = name();
    S.polygons[n] = S.polygons[n] || {};
    if (create && !S.polygons[n][g]) S.polygons[n][g] = [];
    return S.polygons[n][g];
  };
  const toCanvas = (p) => [S.ox + p[0] * S.scale, S.oy + p[1] * S.scale];
  const toImage = (cx, cy) => [(cx - S.ox) / S.scale, (cy - S.oy) / S.scale];
  const local = (ev) => { const r = canvas.getBoundingClientRect(); return [ev.clientX - r.left, ev.clientY - r.top]; };

  function status(text, kind) {
    const el = $("status");
    el.textContent = text;
    el.className = kind || "";
  }

  function changed() { S.dirty = true; draw(); listPairs(); listImages(); }

  // ---- view -----------------------------------------------------------------------------
  function resize() {
    const r = canvas.getBoundingClientRect();
    const d = window.devicePixelRatio || 1;
    canvas.width = Math.max(1, Math.round(r.width * d));
    canvas.height = Math.max(1, Math.round(r.height * d));
    ctx.setTransform(d, 0, 0, d, 0, 0);
    draw();
  }

  function fit() {
    const r = canvas.getBoundingClientRect();
    const im = S.images[S.current];
    S.scale = Math.min(r.width / im.width, r.height / im.height);
    S.ox = (r.width - im.width * S.scale) / 2;
    S.oy = (r.height - im.height * S.scale) / 2;
    draw();
  }

  function zoom(factor, cx, cy) {
    if (cx === undefined) { const r = canvas.getBoundingClientRect(); cx = r.width / 2; cy = r.height / 2; }
    const s = Math.min(40, Math.max(0.02, S.scale * factor));
    S.ox = cx - (cx - S.ox) * (s / S.scale);
    S.oy = cy - (cy - S.oy) * (s / S.scale);
    S.scale = s;
    draw();
  }

  function select(i) {
    S.current = i;
    const n = name();
    if (!bitmaps[n]) {
      const img = new Image();
      img.onload = draw;
      img.src = S.images[i].url;
      bitmaps[n] = img;
    }
    fit();
    listImages();
  }

  // ---- drawing --------------------------------------------------------------------------
  function dot(p, color, r, label) {
    const c = toCanvas(p);
    ctx.beginPath();
    ctx.arc(c[0], c[1], r, 0, 2 * Math.PI);
    ctx.fillStyle = color;
    ctx.fill();
    ctx.lineWidth = 1.5;
    ctx.strokeStyle = "#fff";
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

  function draw() {
    const r = canvas.getBoundingClientRect();
    ctx.clearRect(0, 0, r.width, r.height);
    if (!S.images.length) return;
    const im = S.images[S.current];
    const n = name();
    const bm = bitmaps[n];
    if (bm && bm.complete && bm.naturalWidth) {
      ctx.imageSmoothingEnabled = S.scale < 2;
      ctx.drawImage(bm, S.ox, S.oy, im.width * S.scale, im.height * S.scale);
    }
    for (const p of S.auto) {
      const a = p.A[n], b = p.B[n];
      if (!a || !b) continue;
      const ca = toCanvas(a), cb = toCanvas(b);
      ctx.beginPath();
      ctx.moveTo(ca[0], ca[1]);
      ctx.lineTo(cb[0], cb[1]);
      ctx.setLineDash(p.removed ? [4, 4] : []);
      ctx.strokeStyle = p.removed ? COLOR.removed : COLOR.auto;
      ctx.lineWidth = 1.2;
      ctx.stroke();
      ctx.setLineDash([]);
    }
    for (const g of ["A", "B"]) {
      const P = (S.polygons[n] || {})[g];
      if (!P || !P.length) continue;
      const active = S.mode === g;
      ctx.beginPath();
      P.forEach((p, k) => { const c = toCanvas(p); k ? ctx.lineTo(c[0], c[1]) : ctx.moveTo(c[0], c[1]); });
      ctx.closePath();
      ctx.globalAlpha = 0.18;
      ctx.fillStyle = COLOR[g];
      ctx.fill();
      ctx.globalAlpha = 1;
      ctx.lineWidth = active ? 2.5 : 1.5;
      ctx.strokeStyle = COLOR[g];
      ctx.stroke();
      P.forEach((p) => {
        const c = toCanvas(p);
        ctx.fillStyle = active ? "#fff" : COLOR[g];
        ctx.fillRect(c[0] - 4, c[1] - 4, 8, 8);
        ctx.strokeStyle = COLOR[g];
        ctx.lineWidth = 1.5;
        ctx.strokeRect(c[0] - 4, c[1] - 4, 8, 8);
      });
      const c = toCanvas(P[0]);
      ctx.font = "bold 16px system-ui, sans-serif";
      ctx.fillStyle = COLOR[g];
      ctx.fillText(g, c[0] + 8, c[1] - 8);
    }
    (S.lines[n] || [[], [], []]).forEach((segs, d) => {
      for (const sg of segs) {
        const a = toCanvas([sg[0], sg[1]]), b = toCanvas([sg[2], sg[3]]);
        ctx.beginPath();
        ctx.moveTo(a[0], a[1]);
        ctx.lineTo(b[0], b[1]);
        ctx.strokeStyle = LINE_COLORS[d];
        ctx.lineWidth = S.mode === `line${d}` ? 3 : 2;
        ctx.stroke();
      }
    });
    if (S.pending && S.pending.image === n) dot(S.pending.p, LINE_COLORS[S.pending.d], 4, "");
    S.pairs.forEach((pr, k) => {
      const big = k === S.active ? 6 : 4.5;
      if (pr.A[n]) dot(pr.A[n], COLOR.A, big, `${k + 1}A`);
      if (pr.B[n]) dot(pr.B[n], COLOR.B, big, `${k + 1}B`);
    });
  }

  // ---- side panels ----------------------------------------------------------------------
  function listImages() {
    const nav = $("images");
    if (nav.children.length !== S.images.length) {
      nav.innerHTML = "";
      S.images.forEach((im, i) => {
        const b = document.createElement("button");
        b.dataset.index = i;
        b.title = im.name;
        b.innerHTML = `<img loading="lazy" alt="" src="${im.url}"><small></small>`;
        b.onclick = () => select(i);
        nav.appendChild(b);
      });
    }
    [...nav.children].forEach((b, i) => {
      const n = S.images[i].name;
      const p = S.polygons[n] || {};
      const marks = ["A", "B"].filter((g) => p[g] && p[g].length).join(" ");
      b.className = i === S.current ? "current" : "";
      b.querySelector("small").textContent = `${n}${marks ? "  [" + marks + "]" : ""}`;
    });
  }

  function listPairs() {
    const ol = $("pairs");
    ol.innerHTML = "";
    S.pairs.forEach((pr, k) => {
      const na = Object.keys(pr.A).length, nb = Object.keys(pr.B).length;
      const li = document.createElement("li");
      li.className = (k === S.active ? "active " : "") + (na < 2 || nb < 2 ? "incomplete" : "");
      li.innerHTML = `A in ${na}, B in ${nb} image${nb === 1 ? "" : "s"} `;
      const use = document.createElement("button");
      use.textContent = "select";
      use.onclick = () => { S.active = k; setMode("pairA"); listPairs(); draw(); };
      const del = document.createElement("button");
      del.textContent = "delete";
      del.onclick = () => { S.pairs.splice(k, 1); S.active = Math.min(S.active, S.pairs.length - 1); changed(); };
      li.append(use, " ", del);
      ol.appendChild(li);
    });
    const removed = S.auto.filter((p) => p.removed).length;
    const s = $("auto-summary");
    if (S.auto.length) {
      s.textContent = `${S.auto.length} found, ${removed} removed by you` +
        (S.excluded.length ? `; ${S.excluded.length} removed earlier` : "");
    } else if (S.excluded.length) {
      s.textContent = `${S.excluded.length} removed earlier; press Find pairs to review`;
    }
  }

  function setMode(m) {
    S.mode = m;
    document.querySelectorAll("[data-mode]").forEach((b) => b.classList.toggle("active", b.dataset.mode === m));
    draw();
  }

  // ---- editing --------------------------------------------------------------------------
  function vertexAt(c) {
    if (S.mode !== "A" && S.mode !== "B") return -1;
    const P = polygon(S.mode) || [];
    for (let k = P.length - 1; k >= 0; k--) {
      const v = toCanvas(P[k]);
      if (Math.hypot(v[0] - c[0], v[1] - c[1]) <= HIT_PX) return k;
    }
    return -1;
  }

  function insidePolygon(P, p) {
    let inside = false;
    for (let i = 0, j = P.length - 1; i < P.length; j = i++) {
      if ((P[i][1] > p[1]) !== (P[j][1] > p[1]) &&
          p[0] < ((P[j][0] - P[i][0]) * (p[1] - P[i][1])) / (P[j][1] - P[i][1]) + P[i][0]) inside = !inside;
    }
    return inside;
  }

  function clampToImage(p) {
    const im = S.images[S.current];
    return [round2(Math.min(im.width, Math.max(0, p[0]))), round2(Math.min(im.height, Math.max(0, p[1])))];
  }

  function segmentDistance(p, a, b) {
    const dx = b[0] - a[0], dy = b[1] - a[1];
    const t = Math.max(0, Math.min(1, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / (dx * dx + dy * dy || 1)));
    return Math.hypot(p[0] - a[0] - t * dx, p[1] - a[1] - t * dy);
  }

  function click(c) {
    const im = S.images[S.current];
    const p = toImage(c[0], c[1]);
    if (p[0] < 0 || p[1] < 0 || p[0] > im.width || p[1] > im.height) {
      status("That click is outside the image.", "error");
      return;
    }
    const q = clampToImage(p);
    if (S.mode === "A" || S.mode === "B") {
      polygon(S.mode, true).push(q);
    } else if (S.mode === "pairA" || S.mode === "pairB") {
      if (S.active < 0) newPair();
      S.pairs[S.active][S.mode === "pairA" ? "A" : "B"][name()] = q;
    } else if (S.mode.startsWith("line")) {
      const d = Number(S.mode.slice(4));
      const n = name();
      if (S.pending && S.pending.image === n && S.pending.d === d) {
        S.lines[n] = S.lines[n] || [[], [], []];
        S.lines[n][d].push([...S.pending.p, ...q]);
        S.pending = null;
      } else {
        S.pending = { image: n, d, p: q };
      }
    } else if (S.mode === "prune") {
      const n = name();
      let best = -1, bestD = HIT_PX;
      S.auto.forEach((pr, k) => {
        if (!pr.A[n] || !pr.B[n]) return;
        const d = segmentDistance(c, toCanvas(pr.A[n]), toCanvas(pr.B[n]));
        if (d < bestD) { bestD = d; best = k; }
      });
      if (best < 0) return;
      S.auto[best].removed = !S.auto[best].removed;
    }
    changed();
  }

  function newPair() {
    S.pairs.push({ A: {}, B: {} });
    S.active = S.pairs.length - 1;
    if (S.mode !== "pairA" && S.mode !== "pairB") setMode("pairA");
    changed();
  }

  canvas.addEventListener("mousedown", (ev) => {
    if (ev.button !== 0) return;
    const c = local(ev);
    const k = vertexAt(c);
    const P = (S.mode === "A" || S.mode === "B") ? polygon(S.mode) : null;
    let kind = "pan";
    if (k >= 0) kind = "vertex";
    else if (ev.shiftKey && P && P.length >= 3 && insidePolygon(P, toImage(c[0], c[1]))) kind = "polygon";
    S.press = { kind, k, start: c, last: c, moved: false, ox: S.ox, oy: S.oy };
  });

  window.addEventListener("mousemove", (ev) => {
    const pr = S.press;
    if (!pr) return;
    const c = local(ev);
    if (Math.hypot(c[0] - pr.start[0], c[1] - pr.start[1]) > 3) pr.moved = true;
    if (!pr.moved) return;
    if (pr.kind === "vertex") {
      polygon(S.mode)[pr.k] = clampToImage(toImage(c[0], c[1]));
      S.dirty = true;
    } else if (pr.kind === "polygon") {
      const dx = (c[0] - pr.last[0]) / S.scale, dy = (c[1] - pr.last[1]) / S.scale;
      const P = polygon(S.mode);
      P.forEach((v, i) => { P[i] = clampToImage([v[0] + dx, v[1] + dy]); });
      S.dirty = true;
    } else {
      S.ox = pr.ox + c[0] - pr.start[0];
      S.oy = pr.oy + c[1] - pr.start[1];
    }
    pr.last = c;
    draw();
  });

  window.addEventListener("mouseup", (ev) => {
    const pr = S.press;
    S.press = null;
    if (!pr) return;
    if (!pr.moved && pr.kind !== "polygon") click(pr.start);
    else if (pr.kind !== "pan") changed();
  });

  canvas.addEventListener("contextmenu", (ev) => {
    ev.preventDefault();
    const c = local(ev);
    if (S.mode.startsWith("line")) {  // delete the nearest segment of this direction
      const d = Number(S.mode.slice(4));
      const segs = (S.lines[name()] || [[], [], []])[d];
      let best = -1, bestD = HIT_PX;
      segs.forEach((sg, k) => {
        const dd = segmentDistance(c, toCanvas([sg[0], sg[1]]), toCanvas([sg[2], sg[3]]));
        if (dd < bestD) { bestD = dd; best = k; }
      });
      if (best >= 0) { segs.splice(best, 1); changed(); }
      return;
    }
    const k = vertexAt(c);
    if (k >= 0) { polygon(S.mode).splice(k, 1); changed(); }
  });

  canvas.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    const c = local(ev);
    zoom(Math.exp(-ev.deltaY * 0.0015), c[0], c[1]);
  }, { passive: false });

  // ---- labels document ------------------------------------------------------------------
  function labelsDocument() {
    const images = [];
    for (const im of S.images) {
      const p = S.polygons[im.name] || {};
      const polygons = {};
      for (const g of ["A", "B"]) if (p[g] && p[g].length) polygons[g] = p[g];
      const entry = { name: im.name };
      if (Object.keys(polygons).length) entry.polygons = polygons;
      const lines = S.lines[im.name];
      if (lines && lines.some((d) => d.length)) entry.lines = lines;
      if (entry.polygons || entry.lines) images.push(entry);
    }
    const doc = { version: 1, scenario: S.scenario, images };
    const pairs = S.pairs.filter((pr) => Object.keys(pr.A).length || Object.keys(pr.B).length);
    if (pairs.length) doc.pairs = pairs.map((pr) => ({ A: pr.A, B: pr.B }));
    const excluded = S.excluded.concat(S.auto.filter((p) => p.removed).map((p) => ({ A: p.A, B: p.B })));
    if (excluded.length) doc.excluded_pairs = excluded;
    return doc;
  }

  function problems() {
    for (const [n, p] of Object.entries(S.polygons)) {
      for (const g of ["A", "B"]) {
        if (p[g] && p[g].length && p[g].length < 3) {
          return `Polygon ${g} in ${n} has ${p[g].length} vertex${p[g].length === 1 ? "" : "es"}; give it 3 or more, or delete it.`;
        }
      }
    }
    const anyLines = Object.values(S.lines).some((l) => l.some((d) => d.length));
    if (!Object.values(S.polygons).some((p) => (p.A || []).length || (p.B || []).length) && !anyLines) {
      return "Outline object A and object B in at least one image first (or draw lines, for the vanishing scenario).";
    }
    for (const [k, pr] of S.pairs.entries()) {
      const na = Object.keys(pr.A).length, nb = Object.keys(pr.B).length;
      if ((na || nb) && (na < 2 || nb < 2)) {
        return `Pair ${k + 1} has its A point in ${na} and its B point in ${nb} image(s); each needs two or more.`;
      }
    }
    return null;
  }

  async function post(url, body) {
    const r = await fetch(url, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
    let data = {};
    try { data = await r.json(); } catch (e) { data = { error: `${r.status} ${r.statusText}` }; }
    if (!r.ok) throw new Error(data.error || `${r.status} ${r.statusText}`);
    return data;
  }

  async function save() {
    const bad = problems();
    if (bad) { status(bad, "error"); return; }
    status("saving …");
    try {
      const r = await post("/api/labels", labelsDocument());
      S.dirty = false;
      status(`saved ${r.saved}`, "ok");
    } catch (e) {
      status(`not saved: ${e.message}`, "error");
    }
  }

  async function findPairs() {
    const bad = problems();
    if (bad) { status(bad, "error"); return; }
    $("find-pairs").disabled = true;
    try {
      const { job } = await post("/api/pairs", labelsDocument());
      for (;;) {
        await new Promise((ok) => setTimeout(ok, 500));
        const r = await fetch(`/api/pairs/${job}`);
        const j = await r.json();
        if (j.state === "running") { status(`${S.scenario === "vanishing" ? "finding lines" : "finding pairs"}: ${j.message} …`); continue; }
        if (j.state === "error") throw new Error(j.message);
        if (j.lines) {
          const drawn = Object.values(S.lines).some((l) => l.some((d) => d.length));
          if (drawn && !window.confirm("Replace the lines drawn with those recon finds?")) { status("lines kept as drawn"); break; }
          S.lines = j.lines;
          const n = Object.values(j.lines).map((l) => l.map((d) => d.length).join("/")).join(", ");
          status(`lines found (segments per direction: ${n}); right-click a wrong one to delete it, then Save`, "ok");
          changed();
          break;
        }
        S.excluded = labelsDocument().excluded_pairs || [];
        S.auto = j.pairs.map((p) => ({ A: p.A, B: p.B, tracks: p.tracks, removed: false }));
        status(`${S.auto.length} automatic pairs (green); remove wrong ones with "Remove pairs"`, "ok");
        setMode("prune");
        changed();
        break;
      }
    } catch (e) {
      status(`pair search failed: ${e.message}`, "error");
    } finally {
      $("find-pairs").disabled = false;
    }
  }

  function load(labels) {
    if (!labels) return;
    S.scenario = labels.scenario || S.scenario;
    for (const e of labels.images || []) {
      if (e.polygons) S.polygons[e.name] = JSON.parse(JSON.stringify(e.polygons));
      if (e.lines) S.lines[e.name] = JSON.parse(JSON.stringify(e.lines));
    }
    S.pairs = (labels.pairs || []).map((p) => ({ A: { ...p.A }, B: { ...p.B } }));
    S.excluded = labels.excluded_pairs || [];
  }

  // ---- start ----------------------------------------------------------------------------
  document.querySelectorAll("[data-mode]").forEach((b) => { b.onclick = () => setMode(b.dataset.mode); });
  $("delete-polygon").onclick = () => {
    const g = S.mode === "B" || S.mode === "pairB" ? "B" : "A";
    const p = S.polygons[name()];
    if (p && p[g]) { delete p[g]; status(`deleted polygon ${g} of ${name()}`); changed(); }
  };
  $("new-pair").onclick = newPair;
  $("find-pairs").onclick = findPairs;
  $("save").onclick = save;
  $("zoom-in").onclick = () => zoom(1.25);
  $("zoom-out").onclick = () => zoom(0.8);
  $("zoom-fit").onclick = fit;
  const searchLabel = () => { $("find-pairs").textContent = S.scenario === "vanishing" ? "Find lines" : "Find pairs"; };
  $("scenario").onchange = (ev) => { S.scenario = ev.target.value; S.dirty = true; searchLabel(); };
  window.addEventListener("resize", resize);
  window.addEventListener("keydown", (ev) => {
    if (ev.target.tagName === "SELECT") return;
    if ((ev.ctrlKey || ev.metaKey) && ev.key === "s") { ev.preventDefault(); save(); return; }
    const keys = { a: "A", b: "B", 1: "pairA", 2: "pairB", l: "line0" };
    if (keys[ev.key]) setMode(keys[ev.key]);
    else if (ev.key === "n") newPair();
    else if (ev.key === "f") fit();
    else if (ev.key === "ArrowRight" || ev.key === "ArrowDown") select((S.current + 1) % S.images.length);
    else if (ev.key === "ArrowLeft" || ev.key === "ArrowUp") select((S.current + S.images.length - 1) % S.images.length);
  });
  window.addEventListener("beforeunload", (ev) => { if (S.dirty) { ev.preventDefault(); ev.returnValue = ""; } });

  fetch("/api/scene").then((r) => r.json()).then((scene) => {
    S.images = scene.images;
    const sel = $("scenario");
    for (const s of scene.scenarios) sel.add(new Option(s, s));
    load(scene.labels);
    sel.value = S.scenario;
    searchLabel();
    setMode("A");
    listImages();
    resize();
    select(0);
    listPairs();
    status(scene.labels_problem ? `labels.json not loaded: ${scene.labels_problem}` : `labels go to ${scene.labels_path}`,
           scene.labels_problem ? "error" : "");
    document.body.dataset.ready = "1";
  });

  // for scripted use and tests: where an image pixel is on the screen, and the state
  window.recon = {
    state: S, select, labelsDocument,
    imageToClient(x, y) { const r = canvas.getBoundingClientRect(); const c = toCanvas([x, y]); return [r.left + c[0], r.top + c[1]]; },
  };
})();
