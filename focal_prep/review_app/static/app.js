// focal-prep review page: plain JavaScript, no build step, no dependencies.
// Two views behind the location hash: the episode list (#/) and an episode (#/episode/N).
// The server is focal_prep/review_app/server.py; every write carries the version of the
// episode's review entry it was made on, and a stale one comes back 409 with a message.
"use strict";

const PALETTE = ["#e6194b", "#3cb44b", "#ffe119", "#0082c8", "#f58231", "#911eb4", "#46f0f0", "#f032e6"];
// an entity named after a colour ("red_cube") is drawn in it; the others take the palette in order
const NAMED = { red: "#e6194b", green: "#3cb44b", blue: "#0082c8", yellow: "#ffe119", orange: "#f58231", purple: "#911eb4", cyan: "#46f0f0",
  pink: "#f032e6", black: "#333333", white: "#dddddd", brown: "#8a5a13", gray: "#9aa0a8", grey: "#9aa0a8" };
function entityColors(vocabulary) {
  const out = {}, used = new Set();
  for (const e of vocabulary) { const w = e.toLowerCase().split(/[^a-z]+/).find((x) => NAMED[x] && !used.has(NAMED[x])); if (w) { out[e] = NAMED[w]; used.add(NAMED[w]); } }
  const rest = PALETTE.filter((c) => !used.has(c));
  let i = 0;
  for (const e of vocabulary) if (!out[e]) out[e] = rest.length ? rest[i++ % rest.length] : PALETTE[i++ % PALETTE.length];
  return out;
}
const SEG_COLORS = ["#2f6fdb", "#1f8a4c", "#b7791f", "#7a4cc2", "#c23b32", "#138a8a", "#8a5a13", "#4a4f57"];
const STATUSES = ["flagged", "unreviewed", "accepted", "rejected", "edited", "not annotated"];

// what tests and curious users can read: timings of the current episode page (milliseconds)
const metrics = (window.__focalPrep = { firstFrameMs: null, firstFrameSinceLoadMs: null, stripMs: null, masksMs: null, scrub: [], ready: false, episode: null });

// ---------------------------------------------------------------------------- helpers
function h(tag, attrs, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") el.className = v;
    else if (k === "style") Object.assign(el.style, v);
    else if (k === "dataset") Object.assign(el.dataset, v);
    else if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else if (k === "value") el.value = v;
    else if (k in el && typeof v !== "string") el[k] = v;
    else el.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

async function api(path, opts = {}) {
  const init = { credentials: "same-origin", headers: {} };
  if (opts.body !== undefined) {
    init.method = opts.method || "POST";
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(opts.body);
  }
  const r = await fetch(path, init);
  const type = r.headers.get("content-type") || "";
  if (!r.ok) {
    const detail = type.includes("json") ? await r.json() : { error: (await r.text()).trim() };
    const err = new Error(detail.error || `${r.status} ${r.statusText}`);
    err.status = r.status;
    err.detail = detail;
    throw err;
  }
  if (opts.binary) return new Uint8Array(await r.arrayBuffer());
  return type.includes("json") ? r.json() : r.text();
}

function banner(text, kind = "error", action = null) {
  const b = document.getElementById("banner");
  b.replaceChildren(text);
  if (action) b.append(h("button", { onclick: action.run }, action.label));
  b.className = kind;
  b.hidden = !text;
}

function statusClass(s) { return "badge status-" + String(s).replace(/\s+/g, "-"); }
function editing(ev) { const t = ev.target; return t && (t.tagName === "TEXTAREA" || (t.tagName === "INPUT" && t.type !== "checkbox" && t.type !== "radio" && t.type !== "range") || t.tagName === "SELECT"); }
function subtaskOf(starts, t) { let i = 0; while (i + 1 < starts.length && starts[i + 1] <= t) i++; return i; }
function sameJSON(a, b) { return JSON.stringify(a) === JSON.stringify(b); }
// indented JSON with arrays of plain values kept on one line (boundaries, events, entities)
function pretty(v, ind = "") {
  if (Array.isArray(v)) {
    if (v.every((x) => x === null || typeof x !== "object")) return JSON.stringify(v);
    return v.length ? "[\n" + v.map((x) => ind + "  " + pretty(x, ind + "  ")).join(",\n") + "\n" + ind + "]" : "[]";
  }
  if (v && typeof v === "object") {
    const ks = Object.keys(v);
    return ks.length ? "{\n" + ks.map((k) => ind + "  " + JSON.stringify(k) + ": " + pretty(v[k], ind + "  ")).join(",\n") + "\n" + ind + "}" : "{}";
  }
  return JSON.stringify(v);
}

// ---------------------------------------------------------------------------- router
let teardown = null;
window.addEventListener("hashchange", route);
window.addEventListener("DOMContentLoaded", route);
window.addEventListener("beforeunload", (ev) => { if (Page && Page.dirty()) { ev.preventDefault(); ev.returnValue = ""; } });

function route() {
  const m = location.hash.match(/^#\/episode\/(\d+)/);
  if (Page && Page.dirty() && !(m && Number(m[1]) === Page.index) && !confirm("Discard the unsaved changes of this episode?")) {
    history.replaceState(null, "", `#/episode/${Page.index}`);
    return;
  }
  if (teardown) teardown();
  teardown = null;
  Page = null;
  banner("");
  if (m) showEpisode(Number(m[1]));
  else showList();
}

// ---------------------------------------------------------------------------- header
function renderCounts(summary) {
  document.getElementById("config").textContent = summary.config;
  const c = summary.counts;
  const el = document.getElementById("counts");
  el.replaceChildren(h("span", { class: "badge count" }, "episodes", h("b", {}, c.episodes)));
  for (const s of [...STATUSES, "pending run"]) {
    if (!c[s]) continue;
    el.append(h("span", { class: "count " + statusClass(s), dataset: { status: s }, title: `show ${s} episodes`,
      onclick: () => { List.filter.status = s; location.hash = "#/"; showList(); } }, s, h("b", {}, c[s])));
  }
}

// ---------------------------------------------------------------------------- episode list
const List = { filter: { status: "", text: "" }, sort: { key: "episode", dir: 1 }, selected: 0, rows: [] };

function flagsOf(r) {
  const out = [];
  if (r.flagged) out.push(["bad", "FLAGGED" + (r.reason ? ": " + r.reason : "")]);
  else if (r.valid === false) out.push(["bad", "invalid"]);
  if (r.repairs) out.push(["warn", `${r.repairs} repair${r.repairs > 1 ? "s" : ""}`]);
  for (const f of r.mask_flags) out.push(["warn", "mask: " + f]);
  if (!r.masks) out.push(["info", "no masks yet"]);
  if (r.boundary && r.boundary.flagged) out.push(["bad", "boundary error " + (r.boundary.max_abs ?? "?") + " frames"]);
  if (r.pending) out.push(["info", "decision not applied yet: run"]);
  else if (r.stale) out.push(["info", "stale annotation"]);
  return out;
}

const SORTS = {
  episode: (r) => r.episode, task: (r) => r.task, length: (r) => r.length, status: (r) => r.status,
  annotator: (r) => r.annotator || "", flags: (r) => flagsOf(r).length, boundary: (r) => (r.boundary && r.boundary.max_abs !== null ? r.boundary.max_abs : -1),
};

async function showList() {
  const app = document.getElementById("app");
  let summary;
  try {
    summary = await api("/api/summary");
  } catch (e) {
    app.replaceChildren(h("p", {}, "Cannot load the episode list: " + e.message));
    return;
  }
  if (location.hash.startsWith("#/episode/")) return; // navigated away meanwhile
  renderCounts(summary);
  List.rows = summary.episodes;
  const status = h("select", { id: "f-status", onchange: (e) => { List.filter.status = e.target.value; draw(); } },
    h("option", { value: "" }, "all statuses"), ...[...STATUSES, "pending run"].map((s) => h("option", { value: s }, s)));
  status.value = List.filter.status;
  const text = h("input", { type: "search", id: "f-text", placeholder: "filter by task, annotator, flag  ( / )", value: List.filter.text,
    oninput: (e) => { List.filter.text = e.target.value; draw(); } });
  const qa = summary.qa ? h("span", { class: "muted", id: "qa-total" },
    `boundary error vs ground truth: mean |e| ${summary.qa.mean_abs.toFixed(2)} frames, max ${summary.qa.max_abs}, ` +
    `${Math.round(100 * summary.qa.within_tolerance)}% within ${summary.qa.tolerance} frames (${summary.qa.boundaries} boundaries)`) : null;
  const heads = [["episode", "#"], ["task", "task"], ["length", "frames"], ["status", "status"], ["annotator", "annotator"], ["flags", "QA flags"], ["boundary", "boundary error"]];
  const thead = h("thead", {}, h("tr", {}, heads.map(([k, label]) => h("th", { dataset: { sort: k }, onclick: () => {
    List.sort = { key: k, dir: List.sort.key === k ? -List.sort.dir : 1 }; draw(); } }, label))));
  const tbody = h("tbody");
  const table = h("table", { id: "episodes", class: "grid" }, thead, tbody);
  app.replaceChildren(
    h("div", { class: "toolbar" }, status, text, qa),
    table,
    h("p", { class: "help" }, "Keys: ", h("kbd", {}, "↑"), " ", h("kbd", {}, "↓"), " or ", h("kbd", {}, "j"), " ", h("kbd", {}, "k"), " move, ",
      h("kbd", {}, "Enter"), " open, ", h("kbd", {}, "/"), " filter, ", h("kbd", {}, "f"), " next status filter. Decisions go to ",
      h("code", {}, summary.review_file), summary.ground_truth ? [" · ground truth ", h("code", {}, summary.ground_truth)] : null));

  function visible() {
    const q = List.filter.text.trim().toLowerCase();
    const rows = List.rows.filter((r) => (!List.filter.status || (List.filter.status === "pending run" ? r.pending : r.status === List.filter.status)) &&
      (!q || [r.task, r.annotator, r.model, r.status, ...flagsOf(r).map((f) => f[1])].join(" ").toLowerCase().includes(q)));
    const key = SORTS[List.sort.key];
    return rows.sort((a, b) => (key(a) < key(b) ? -1 : key(a) > key(b) ? 1 : a.episode - b.episode) * List.sort.dir);
  }
  function draw() {
    for (const th of thead.querySelectorAll("th")) th.className = th.dataset.sort === List.sort.key ? (List.sort.dir > 0 ? "sorted-asc" : "sorted-desc") : "";
    const rows = visible();
    List.selected = Math.max(0, Math.min(List.selected, rows.length - 1));
    tbody.replaceChildren(...rows.map((r, i) => {
      const b = r.boundary;
      const berr = !b ? "—" : b.errors === null ? b.note : `${b.errors.join(", ")} (max ${b.max_abs})`;
      return h("tr", { dataset: { episode: r.episode }, class: i === List.selected ? "sel" : "", onclick: () => { location.hash = `#/episode/${r.episode}`; } },
        h("td", {}, r.episode), h("td", {}, r.task), h("td", {}, r.length),
        h("td", {}, h("span", { class: statusClass(r.status) }, r.status)),
        h("td", {}, r.annotator || "—", r.model ? h("div", { class: "muted mono" }, r.model) : null),
        h("td", {}, flagsOf(r).map(([k, t]) => h("span", { class: "flag " + k }, t))),
        h("td", { class: b && b.flagged ? "err-bad" : "" }, berr));
    }));
    if (rows.length === 0) tbody.append(h("tr", {}, h("td", { colspan: 7, class: "muted" }, "no episode matches the filter")));
    const sel = tbody.querySelector("tr.sel");
    if (sel) sel.scrollIntoView({ block: "nearest" });
    List.visible = rows;
  }
  draw();

  const onKey = (ev) => {
    if (ev.target === text && ev.key === "Escape") { text.blur(); return; }
    if (editing(ev) || ev.ctrlKey || ev.metaKey || ev.altKey) return;
    const n = List.visible.length;
    if (ev.key === "ArrowDown" || ev.key === "j") { List.selected = Math.min(n - 1, List.selected + 1); draw(); ev.preventDefault(); }
    else if (ev.key === "ArrowUp" || ev.key === "k") { List.selected = Math.max(0, List.selected - 1); draw(); ev.preventDefault(); }
    else if ((ev.key === "Enter" || ev.key === "o") && n) { location.hash = `#/episode/${List.visible[List.selected].episode}`; }
    else if (ev.key === "/") { text.focus(); ev.preventDefault(); }
    else if (ev.key === "f") { const all = ["", ...STATUSES, "pending run"]; List.filter.status = all[(all.indexOf(List.filter.status) + 1) % all.length]; status.value = List.filter.status; draw(); }
  };
  document.addEventListener("keydown", onKey);
  teardown = () => document.removeEventListener("keydown", onKey);
}

// ---------------------------------------------------------------------------- episode page
let Page = null;

async function showEpisode(index) {
  const t0 = performance.now();
  Object.assign(metrics, { firstFrameMs: null, firstFrameSinceLoadMs: null, stripMs: null, masksMs: null, scrub: [], ready: false, episode: index });
  delete document.body.dataset.ready;
  const app = document.getElementById("app");
  let d;
  try {
    d = await api(`/api/episodes/${index}`);
  } catch (e) {
    app.replaceChildren(h("p", {}, h("a", { href: "#/" }, "← episode list")), h("p", {}, "Cannot load episode " + index + ": " + e.message));
    return;
  }
  api("/api/summary").then(renderCounts).catch(() => {});
  Page = new EpisodePage(d, t0);
  app.replaceChildren(Page.root);
  Page.start();
  teardown = () => Page && Page.close();
}

class EpisodePage {
  constructor(d, t0) {
    this.d = d;
    this.index = d.episode;
    this.t0 = t0;
    this.T = d.length;
    this.frame = 0;
    this.masks = {};    // view -> Uint8Array of bit planes
    this.show = { entities: new Set(d.vocabulary), scope: "subtask" };
    this.colors = entityColors(d.vocabulary);
    this.snap = d.gripper.snap.length > 0;
    this.playing = null;
    this.seq = 0;
    this.reset();
    this.build();
  }

  // the edit being made: starts, entities per subtask, note
  reset() {
    const d = this.d;
    const base = d.shown || { starts: this.evenStarts(), entities: d.manifest.map((s) => s.entities) };
    this.base = { starts: [...base.starts], entities: base.entities.map((e) => [...e]), note: (d.review.entry && d.review.entry.note) || "" };
    this.edit = { starts: [...base.starts], entities: base.entities.map((e) => [...e]), note: this.base.note };
  }
  evenStarts() { const n = this.d.manifest.length; return Array.from({ length: n }, (_, i) => Math.round((i * this.T) / n)); }
  dirty() { return this.boundariesChanged() || this.edit.note !== this.base.note; }
  boundariesChanged() {
    const sets = (ents) => ents.map((e) => [...e].sort());
    return !sameJSON(this.edit.starts, this.base.starts) || !sameJSON(sets(this.edit.entities), sets(this.base.entities));
  }

  build() {
    const d = this.d;
    const a = d.annotation;
    const nav = h("span", { class: "nav" },
      d.previous !== null ? h("a", { href: `#/episode/${d.previous}`, id: "prev" }, "← episode " + d.previous) : null,
      d.next !== null ? h("a", { href: `#/episode/${d.next}`, id: "next" }, "episode " + d.next + " →") : null);
    this.statusEl = h("span", { class: statusClass(d.status), id: "status" }, d.status);
    const notes = [];
    if (!a) notes.push("This episode has no annotation yet: run `focal-prep run " + "CONFIG --until annotate` first. The timeline shows even boundaries.");
    else if (a.stale && d.review.entry) notes.push("The review decision is not applied yet (the annotation shown is the one before it): run annotate + pool for this episode below.");
    else if (a.stale) notes.push("This annotation is from an earlier configuration (stale): a run would recompute it.");
    if (a && d.review.entry && d.review.entry.decision !== "edit" && a.validation && a.validation.review === "edit")
      notes.push("The stored annotation comes from an earlier edit; the pending decision '" + d.review.entry.decision + "' restores the annotator's own boundaries on the next run.");
    if (a && !d.shown) notes.push(`The stored annotation has ${a.subtasks.length} subtasks, the task manifest now ${d.manifest.length}: a run re-annotates it. The timeline shows even boundaries.`);
    if (!d.masks.available) notes.push(d.masks.note);

    this.views = d.views.map((v) => {
      const scale = Math.max(1, Math.min(3, Math.floor(400 / Math.max(v.width, v.height)) || 1));
      const picture = h("canvas", { class: "frame", width: v.width, height: v.height, dataset: { view: v.name, frame: "" }, role: "img", "aria-label": `${v.name} frame` });
      const canvas = h("canvas", { class: "overlay", width: v.width, height: v.height });
      const wrap = h("div", { class: "frame-wrap", style: { width: v.width * scale + "px", height: v.height * scale + "px" } }, picture, canvas);
      const info = h("span", { class: "muted" }, "");
      return { ...v, picture, pctx: picture.getContext("2d"), canvas, ctx: canvas.getContext("2d"), info, shownFrame: -1,
        el: h("figure", { class: "view" }, wrap, h("figcaption", {}, h("span", {}, v.name), info)) };
    });

    this.scrubber = h("input", { type: "range", id: "scrubber", min: 0, max: this.T - 1, value: 0, step: 1,
      oninput: (e) => this.seek(Number(e.target.value), e.timeStamp) });
    this.frameLabel = h("span", { id: "frame-label" });
    this.playBtn = h("button", { id: "play", title: "play / pause (space)", onclick: () => this.togglePlay() }, "▶");

    const entityToggles = d.vocabulary.map((e, i) => h("span", { class: "toggle on", dataset: { overlay: e }, title: `show ${e}'s mask (${i + 1})`,
      onclick: (ev) => { this.show.entities.has(e) ? this.show.entities.delete(e) : this.show.entities.add(e); ev.currentTarget.classList.toggle("on"); this.drawOverlays(); } },
      h("span", { class: "swatch", style: { background: this.colors[e] } }), e));
    const scopes = ["none", "subtask", "task", "full"].map((s) => h("label", {}, h("input", { type: "radio", name: "scope", value: s, checked: s === this.show.scope,
      onchange: () => { this.show.scope = s; this.drawOverlays(); } }), " " + s));
    this.overlayBar = h("div", { class: "overlays" }, h("span", { class: "muted" }, "masks"), entityToggles,
      h("span", { class: "muted" }, "relevance (dims the rest)"), scopes);

    this.timeline = h("div", { class: "timeline", id: "timeline" });
    this.snapBox = h("input", { type: "checkbox", id: "snap", checked: this.snap, disabled: d.gripper.snap.length === 0, onchange: (e) => { this.snap = e.target.checked; } });
    const opts = h("div", { class: "timeline-opts" },
      h("label", {}, this.snapBox, ` snap boundaries to gripper events (±${d.gripper.tolerance} frames; hold Shift to drag freely)`),
      d.gripper.note ? h("span", { class: "muted" }, d.gripper.note) : h("span", { class: "muted" }, `${d.gripper.events.length} gripper events: `,
        h("span", { class: "flag bad" }, "close"), " ", h("span", { class: "flag" }, "open")));

    this.subtaskTable = h("table", { class: "grid subtasks", id: "subtasks" });
    this.note = h("textarea", { id: "note", placeholder: "note for the review file (optional)", value: this.edit.note,
      oninput: (e) => { this.edit.note = e.target.value; this.refreshDirty(); } });
    this.acceptBtn = h("button", { id: "accept", class: "primary", onclick: () => this.decide("accept") }, "Accept (a)");
    this.rejectBtn = h("button", { id: "reject", class: "danger", onclick: () => this.decide("reject") }, "Reject (r)");
    this.revertBtn = h("button", { id: "revert", onclick: () => this.revert() }, "Discard changes (z)");
    this.clearBtn = h("button", { id: "clear", title: "remove this episode's entry from the review file", onclick: () => this.decide("clear") }, "Clear decision");
    this.dirtyEl = h("span", { id: "dirty" });
    this.message = h("div", { id: "message" });
    this.planPanel = h("section", { id: "plan-panel" }, h("h3", {}, "What a run would do"),
      h("button", { id: "show-plan", onclick: () => this.loadPlan() }, "Show the dry-run plan for this episode"));

    this.root = h("section", { class: "episode" },
      h("div", { class: "ep-head" }, h("a", { href: "#/", id: "back" }, "← list"), h("h2", {}, "Episode " + d.episode), this.statusEl,
        h("span", { class: "task" }, d.task), h("span", { class: "muted" }, `${d.length} frames at ${d.fps} fps`), nav),
      notes.map((n) => h("div", { class: "note-box" }, n)),
      h("div", { class: "views" }, this.views.map((v) => v.el)),
      h("div", { class: "scrub" }, this.playBtn, this.scrubber, this.frameLabel),
      this.overlayBar,
      this.timeline, opts,
      this.subtaskTable,
      h("div", { class: "decide" }, this.acceptBtn, this.rejectBtn, this.revertBtn, this.clearBtn, this.dirtyEl),
      this.note,
      this.message,
      this.planPanel,
      this.panels(),
      h("p", { class: "help" }, "Keys: ", h("kbd", {}, "←"), h("kbd", {}, "→"), " frame (", h("kbd", {}, "Shift"), " ×10), ", h("kbd", {}, "Space"), " play, ",
        h("kbd", {}, "a"), " accept, ", h("kbd", {}, "r"), " reject, ", h("kbd", {}, "z"), " discard changes, ", h("kbd", {}, "m"), " masks on/off, ",
        h("kbd", {}, "s"), " next scope, ", h("kbd", {}, "1"), "–", h("kbd", {}, "9"), " one entity's mask, ", h("kbd", {}, "["), h("kbd", {}, "]"),
        " previous/next episode, ", h("kbd", {}, "Esc"), " list. A focused boundary handle moves with ", h("kbd", {}, "←"), h("kbd", {}, "→"), "."));
    this.renderTimeline();
    this.renderSubtasks();
    this.refreshDirty();
    this.onKey = (ev) => this.key(ev);
    document.addEventListener("keydown", this.onKey);
  }

  panels() {
    const d = this.d, a = d.annotation;
    const pre = (obj) => h("pre", {}, typeof obj === "string" ? obj : pretty(obj));
    const annot = h("details", { open: true, id: "annotator-panel" }, h("summary", {}, "Annotator output"),
      a ? [
        h("div", { class: "wrap" }, "annotator: ", h("code", {}, JSON.stringify(a.annotator).replace(/,"/g, ', "'))),
        h("div", {}, "review state (stored): ", a.review_state, a.stale ? " (stale)" : ""),
        h("h3", {}, "Validation"), pre(a.validation),
        h("h3", {}, "Repairs"), a.repairs.length ? h("ul", { id: "repairs" }, a.repairs.map((r) => h("li", {}, r))) : h("p", { class: "muted" }, "none"),
        h("h3", {}, "Raw answer"), pre(this.rawText(a.raw_response)),
      ] : h("p", { class: "muted" }, "no annotation yet"));
    const gt = d.ground_truth;
    this.gtPanel = h("details", { open: !!gt, id: "gt-panel" }, h("summary", {}, "Ground truth"),
      gt ? h("div", {}, h("div", { class: "muted" }, gt.file), h("div", { id: "gt-errors" })) : h("p", { class: "muted" }, "none given (focal-prep review CONFIG --serve --ground-truth FILE)"));
    const qaRows = [];
    for (const [view, per] of Object.entries(d.masks.qa || {}))
      for (const [e, q] of Object.entries(per))
        qaRows.push(h("tr", {}, h("td", {}, view), h("td", {}, e), h("td", {}, `${Math.round(100 * q.empty_rate)}%`), h("td", {}, `${(100 * q.mean_area).toFixed(1)}%`),
          h("td", {}, q.near_full_frames.length ? q.near_full_frames.length + " frames" : "—"), h("td", {}, q.never_visible ? "yes" : "—")));
    const qa = h("details", { open: d.masks.flags.length > 0, id: "mask-qa" }, h("summary", {}, "Mask QA" + (d.masks.flags.length ? ` (${d.masks.flags.length} flags)` : "")),
      qaRows.length ? h("table", {}, h("tr", {}, ["view", "entity", "empty", "mean area", "near-full", "never visible"].map((c) => h("th", {}, c))), qaRows) : h("p", { class: "muted" }, "no masks"),
      d.masks.flags.map((f) => h("div", { class: "flag warn" }, f)));
    return h("div", { class: "panels" }, annot, this.gtPanel, qa);
  }

  rawText(raw) {
    if (raw === null || raw === undefined) return "(none)";
    if (raw.attempts) return raw.attempts.map((t, i) => `attempt ${i + 1}` + (t.errors && t.errors.length ? ` — errors: ${t.errors.join("; ")}` : "") +
      (t.repairs && t.repairs.length ? ` — repairs: ${t.repairs.join("; ")}` : "") + `\n${t.text}`).join("\n\n") + (raw.frames ? `\n\nsampled frames: ${raw.frames.join(", ")}` : "");
    return pretty(raw);
  }

  // ------------------------------------------------------------------ timeline
  x(frame) { return (100 * frame) / this.T + "%"; }

  renderTimeline() {
    const d = this.d, e = this.edit;
    const track = h("div", { class: "track", id: "track-annotation" }, h("span", { class: "track-label" }, "subtasks"));
    e.starts.forEach((s, i) => {
      const end = i + 1 < e.starts.length ? e.starts[i + 1] : this.T;
      track.append(h("div", { class: "seg", dataset: { subtask: i }, title: d.manifest[i].description,
        style: { left: this.x(s), width: this.x(end - s), background: SEG_COLORS[i % SEG_COLORS.length] },
        onclick: () => this.seek(s) }, `${i} ${d.manifest[i].description}`));
    });
    for (const f of d.gripper.snap) track.append(h("span", { class: "snap-dot", style: { left: this.x(f) }, title: `gripper event settles at frame ${f}` }));
    e.starts.forEach((s, i) => {
      if (i === 0) return;
      const handle = h("div", { class: "handle", tabindex: 0, dataset: { boundary: i }, role: "slider", "aria-label": `start of subtask ${i}`,
        "aria-valuenow": s, style: { left: this.x(s) } }, h("span", { class: "tip" }, String(s)));
      handle.addEventListener("pointerdown", (ev) => this.dragStart(ev, i, handle));
      handle.addEventListener("keydown", (ev) => {
        if (ev.key !== "ArrowLeft" && ev.key !== "ArrowRight") return;
        ev.preventDefault(); ev.stopPropagation();
        this.moveBoundary(i, e.starts[i] + (ev.key === "ArrowRight" ? 1 : -1) * (ev.shiftKey ? 10 : 1), false);
        this.renderTimeline();
        this.timeline.querySelector(`.handle[data-boundary="${i}"]`).focus();
      });
      track.append(handle);
    });
    const rows = [track];
    if (d.gripper.signal.length) {
      const svg = document.createElementNS("http://www.w3.org/2000/svg", "svg");
      svg.setAttribute("viewBox", `0 0 ${this.T} 1`);
      svg.setAttribute("preserveAspectRatio", "none");
      const line = document.createElementNS("http://www.w3.org/2000/svg", "polyline");
      line.setAttribute("points", d.gripper.signal.map((v, t) => `${t + 0.5},${1 - v}`).join(" "));
      svg.append(line);
      const g = h("div", { class: "track small", id: "track-gripper" }, h("span", { class: "track-label" }, "gripper"), svg);
      for (const ev of d.gripper.events) g.append(h("span", { class: "event " + ev.kind, style: { left: this.x(ev.end) }, title: `${ev.kind}: frames ${ev.start}–${ev.end}` }));
      rows.push(g);
    }
    if (d.ground_truth) {
      const gt = d.ground_truth.subtasks;
      const g = h("div", { class: "track small", id: "track-gt" }, h("span", { class: "track-label" }, "ground truth"));
      gt.forEach((r, i) => {
        const end = i + 1 < gt.length ? gt[i + 1].start : this.T;
        g.append(h("div", { class: "seg", style: { left: this.x(r.start), width: this.x(end - r.start), background: SEG_COLORS[i % SEG_COLORS.length] },
          title: `${r.description} ${JSON.stringify(r.entities)}`, onclick: () => this.seek(r.start) }, `${i}`));
      });
      rows.push(g);
    }
    if (d.annotation && (d.annotation.stale || this.boundariesChanged() || (d.review.entry && d.review.entry.decision === "edit"))) {
      const a = d.annotation.subtasks;
      const g = h("div", { class: "track small", id: "track-stored" }, h("span", { class: "track-label" }, "stored"));
      a.forEach((s, i) => g.append(h("div", { class: "seg", style: { left: this.x(s.start), width: this.x(s.end + 1 - s.start), background: "#9aa0a8" },
        title: `stored annotation: ${s.description}`, onclick: () => this.seek(s.start) }, `${i}`)));
      rows.push(g);
    }
    this.playhead = h("div", { class: "playhead" });
    const inner = h("div", { class: "timeline-inner", style: { position: "relative" } }, rows, this.playhead);
    inner.addEventListener("pointerdown", (ev) => {
      if (ev.target.closest(".handle") || ev.target.closest(".seg")) return;
      const r = inner.getBoundingClientRect();
      this.seek(Math.round(((ev.clientX - r.left) / r.width) * this.T));
    });
    this.timelineInner = inner;
    this.timeline.replaceChildren(inner);
    this.placePlayhead();
  }

  placePlayhead() { if (this.playhead) this.playhead.style.left = `calc(${this.x(this.frame + 0.5)} - 1px)`; }

  dragStart(ev, i, handle) {
    ev.preventDefault();
    handle.setPointerCapture(ev.pointerId);
    handle.classList.add("dragging");
    const rect = this.timelineInner.getBoundingClientRect();
    const move = (e) => {
      const f = Math.round(((e.clientX - rect.left) / rect.width) * this.T);
      if (this.moveBoundary(i, f, this.snap && !e.shiftKey)) {
        handle.style.left = this.x(this.edit.starts[i]);
        handle.querySelector(".tip").textContent = String(this.edit.starts[i]);
        handle.setAttribute("aria-valuenow", this.edit.starts[i]);
        this.seek(this.edit.starts[i]);
      }
    };
    const up = () => {
      handle.removeEventListener("pointermove", move);
      handle.removeEventListener("pointerup", up);
      handle.removeEventListener("pointercancel", up);
      this.renderTimeline();
    };
    handle.addEventListener("pointermove", move);
    handle.addEventListener("pointerup", up);
    handle.addEventListener("pointercancel", up);
  }

  // a boundary stays strictly between its neighbours; with snapping, a frame within the
  // tolerance of a gripper event becomes that event's frame. Returns whether it moved.
  moveBoundary(i, f, snap) {
    const s = this.edit.starts;
    const lo = s[i - 1] + 1, hi = (i + 1 < s.length ? s[i + 1] : this.T) - 1;
    f = Math.max(lo, Math.min(hi, f));
    if (snap) {
      let best = null;
      for (const g of this.d.gripper.snap) if (g >= lo && g <= hi && Math.abs(g - f) <= this.d.gripper.tolerance && (best === null || Math.abs(g - f) < Math.abs(best - f))) best = g;
      if (best !== null) f = best;
    }
    if (f === s[i]) return false;
    s[i] = f;
    this.renderSubtasks();
    this.refreshDirty();
    this.drawOverlays();
    return true;
  }

  renderSubtasks() {
    const d = this.d, e = this.edit;
    const gt = d.ground_truth ? d.ground_truth.subtasks : null;
    const head = h("tr", {}, ["#", "frames", "description (task manifest, verbatim)", "entities (click to toggle)", gt ? "ground truth" : null].filter(Boolean).map((c) => h("th", {}, c)));
    const rows = e.starts.map((s, i) => {
      const end = i + 1 < e.starts.length ? e.starts[i + 1] - 1 : this.T - 1;
      const chips = d.vocabulary.map((ent, k) => {
        const on = e.entities[i].includes(ent);
        const was = (this.base.entities[i] || []).includes(ent);
        return h("span", { class: "chip" + (on ? " on" : "") + (on !== was ? " changed" : ""), dataset: { subtask: i, entity: ent }, role: "switch", "aria-checked": String(on),
          style: on ? { background: this.colors[ent] } : {}, title: on ? `remove ${ent} from subtask ${i}` : `add ${ent} to subtask ${i}`,
          onclick: () => this.toggleEntity(i, ent) }, ent);
      });
      let gtCell = null;
      if (gt) {
        const r = gt[i];
        const err = r && i > 0 ? s - r.start : null;
        gtCell = h("td", { class: "gt" }, r ? [`starts ${r.start}`, err !== null ? h("span", { class: Math.abs(err) > d.tolerance ? " err-bad" : " err-ok" }, ` (${err >= 0 ? "+" : ""}${err})`) : null,
          sameJSON([...r.entities].sort(), [...e.entities[i]].sort()) ? null : h("div", { class: "muted" }, "entities " + r.entities.join(", "))] : "—");
      }
      return h("tr", { dataset: { subtask: i } }, h("td", {}, i), h("td", { class: "frames" }, `${s}–${end}`),
        h("td", {}, d.manifest[i].description), h("td", {}, chips), gtCell);
    });
    this.subtaskTable.replaceChildren(h("thead", {}, head), h("tbody", {}, rows));
    const ge = this.root ? this.root.querySelector("#gt-errors") : null;
    if (ge && gt && gt.length === e.starts.length) {
      const errs = e.starts.slice(1).map((s, i) => s - gt[i + 1].start);
      ge.textContent = `boundary errors (annotation − ground truth): ${errs.join(", ") || "none"}; max |e| ${Math.max(0, ...errs.map(Math.abs))} frames (tolerance ${d.tolerance})`;
    }
  }

  toggleEntity(i, ent) {
    const list = this.edit.entities[i];
    if (list.includes(ent)) {
      if (list.length === 1) { this.say("error", `subtask ${i} needs at least one entity`); return; }
      list.splice(list.indexOf(ent), 1);
    } else {
      // the manifest's own order where it has one, then the vocabulary's
      const base = this.base.entities[i] || [], want = new Set([...list, ent]);
      this.edit.entities[i] = [...base.filter((x) => want.has(x)), ...this.d.vocabulary.filter((x) => want.has(x) && !base.includes(x))];
    }
    this.renderSubtasks();
    this.refreshDirty();
    this.drawOverlays();
  }

  refreshDirty() {
    const dirty = this.dirty();
    this.dirtyEl.textContent = dirty ? (this.boundariesChanged() ? "unsaved edit: Accept saves it" : "unsaved note") : "";
    this.acceptBtn.textContent = this.boundariesChanged() ? "Accept with edits (a)" : "Accept (a)";
    this.revertBtn.disabled = !dirty;
    this.clearBtn.disabled = !this.d.review.entry;
  }

  revert() {
    this.reset();
    this.note.value = this.edit.note;
    this.renderTimeline();
    this.renderSubtasks();
    this.refreshDirty();
    this.drawOverlays();
  }

  say(kind, text) {
    this.message.className = kind;
    this.message.textContent = text;
  }

  // ------------------------------------------------------------------ decisions
  async decide(what) {
    const d = this.d;
    let body;
    if (what === "accept" && (this.boundariesChanged() || (d.review.entry && d.review.entry.decision === "edit")))
      body = { decision: "edit", starts: this.edit.starts, entities: this.edit.entities };  // accept what is shown, edits included
    else body = { decision: what };
    if (what !== "clear") body.note = this.edit.note;
    body.base_version = d.review.version;
    this.acceptBtn.disabled = this.rejectBtn.disabled = true;
    try {
      const r = await api(`/api/episodes/${this.index}/decision`, { body });
      d.review.entry = r.entry;
      d.review.version = r.version;
      d.status = r.status || (d.annotation ? (d.annotation.validation.flagged ? "flagged" : d.annotation.review_state) : "not annotated");
      if (r.entry && r.entry.decision === "edit") d.shown = { starts: [...r.entry.starts], entities: r.entry.entities.map((x) => [...x]) };
      if (d.annotation) d.annotation.stale = true;
      this.reset();
      this.statusEl.textContent = d.status;
      this.statusEl.className = statusClass(d.status);
      this.renderTimeline();
      this.renderSubtasks();
      this.refreshDirty();
      this.say("ok", what === "clear" ? `Decision cleared in ${d.review.file}.` : `Saved: episode ${this.index} → ${r.entry.decision}` +
        (r.entry.decision === "edit" ? ` (starts ${r.entry.starts.join(", ")})` : "") + ` in ${d.review.file}.`);
      this.loadPlan();
      api("/api/summary").then(renderCounts).catch(() => {});
    } catch (e) {
      if (e.status === 409) {
        this.say("error", e.message);
        banner(`Episode ${this.index} changed elsewhere: your change was not saved.`, "error", { label: "Reload the episode", run: () => { Page = null; route(); } });
      } else this.say("error", "Not saved: " + e.message);
    } finally {
      this.acceptBtn.disabled = this.rejectBtn.disabled = false;
    }
  }

  async loadPlan() {
    const seq = (this.planSeq = (this.planSeq || 0) + 1);  // a later decision's plan wins
    this.planPanel.replaceChildren(h("h3", {}, "What a run would do"), h("p", { class: "muted" }, "planning (focal-prep run --dry-run)…"));
    try {
      const p = await api(`/api/episodes/${this.index}/plan`);
      if (seq === this.planSeq) this.renderPlan(p);
    } catch (e) { if (seq === this.planSeq) this.planPanel.append(h("p", {}, "Cannot plan: " + e.message)); }
  }

  renderPlan(p) {
    const items = p.units.map((u) => h("li", { dataset: { stage: u.stage, unit: u.unit } }, h("b", {}, `${u.stage} ${u.unit}`), ` ${u.status}: ${u.reason}`));
    const ds = Object.entries(p.dataset_stages).map(([s, c]) => `${s}: ${Object.entries(c).map(([k, v]) => `${v} ${k}`).join(", ")}`).join("; ");
    this.runBtn = h("button", { id: "run-episode", class: "primary", disabled: p.units.length === 0, onclick: () => this.run() },
      p.units.length ? `Run ${p.stages.join(" + ")} for episode ${this.index}` : "Nothing to run for this episode");
    this.job = h("div", { id: "job", class: "mono" });
    this.planPanel.replaceChildren(h("h3", {}, "What a run would do"),
      h("div", {}, h("code", {}, p.command + " --dry-run"), p.units.length ? ":" : ": everything is cached"),
      h("ul", { id: "plan-units" }, items),
      h("div", { class: "muted" }, p.other_episodes_total ? `${p.other_episodes_total} units of other episodes would also run (` +
        p.other_episodes.slice(0, 6).map((u) => `${u.stage} ${u.unit}`).join(", ") + (p.other_episodes_total > 6 ? ", …" : "") + ")" : "No other episode would run."),
      h("div", { class: "muted" }, `Dataset-level stages (${p.full_command}): ${ds}. The button runs this episode only (--episodes); the full command refreshes statistics and the release.`),
      h("div", { class: "decide" }, this.runBtn), this.job);
  }

  async run() {
    this.runBtn.disabled = true;
    this.job.textContent = "starting…";
    let job;
    try { job = await api(`/api/episodes/${this.index}/run`, { body: {} }); } catch (e) { this.job.textContent = "Not started: " + e.message; this.runBtn.disabled = false; return; }
    const started = performance.now();
    while (job.state === "running") {
      this.job.textContent = `${job.command}: running (${((performance.now() - started) / 1000).toFixed(0)} s)`;
      await new Promise((r) => setTimeout(r, 400));
      try { job = await api(`/api/jobs/${job.id}`); } catch (e) { this.job.textContent = "Lost the run: " + e.message; return; }
      if (Page !== this) return;
    }
    this.job.dataset.state = job.state;
    this.job.textContent = `${job.command}: ${job.state}\n${job.summary}`;
    if (job.ok) {
      const fresh = await api(`/api/episodes/${this.index}`);
      Object.assign(this.d, { annotation: fresh.annotation, shown: fresh.shown, status: fresh.status, review: fresh.review });
      this.reset();
      this.statusEl.textContent = fresh.status;
      this.statusEl.className = statusClass(fresh.status);
      this.renderTimeline();
      this.renderSubtasks();
      this.refreshDirty();
      for (const n of this.root.querySelectorAll(".note-box")) n.remove();
      api("/api/summary").then(renderCounts).catch(() => {});
    }
  }

  // ------------------------------------------------------------------ frames and overlays
  // Frames: the first one alone (time to first frame), then each view's whole strip in one
  // request, every frame decoded once into an ImageBitmap (within a memory budget; beyond it,
  // on demand around the playhead), so that a scrub step is a synchronous canvas draw.
  async start() {
    const t0 = this.t0;
    this.blobs = {};    // view -> [Blob per frame]
    this.bitmaps = {};  // view -> Map frame -> ImageBitmap
    const pixels = this.views.reduce((n, v) => n + v.width * v.height * 4 * this.T, 0);
    this.keepAll = pixels <= 384 * 2 ** 20;
    for (const v of this.views) this.bitmaps[v.name] = new Map();
    await Promise.all(this.views.map(async (v) => {
      try {
        const r = await fetch(`/api/episodes/${this.index}/frames/${encodeURIComponent(v.name)}/0.jpg`, { credentials: "same-origin" });
        if (!r.ok) throw new Error((await r.text()).trim() || r.statusText);
        this.bitmaps[v.name].set(0, await createImageBitmap(await r.blob()));
      } catch (e) { v.info.textContent = "cannot load frames: " + e.message; }
    }));
    this.seek(0);
    await new Promise((r) => requestAnimationFrame(() => r()));
    metrics.firstFrameMs = performance.now() - t0;
    metrics.firstFrameSinceLoadMs = performance.now();
    const ts = performance.now();
    await Promise.all(this.views.map(async (v) => {
      try {
        const base = `/api/episodes/${this.index}/strip/${encodeURIComponent(v.name)}`;
        const [index, data] = await Promise.all([api(base), api(base + "/data", { binary: true })]);
        this.blobs[v.name] = index.offsets.slice(0, -1).map((o, t) => new Blob([data.subarray(o, index.offsets[t + 1])], { type: "image/jpeg" }));
        v.info.textContent = `${index.width}×${index.height}, ${(data.length / 1024).toFixed(0)} KiB strip`;
        if (this.keepAll) {
          const blobs = this.blobs[v.name];
          for (let a = 0; a < blobs.length; a += 32)
            await Promise.all(blobs.slice(a, a + 32).map(async (b, k) => { if (!this.bitmaps[v.name].has(a + k)) this.bitmaps[v.name].set(a + k, await createImageBitmap(b)); }));
        }
      } catch (e) { v.info.textContent = "strip: " + e.message; }
    }));
    metrics.stripMs = performance.now() - ts;
    if (this.d.masks.available) {
      const tm = performance.now();
      await Promise.all(this.views.map(async (v) => {
        try { this.masks[v.name] = await api(`/api/episodes/${this.index}/masks/${encodeURIComponent(v.name)}`, { binary: true }); } catch (e) { v.info.textContent += " · masks: " + e.message; }
      }));
      metrics.masksMs = performance.now() - tm;
    }
    if (Page !== this) return;
    this.seek(this.frame);
    metrics.ready = true;
    document.body.dataset.ready = String(this.index);  // for scripts: the frames and masks are in
  }

  // draw frame t of a view now if it is decoded; else decode it (from the strip, or the
  // frame's own URL before the strip has arrived) and draw it when ready, if still current
  drawFrame(v, t) {
    const cache = this.bitmaps[v.name];
    const bm = cache && cache.get(t);
    if (bm) {
      v.pctx.drawImage(bm, 0, 0, v.width, v.height);
      v.shownFrame = t;
      v.picture.dataset.frame = String(t);
      return null;
    }
    const blob = this.blobs[v.name] && this.blobs[v.name][t];
    const source = blob ? Promise.resolve(blob) : fetch(`/api/episodes/${this.index}/frames/${encodeURIComponent(v.name)}/${t}.jpg`, { credentials: "same-origin" }).then((r) => r.blob());
    return source.then(createImageBitmap).then((b) => {
      if (!this.keepAll && cache.size > 256) for (const [k, old] of cache) if (Math.abs(k - this.frame) > 128) { old.close(); cache.delete(k); }
      cache.set(t, b);
      if (this.frame === t) this.drawFrame(v, t);
    }).catch(() => {});
  }

  seek(t, since) {
    t = Math.max(0, Math.min(this.T - 1, Math.round(t)));
    const began = since !== undefined ? since : performance.now();
    this.frame = t;
    this.scrubber.value = String(t);
    const i = subtaskOf(this.edit.starts, t);
    this.frameLabel.textContent = `frame ${t} / ${this.T - 1} · subtask ${i}: ${this.d.manifest[i].description}`;
    this.placePlayhead();
    const seq = ++this.seq;
    const pending = this.views.map((v) => this.drawFrame(v, t)).filter(Boolean);
    this.drawOverlays();
    Promise.all(pending).then(() => requestAnimationFrame(() => {
      if (seq === this.seq && metrics.ready) metrics.scrub.push(performance.now() - began);
    }));
  }

  // entity masks tinted in their colours (darker where not relevant now), and, for a scope,
  // everything outside its relevance mask dimmed: drawn from the bit planes, byte by byte
  drawOverlays() {
    const t = this.frame;
    const scope = this.show.scope;
    const i = subtaskOf(this.edit.starts, t);
    const vocab = this.d.vocabulary;
    const relevant = scope === "subtask" ? this.edit.entities[i] : scope === "task" ? [...new Set(this.edit.entities.flat())] : null;
    const rel = relevant ? relevant.map((e) => vocab.indexOf(e)).filter((k) => k >= 0) : null;
    const shown = vocab.map((e, k) => (this.show.entities.has(e) ? k : -1)).filter((k) => k >= 0);
    const rgba = (hex, f, a) => (a << 24) | (Math.round(parseInt(hex.slice(5, 7), 16) * f) << 16) | (Math.round(parseInt(hex.slice(3, 5), 16) * f) << 8) | Math.round(parseInt(hex.slice(1, 3), 16) * f);
    const bright = vocab.map((e) => rgba(this.colors[e], 1, 120) >>> 0), dark = vocab.map((e) => rgba(this.colors[e], 0.45, 170) >>> 0);
    const DIM = (150 << 24) >>> 0;
    for (const v of this.views) {
      const planes = this.masks[v.name];
      v.ctx.clearRect(0, 0, v.width, v.height);
      if (!planes || (scope === "none" && shown.length === 0)) continue;
      const n = v.width * v.height, nb = Math.ceil(n / 8);
      const img = v.ctx.createImageData(v.width, v.height);
      const out = new Uint32Array(img.data.buffer);  // little-endian: 0xAABBGGRR
      const each = (k, fn) => {
        const base = (k * this.T + t) * nb;
        for (let j = 0; j < nb; j++) {
          const byte = planes[base + j];
          if (byte === 0) continue;
          for (let b = 0; b < 8; b++) if (byte & (128 >> b)) { const p = j * 8 + b; if (p < n) fn(p); }
        }
      };
      let inside = null;
      if (scope !== "none" && rel !== null) {
        inside = new Uint8Array(n);
        for (const k of rel) each(k, (p) => { inside[p] = 1; });
        out.fill(DIM);
        for (let p = 0; p < n; p++) if (inside[p]) out[p] = 0;
      }
      for (const k of shown) each(k, (p) => { out[p] = inside && !inside[p] ? dark[k] : bright[k]; });
      v.ctx.putImageData(img, 0, 0);
    }
  }

  togglePlay() {
    if (this.playing) { clearInterval(this.playing); this.playing = null; this.playBtn.textContent = "▶"; return; }
    this.playBtn.textContent = "❚❚";
    this.playing = setInterval(() => { if (this.frame >= this.T - 1) this.togglePlay(); else this.seek(this.frame + 1); }, 1000 / (this.d.fps || 10));
  }

  key(ev) {
    if (editing(ev) || ev.ctrlKey || ev.metaKey || ev.altKey) return;
    const k = ev.key;
    if (k === "ArrowRight" || k === "ArrowLeft") { this.seek(this.frame + (k === "ArrowRight" ? 1 : -1) * (ev.shiftKey ? 10 : 1), ev.timeStamp); ev.preventDefault(); }
    else if (k === " ") { this.togglePlay(); ev.preventDefault(); }
    else if (k === "a") this.decide("accept");
    else if (k === "r") this.decide("reject");
    else if (k === "z") this.revert();
    else if (k === "m") { const all = this.show.entities.size === 0; this.show.entities = new Set(all ? this.d.vocabulary : []); for (const t of this.overlayBar.querySelectorAll(".toggle")) t.classList.toggle("on", all); this.drawOverlays(); }
    else if (k === "s") { const s = ["none", "subtask", "task", "full"]; this.show.scope = s[(s.indexOf(this.show.scope) + 1) % s.length]; this.overlayBar.querySelector(`input[value="${this.show.scope}"]`).checked = true; this.drawOverlays(); }
    else if (/^[1-9]$/.test(k) && Number(k) <= this.d.vocabulary.length) this.overlayBar.querySelectorAll(".toggle")[Number(k) - 1].click();
    else if (k === "[" && this.d.previous !== null) location.hash = `#/episode/${this.d.previous}`;
    else if (k === "]" && this.d.next !== null) location.hash = `#/episode/${this.d.next}`;
    else if (k === "Escape" || k === "u") location.hash = "#/";
  }

  close() {
    document.removeEventListener("keydown", this.onKey);
    if (this.playing) clearInterval(this.playing);
    for (const cache of Object.values(this.bitmaps || {})) for (const b of cache.values()) b.close();
  }
}
