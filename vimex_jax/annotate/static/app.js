// vimex annotate: scribble parts, review mined negatives, check part heatmaps.
// Plain browser JavaScript, no build step. The server owns every saved state; this page keeps
// only the strokes of the image on screen until they are posted (right after each stroke).
"use strict";

const S = {
  state: null,      // /api/state
  object: null,     // current object name
  image: 0,         // current exemplar index
  part: null,       // active part name
  masks: {},        // part -> offscreen canvas (image size, white + alpha) for the current image
  dirty: new Set(), // parts whose mask changed since the last save
  undo: [],         // [{part, data: ImageData}]
  timer: null,
  saving: Promise.resolve(),
};
const UNDO_LIMIT = 40;
const $ = (id) => document.getElementById(id);
const canvas = $("canvas");
const ctx = canvas.getContext("2d");
const tint = document.createElement("canvas");

function setStatus(msg, error = false) {
  const el = $("status");
  el.textContent = msg;
  el.classList.toggle("error", error);
}

async function api(path, body) {
  const opts = body === undefined ? {} : {
    method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body),
    keepalive: JSON.stringify(body).length < 60000,
  };
  const res = await fetch(path, opts);
  if (!res.ok) {
    let msg = `${res.status} ${res.statusText}`;
    try { msg = (await res.json()).error || msg; } catch (e) { /* not JSON: keep the status line */ }
    throw new Error(msg);
  }
  return (res.headers.get("Content-Type") || "").includes("json") ? res.json() : res;
}

const q = (params) => new URLSearchParams(params).toString();
const obj = () => S.state.objects.find((o) => o.name === S.object);
const partInfo = (name) => obj().parts.find((p) => p.name === name);

async function loadState() {
  S.state = await api("/api/state");
  const sel = $("object");
  if (!sel.options.length) {
    for (const o of S.state.objects) sel.add(new Option(o.name, o.name));
  }
  if (!S.object) S.object = S.state.objects.length ? S.state.objects[0].name : null;
  sel.value = S.object;
  const parts = obj() ? obj().parts.map((p) => p.name) : [];
  if (!parts.includes(S.part)) S.part = parts.length ? parts[0] : null;
}

// ---- scribble view --------------------------------------------------------------------------

function renderParts() {
  const ul = $("parts");
  ul.replaceChildren();
  for (const p of obj().parts) {
    const li = document.createElement("li");
    li.className = p.name === S.part ? "active" : "";
    li.dataset.part = p.name;
    const sw = document.createElement("span");
    sw.className = "swatch";
    sw.style.background = p.colour;
    const name = document.createElement("span");
    name.className = "name";
    name.textContent = `${p.name} (${p.scribbled.length} img)`;
    const ren = document.createElement("button");
    ren.textContent = "rename";
    ren.onclick = (e) => { e.stopPropagation(); renamePart(p.name); };
    const del = document.createElement("button");
    del.textContent = "delete";
    del.onclick = (e) => { e.stopPropagation(); deletePart(p.name); };
    li.append(sw, name, ren, del);
    li.onclick = () => { S.part = p.name; renderParts(); };
    ul.append(li);
  }
  if (!obj().parts.length) {
    const li = document.createElement("li");
    li.textContent = "no parts yet: add one below";
    ul.append(li);
  }
}

function renderThumbs() {
  const box = $("thumbs");
  box.replaceChildren();
  const scribbled = new Set(obj().parts.flatMap((p) => p.scribbled));
  for (const im of obj().images) {
    const img = document.createElement("img");
    img.alt = im.name;
    img.title = im.name + (im.available ? "" : " (file not found)");
    img.className = (im.index === S.image ? "active " : "") + (scribbled.has(im.index) ? "scribbled" : "");
    if (im.available) img.src = "/api/image?" + q({object: S.object, index: im.index});
    img.onclick = () => openImage(im.index);
    box.append(img);
  }
}

function blankMask() {
  const c = document.createElement("canvas");
  c.width = canvas.width;
  c.height = canvas.height;
  return c;
}

async function loadMask(part) {
  const c = blankMask();
  const res = await fetch("/api/scribble?" + q({object: S.object, part, index: S.image}));
  if (res.ok) {
    const bmp = await createImageBitmap(await res.blob());
    c.getContext("2d").drawImage(bmp, 0, 0);
  } else if (res.status !== 404) {
    setStatus(`could not load the scribble of ${part}: ${(await res.json()).error}`, true);
  }
  return c;
}

async function openImage(index) {
  await flush();
  const o = obj();
  if (!o || !o.images.length) { setStatus("this object has no exemplar photos"); return; }
  S.image = Math.min(index, o.images.length - 1);
  const im = o.images[S.image];
  S.undo = [];
  S.masks = {};
  $("stage-caption").textContent = im.name;
  renderThumbs();
  if (!im.available) { setStatus(`${im.name}: file not found (start with --images DIR)`, true); return; }
  const photo = $("photo");
  await new Promise((resolve, reject) => {
    photo.onload = resolve;
    photo.onerror = () => reject(new Error(`cannot load ${im.name}`));
    photo.src = "/api/image?" + q({object: S.object, index: S.image});
  });
  canvas.width = photo.naturalWidth;
  canvas.height = photo.naturalHeight;
  for (const p of o.parts) S.masks[p.name] = await loadMask(p.name);
  redraw();
  setStatus(`${im.name}: ${o.parts.length} part(s)`);
  document.body.dataset.ready = "1";
}

function redraw() {
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  tint.width = canvas.width;
  tint.height = canvas.height;
  const t = tint.getContext("2d");
  for (const p of obj().parts) {
    const m = S.masks[p.name];
    if (!m) continue;
    t.globalCompositeOperation = "copy";
    t.drawImage(m, 0, 0);
    t.globalCompositeOperation = "source-in";
    t.fillStyle = p.colour;
    t.fillRect(0, 0, tint.width, tint.height);
    ctx.globalAlpha = p.name === S.part ? 0.7 : 0.45;
    ctx.drawImage(tint, 0, 0);
  }
  ctx.globalAlpha = 1;
}

let stroke = null;

function toImage(e) {
  const r = canvas.getBoundingClientRect();
  return [(e.clientX - r.left) * canvas.width / r.width, (e.clientY - r.top) * canvas.height / r.height];
}

function paint(from, to) {
  const m = S.masks[S.part].getContext("2d");
  const erase = document.querySelector("input[name=mode]:checked").value === "erase";
  m.globalCompositeOperation = erase ? "destination-out" : "source-over";
  m.strokeStyle = "#fff";
  m.fillStyle = "#fff";
  m.lineWidth = Number($("brush").value);
  m.lineCap = "round";
  m.lineJoin = "round";
  m.beginPath();
  m.moveTo(from[0], from[1]);
  m.lineTo(to[0] + (from[0] === to[0] && from[1] === to[1] ? 0.01 : 0), to[1]);
  m.stroke();
  redraw();
}

canvas.addEventListener("pointerdown", (e) => {
  if (!S.part || !S.masks[S.part]) { setStatus("add or pick a part first", true); return; }
  canvas.setPointerCapture(e.pointerId);
  const m = S.masks[S.part];
  S.undo.push({part: S.part, data: m.getContext("2d").getImageData(0, 0, m.width, m.height)});
  if (S.undo.length > UNDO_LIMIT) S.undo.shift();
  stroke = toImage(e);
  paint(stroke, stroke);
});
canvas.addEventListener("pointermove", (e) => {
  if (!stroke) return;
  const p = toImage(e);
  paint(stroke, p);
  stroke = p;
});
function endStroke() {
  if (!stroke) return;
  stroke = null;
  S.dirty.add(S.part);
  scheduleSave();
}
canvas.addEventListener("pointerup", endStroke);
canvas.addEventListener("pointercancel", endStroke);

function undo() {
  const u = S.undo.pop();
  if (!u || !S.masks[u.part]) return;
  S.masks[u.part].getContext("2d").putImageData(u.data, 0, 0);
  S.dirty.add(u.part);
  redraw();
  scheduleSave();
}

function scheduleSave() {
  clearTimeout(S.timer);
  setStatus("unsaved changes…");
  S.timer = setTimeout(flush, 400);
}

function flush() {
  clearTimeout(S.timer);
  S.saving = S.saving.then(async () => {
    const parts = [...S.dirty];
    if (!parts.length) {
      if (!$("status").classList.contains("error")) setStatus("all changes saved");
      return;
    }
    S.dirty.clear();
    const im = obj().images[S.image];
    try {
      const notes = [];
      for (const part of parts) {
        const r = await api("/api/scribble", {object: S.object, part, index: S.image, png: S.masks[part].toDataURL("image/png")});
        notes.push(...r.warnings);
      }
      await loadState();
      renderParts();
      renderThumbs();
      setStatus(`saved ${parts.join(", ")} on ${im.name}` + (notes.length ? ` (note: ${notes.join("; ")})` : ""));
    } catch (err) {
      parts.forEach((p) => S.dirty.add(p));
      setStatus(`not saved: ${err.message}`, true);
    }
  });
  return S.saving;
}

async function partAction(body, done) {
  try {
    await flush();
    await api("/api/part", {object: S.object, ...body});
    await loadState();
    if (done) done();
    renderParts();
    await openImage(S.image);
  } catch (err) {
    setStatus(err.message, true);
  }
}

function renamePart(name) {
  const next = prompt(`rename part ${name} to`, name);
  if (next && next !== name) partAction({action: "rename", name, new_name: next}, () => { if (S.part === name) S.part = next; });
}

function deletePart(name) {
  if (confirm(`delete part ${name} and all its scribbles?`)) partAction({action: "delete", name});
}

$("add-part").addEventListener("submit", (e) => {
  e.preventDefault();
  const name = $("new-part").value.trim();
  partAction({action: "add", name}, () => { S.part = name; $("new-part").value = ""; });
});
$("brush").addEventListener("input", () => { $("brush-value").textContent = $("brush").value; });
$("undo").onclick = undo;
$("save").onclick = () => flush();
document.addEventListener("keydown", (e) => {
  if ((e.ctrlKey || e.metaKey) && e.key === "z") { e.preventDefault(); undo(); }
});
window.addEventListener("pagehide", () => { flush(); });

// ---- negatives view ---------------------------------------------------------------------------

async function loadNegatives(refresh = false) {
  const box = $("negatives");
  box.replaceChildren();
  setStatus("mining negatives…");
  let data;
  try {
    data = await api("/api/negatives?" + q({object: S.object, refresh: refresh ? 1 : 0}));
  } catch (err) {
    box.textContent = err.message;
    setStatus(err.message, true);
    return;
  }
  for (const it of data.items) box.append(negativeCard(it));
  if (!data.items.length) box.textContent = "no negative is nearer to the positives than the threshold.";
  setStatus(`${data.items.length} mined negative(s), threshold d < ${data.threshold.toFixed(4)}`);
}

function negativeCard(it) {
  const card = document.createElement("div");
  card.className = "neg " + (it.decision || "");
  card.dataset.index = it.index;
  const img = document.createElement("img");
  img.loading = "lazy";
  img.src = "/api/negative_image?" + q({object: S.object, index: it.index});
  img.alt = it.source;
  const meta = document.createElement("div");
  meta.className = "meta";
  meta.textContent = `#${it.index} d = ${it.distance.toFixed(4)} (nearest ${it.nearest_positive}) ${it.source}`;
  const buttons = document.createElement("div");
  buttons.className = "buttons";
  for (const [decision, label] of [["keep", "keep"], ["positive", "to positives"], ["remove", "remove"]]) {
    const b = document.createElement("button");
    b.textContent = label;
    b.dataset.decision = decision;
    if (it.decision === decision) b.classList.add("chosen");
    b.onclick = async () => {
      try {
        await api("/api/decision", {object: S.object, index: it.index, decision});
        it.decision = decision;
        card.replaceWith(negativeCard(it));
        setStatus(`negative #${it.index}: ${decision} (saved)`);
      } catch (err) {
        setStatus(err.message, true);
      }
    };
    buttons.append(b);
  }
  card.append(img, meta, buttons);
  return card;
}

$("remine").onclick = () => loadNegatives(true);

// ---- check view -------------------------------------------------------------------------------

function fillCheck() {
  const im = $("check-image");
  im.replaceChildren();
  for (const e of obj().images) im.add(new Option(`exemplar: ${e.name}`, `exemplar:${e.index}`));
  for (const s of S.state.scenes) im.add(new Option(`scene: ${s.name}`, `scene:${s.index}`));
  const pt = $("check-part");
  pt.replaceChildren(new Option("all parts", ""));
  for (const p of obj().parts) if (p.descriptors) pt.add(new Option(p.name, p.name));
}

async function runCheck() {
  const [source, index] = $("check-image").value.split(":");
  const params = {object: S.object, source, index};
  if ($("check-part").value) params.part = $("check-part").value;
  setStatus("computing the heatmap…");
  const res = await fetch("/api/check?" + q(params));
  if (!res.ok) { setStatus((await res.json()).error, true); return; }
  const url = URL.createObjectURL(await res.blob());
  $("check-photo").src = source === "scene" ? "/api/scene?" + q({index}) : "/api/image?" + q({object: S.object, index});
  $("check-overlay").src = url;
  setStatus("heatmap: opaque = likely part");
}

$("check-run").onclick = runCheck;

// ---- tabs and start ---------------------------------------------------------------------------

function show(view) {
  for (const t of document.querySelectorAll(".tab")) t.classList.toggle("active", t.dataset.view === view);
  for (const v of document.querySelectorAll(".view")) v.classList.toggle("hidden", v.id !== "view-" + view);
  if (view === "negatives") loadNegatives();
  if (view === "check") fillCheck();
}

for (const t of document.querySelectorAll(".tab")) t.onclick = async () => { await flush(); show(t.dataset.view); };

$("object").onchange = async () => {
  await flush();
  S.object = $("object").value;
  S.part = null;
  await loadState();
  renderParts();
  await openImage(0);
  show(document.querySelector(".tab.active").dataset.view);
};

(async () => {
  try {
    await loadState();
    if (!S.object) { setStatus("the task has no objects", true); return; }
    renderParts();
    await openImage(0);
  } catch (err) {
    setStatus(err.message, true);
  }
})();
