// The inspector: what a Foxglove or rviz user reaches for. A topic list (type,
// rate from the stamps, bytes/s, last stamp), the latest message of one topic
// as a tree, a plot of any numeric field picked in that tree, and a log panel
// of the agent's events and faults. Live it reads /api/topics* (dashboard/
// topics.py); replay.js gives it the log's own source (/api/replay/topics ...).
// Payloads stay bounded: one topic's message, asked for while the panel is on
// screen; long arrays come as their first values; images never as JSON.
"use strict";

(() => {
  const C = window.__cropnav, D = window.__dash;
  const $ = (id) => document.getElementById(id);
  const fmt = C.fmt, esc = C.esc;
  const COLORS = ["#4aa3ff", "#e3b341", "#39c27a", "#ff00aa", "#c792ea", "#ff7a45", "#40e0d0", "#f0f0f0"];
  const WINDOW = 30; // s shown in a field plot
  const headers = () => ({ "Content-Type": "application/json", "X-Client-Id": D.client });

  async function getJson(url) {
    try {
      const r = await fetch(url, { credentials: "same-origin" });
      let j = {};
      try { j = await r.json(); } catch (e) { j = {}; }
      return { ok: r.ok, status: r.status, body: j };
    } catch (e) {
      return { ok: false, status: 0, body: { detail: String(e) } };
    }
  }

  // --- sources ----------------------------------------------------------------------
  const live = {
    kind: "live",
    topics: () => getJson("/api/topics"),
    message: (name) => getJson(`/api/topics/message?name=${encodeURIComponent(name)}`),
    async plot(topic, path) {
      const r = await C.api("/api/plot", { topic, path });
      return r.ok ? { ok: true, name: r.body.series, points: [] } : { ok: false, detail: r.body.detail };
    },
    unplot: (topic, path) => C.api("/api/plot", { topic, path, remove: true }, { quiet: true }),
    now: () => null, // the newest point's time
  };
  const I = {
    source: live,
    selected: null, // topic name
    fields: new Map(), // series name -> {topic, path, points, color}
    log: [],
    rows: [],
    lastMessage: null,
  };
  window.__inspector = I;

  function onScreen(el) {
    if (!el || el.offsetParent === null) return false;
    const r = el.getBoundingClientRect();
    return r.bottom > 0 && r.top < window.innerHeight;
  }

  // --- the topic list -------------------------------------------------------------------
  async function refreshTopics() {
    const r = await I.source.topics();
    if (!r.ok) { $("topics-note").textContent = r.body.detail || `topics: ${r.status}`; return; }
    I.rows = r.body.topics || [];
    $("topics-note").textContent = r.body.note || `${I.rows.length} topics`;
    const tb = $("topics").querySelector("tbody");
    tb.innerHTML = "";
    for (const t of I.rows) {
      const tr = document.createElement("tr");
      tr.dataset.name = t.name;
      if (t.name === I.selected) tr.classList.add("open");
      const hz = t.hz === null || t.hz === undefined ? "—" : `${fmt(t.hz, 1)} Hz`;
      const fixed = (v, d) => (v === null || v === undefined || !isFinite(v) ? "—" : Number(v).toFixed(d)); // stamps are 1.8e9 s
      const cells = [t.name, t.type.replace("/msg/", "/"), hz, bytes(t.bytes_per_s), fixed(t.last_stamp, 3), t.age === null || t.age === undefined ? "—" : `${fixed(t.age, 2)} s`];
      cells.forEach((c, i) => { const td = document.createElement("td"); td.textContent = c; if (i >= 2) td.className = "mono"; tr.appendChild(td); });
      if (t.nominal_hz && t.hz !== null && t.hz !== undefined) tr.title = `nominal ${t.nominal_hz} Hz; ${t.count} messages`;
      tr.addEventListener("click", () => select(t.name));
      tb.appendChild(tr);
    }
  }
  function bytes(n) {
    if (n === null || n === undefined) return "—";
    if (n < 1024) return `${Math.round(n)} B/s`;
    if (n < 1024 ** 2) return `${(n / 1024).toFixed(1)} KiB/s`;
    return `${(n / 1024 ** 2).toFixed(2)} MiB/s`;
  }

  // --- the message inspector ------------------------------------------------------------------
  async function select(name) {
    I.selected = name;
    for (const tr of $("topics").querySelectorAll("tbody tr")) tr.classList.toggle("open", tr.dataset.name === name);
    await refreshMessage();
  }
  async function refreshMessage() {
    const name = I.selected;
    if (!name) return;
    const r = await I.source.message(name);
    if (name !== I.selected) return;
    const el = $("msg-tree");
    if (!r.ok) { el.textContent = r.body.detail || `message: ${r.status}`; return; }
    const m = r.body;
    I.lastMessage = m;
    $("msg-name").textContent = `${name}${m.type ? " (" + m.type + ")" : ""}${m.bytes ? ", " + m.bytes + " B" : ""}${m.stamp ? ", stamp " + Number(m.stamp).toFixed(3) : ""}`;
    if (m.message === null || m.message === undefined) { el.textContent = "no message on this topic yet"; return; }
    const open = new Set([...el.querySelectorAll("details[open]")].map((d) => d.dataset.path));
    el.innerHTML = "";
    el.appendChild(tree(m.message, "", open, name));
  }
  // one node: an object's fields, an array's head (with its length), a leaf
  function tree(v, path, open, topic) {
    const ul = document.createElement("ul");
    const entries = Array.isArray(v) ? v.map((x, i) => [`[${i}]`, x]) : v && typeof v === "object" && !("array" in v) ? Object.entries(v) : null;
    for (const [k, x] of entries || []) {
      const p = k.startsWith("[") ? `${path}${k}` : path ? `${path}.${k}` : k;
      const li = document.createElement("li");
      if (x && typeof x === "object" && !Array.isArray(x) && "array" in x) {
        li.innerHTML = `<span class="k">${esc(k)}</span>: <span class="muted">${esc(x.array)}[${x.len}]${x.bytes !== undefined ? " (" + x.bytes + " bytes)" : ""}</span>`;
        if (x.head) { const d = details(`[0..${x.head.length - 1}]`, p, open); d.appendChild(tree(x.head, p, open, topic)); li.appendChild(d); }
      } else if (x && typeof x === "object") {
        const d = details(k, p, open);
        d.appendChild(tree(x, p, open, topic));
        li.appendChild(d);
      } else {
        li.innerHTML = `<span class="k">${esc(k)}</span>: `;
        const span = document.createElement("span");
        span.textContent = typeof x === "string" ? JSON.stringify(x) : String(x);
        if (typeof x === "number" || typeof x === "boolean") {
          span.className = "num";
          span.dataset.path = p;
          span.title = `plot ${topic}:${p}`;
          span.addEventListener("click", () => addPlot(topic, p));
        }
        li.appendChild(span);
      }
      ul.appendChild(li);
    }
    return ul;
  }
  function details(label, path, open) {
    const d = document.createElement("details");
    d.dataset.path = path;
    if (open.has(path) || path.split(".").length < 2) d.open = true;
    const s = document.createElement("summary");
    s.textContent = label;
    d.appendChild(s);
    return d;
  }

  // --- field plots -----------------------------------------------------------------------
  async function addPlot(topic, path) {
    const key = `${topic}:${path}`;
    if (I.fields.has(key)) return;
    const r = await I.source.plot(topic, path);
    if (!r.ok) { C.notify("error", `plot ${key}: ${r.detail || "refused"}`); return; }
    const color = COLORS[I.fields.size % COLORS.length];
    I.fields.set(r.name || key, { topic, path, points: r.points || [], color, note: r.note || "" });
    renderPlots();
  }
  function removePlot(name) {
    const f = I.fields.get(name);
    if (!f) return;
    I.fields.delete(name);
    I.source.unplot(f.topic, f.path);
    renderPlots();
  }
  function renderPlots() {
    const box = $("field-plots");
    const keep = new Set(I.fields.keys());
    for (const el of [...box.children]) if (!keep.has(el.dataset.name)) el.remove();
    for (const [name, f] of I.fields) {
      if ([...box.children].some((el) => el.dataset.name === name)) continue;
      const div = document.createElement("div");
      div.className = "plot";
      div.dataset.name = name;
      div.innerHTML = `<div class="plot-title"><span style="color:${f.color}">${esc(name)}</span> <span class="mono v"></span> <span class="muted small note">${esc(f.note)}</span> <button class="secondary small" title="remove this plot">×</button></div><canvas width="360" height="70"></canvas>`;
      div.querySelector("button").addEventListener("click", () => removePlot(name));
      box.appendChild(div);
    }
    drawFieldPlots();
  }
  function drawFieldPlots() {
    for (const el of $("field-plots").children) {
      const f = I.fields.get(el.dataset.name);
      if (!f) continue;
      const cv = el.querySelector("canvas");
      C.fitCanvas(cv);
      const c = cv.getContext("2d");
      const W = cv.width, H = cv.height, L = 44, B = 12;
      c.clearRect(0, 0, W, H);
      const end = I.source.now() ?? (f.points.length ? f.points[f.points.length - 1][0] : 0);
      const pts = f.points.filter((p) => p[0] >= end - WINDOW && p[0] <= end + 1e-6);
      el.querySelector(".v").textContent = pts.length ? fmt(pts[pts.length - 1][1], 4) : "";
      c.strokeStyle = "#2e353f"; c.lineWidth = 1;
      c.beginPath(); c.moveTo(L, 2); c.lineTo(L, H - B); c.lineTo(W - 2, H - B); c.stroke();
      c.fillStyle = "#8b95a3"; c.font = "10px system-ui";
      c.fillText(`-${WINDOW}s`, L, H - 1); c.fillText(I.source.kind === "replay" ? "t" : "now", W - 22, H - 1);
      if (!pts.length) continue;
      let lo = Infinity, hi = -Infinity;
      for (const p of pts) { lo = Math.min(lo, p[1]); hi = Math.max(hi, p[1]); }
      if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
      const pad = (hi - lo) * 0.08; hi += pad; lo -= pad;
      c.fillText(fmt(hi, 3), 2, 10); c.fillText(fmt(lo, 3), 2, H - B);
      const X = (t) => L + ((t - (end - WINDOW)) / WINDOW) * (W - L - 2);
      const Y = (v) => 2 + (1 - (v - lo) / (hi - lo)) * (H - B - 4);
      c.strokeStyle = f.color; c.lineWidth = 1.5; c.beginPath();
      pts.forEach((p, i) => (i ? c.lineTo(X(p[0]), Y(p[1])) : c.moveTo(X(p[0]), Y(p[1]))));
      c.stroke();
    }
  }
  // live points (the server's `fields` message, 2 Hz)
  D.fieldHooks.push((data, reset) => {
    for (const [name, pts] of Object.entries(data)) {
      const f = I.fields.get(name);
      if (!f) continue;
      if (reset) f.points = [];
      for (const p of pts) f.points.push(p);
      const last = f.points.length ? f.points[f.points.length - 1][0] : 0;
      let cut = 0;
      while (cut < f.points.length && f.points[cut][0] < last - 120) cut++;
      if (cut) f.points.splice(0, cut);
    }
    drawFieldPlots();
  });

  // --- the log panel ----------------------------------------------------------------------
  const LEVELS = { ok: 0, info: 0, warn: 1, error: 2 };
  function addLog(entries, reset) {
    if (reset) I.log = [];
    for (const e of entries) I.log.push(e);
    if (I.log.length > 500) I.log.splice(0, I.log.length - 500);
    renderLog();
  }
  function renderLog() {
    const min = LEVELS[$("log-level").value] || 0;
    const ol = $("log-list");
    ol.innerHTML = "";
    const shown = I.log.filter((e) => (LEVELS[e.level] || 0) >= min).slice(-200).reverse();
    for (const e of shown) {
      const li = document.createElement("li");
      li.className = `lv-${e.level} kind-${e.kind}`;
      const t = document.createElement("span");
      t.className = "t mono";
      t.textContent = I.source.kind === "replay" && I.source.start !== undefined ? `+${fmt(e.stamp - I.source.start, 1)} s` : new Date(e.stamp * 1000).toLocaleTimeString();
      li.appendChild(t);
      li.appendChild(document.createTextNode(e.text));
      if (I.source.seek) { li.classList.add("seekable"); li.title = "go to this time"; li.addEventListener("click", () => I.source.seek(e.stamp)); }
      ol.appendChild(li);
    }
    if (!shown.length) { const li = document.createElement("li"); li.className = "muted"; li.textContent = I.log.length ? "nothing at this level" : "no events yet"; ol.appendChild(li); }
  }
  D.logHooks.push(addLog);
  $("log-level").addEventListener("change", renderLog);

  // --- the loop: only while the panel is on screen -------------------------------------------
  let busy = false;
  async function tick() {
    if (busy || document.hidden || !onScreen($("inspector"))) return;
    if (I.source.kind === "replay" && !I.source.ready()) return;
    busy = true;
    try {
      await refreshTopics();
      if (I.selected) await refreshMessage();
    } finally { busy = false; }
  }
  setInterval(tick, 1000);
  setInterval(() => { if (I.fields.size) drawFieldPlots(); }, 500);

  // replay.js: another source, and a clean slate for each log
  I.setSource = (src) => { I.source = src || live; I.reset(); };
  I.reset = () => {
    for (const [, f] of I.fields) { if (I.source === live) live.unplot(f.topic, f.path); }
    I.fields.clear(); I.selected = null; I.rows = []; I.lastMessage = null;
    $("topics").querySelector("tbody").innerHTML = "";
    $("msg-tree").innerHTML = ""; $("msg-name").textContent = "click a topic";
    addLog([], true);
    renderPlots();
  };
  I.refresh = async () => { await refreshTopics(); if (I.selected) await refreshMessage(); drawFieldPlots(); };
  I.select = select;
  I.addPlot = addPlot;
  I.drawFieldPlots = drawFieldPlots;
  I.addLog = addLog;
  I.live = live;
  renderLog();
})();
