// cropnav replay: drives the dashboard page (app.js) from a recorded log.
// The server (dashboard/replay.py) answers GET /api/replay/frame?t= with the
// live stream's binary frame message; its header's `replay` field carries the
// latest status and camera at t, the path actually driven in the next 3 s and
// the plan's truth, and the latest plan, when the page does not have it yet,
// follows the JPEG as the live binary plan message (header.plan_bytes long).
// Play, pause, step and speed live here: frames are
// asked for by time, one request in flight, the newest wish wins.
"use strict";

(() => {
  if (!document.body.classList.contains("replay")) return;
  const C = window.__cropnav, D = window.__dash;
  const $ = (id) => document.getElementById(id);
  const fmt = C.fmt;
  const CLIENT = encodeURIComponent(D.client); // each page has its own open log on the server
  const TRUTH = "rgb(0,255,255)";
  const R = {
    log: null, // the open log's summary
    t: 0, playing: false, speed: 1, reqSeq: 0, planIndex: -2,
    header: null, extras: null, future: null, truth: null,
    inflight: false, wanted: null, series: null, prediction: null, paintedSeq: 0,
    frames: 0,
  };
  window.__replay = R;

  // --- requests ------------------------------------------------------------------
  // The entrance's token is an HttpOnly cookie (set when the printed URL
  // …/?token=… was opened): same-origin fetches send it by themselves.
  const NEEDS_TOKEN = "this page needs the server's token: open the URL it printed (…/?token=…)";
  async function getJson(path) {
    const r = await fetch(path, { credentials: "same-origin" });
    let j = {};
    try { j = await r.json(); } catch (e) { j = {}; }
    if (r.status === 401) j.detail = NEEDS_TOKEN;
    if (r.status === 503 && r.headers.get("Retry-After")) j.detail = (j.detail || "busy") + ` (try again in ${r.headers.get("Retry-After")} s)`;
    if (!r.ok) C.notify("error", `${path.split("?")[0].replace("/api/", "")}: ${j.detail || r.statusText} (${r.status})`);
    return { ok: r.ok, status: r.status, body: j };
  }

  async function loadLogs() {
    const r = await getJson("/api/logs");
    if (!r.ok) return;
    const tb = $("rp-logs").querySelector("tbody");
    tb.innerHTML = "";
    for (const l of r.body.logs) {
      const tr = document.createElement("tr");
      tr.dataset.name = l.name;
      if (l.error && !l.indexed) tr.title = l.error;
      if (l.error && l.indexed === false && l.error.startsWith("unreadable")) tr.classList.add("bad");
      const cells = [
        (l.date || "").replace("T", " ").replace("+00:00", "Z"), l.name, l.source, l.world_seed ?? "—", l.mode || "—",
        l.duration == null ? "?" : `${fmt(l.duration, 1)} s`, l.ended_by || (l.indexed ? "—" : "truncated"), bytes(l.size),
      ];
      for (const c of cells) { const td = document.createElement("td"); td.textContent = c; tr.appendChild(td); }
      tr.addEventListener("click", () => openLog(l.name));
      if (R.log && R.log.name === l.name) tr.classList.add("open");
      tb.appendChild(tr);
    }
    R.logs = r.body.logs;
  }
  function bytes(n) {
    if (n < 1024) return `${n} B`;
    if (n < 1024 ** 2) return `${(n / 1024).toFixed(1)} KiB`;
    if (n < 1024 ** 3) return `${(n / 1024 ** 2).toFixed(1)} MiB`;
    return `${(n / 1024 ** 3).toFixed(2)} GiB`;
  }

  // Opening a log starts every view afresh: nothing of the last log (its frame,
  // plan, plots, prediction, driven path, inspector, log panel) stays over the new one.
  function resetViews(name) {
    cancelPredict(); cancelClip();
    R.planIndex = -2; R.prediction = null; R.series = null; R.frames = 0;
    R.header = null; R.extras = null; R.future = null; R.truth = null; R.events = [];
    D.plan = null; D.status = null; D.header = null; D.pinned = -1; D.hover = -1; D.pendingGoal = null;
    if (D.bitmap) { D.bitmap.close(); D.bitmap = null; }
    const cv = $("camera");
    cv.getContext("2d").clearRect(0, 0, cv.width, cv.height);
    $("no-frame").hidden = false;
    $("no-frame").textContent = `opening ${name}…`;
    $("tooltip").hidden = true;
    $("traj-info").textContent = "";
    $("rp-predict-info").textContent = "Runs the model on the frame shown, draws its trajectories coloured by error against the path driven (green: small, red: large; the best thick).";
    $("rp-truth-info").textContent = "";
    $("rp-clip-info").textContent = "";
    C.addSeries({ zacc: [], bumpiness: [], speed: [], cost: [], latency: [] }, true);
    drawBump();
    window.__inspector.setSource(source);
  }
  async function openLog(name) {
    pause();
    const r = await C.api("/api/replay/open", { name });
    if (!r.ok) return false;
    const s = r.body;
    resetViews(name);
    R.log = s;
    document.body.classList.remove("no-log");
    for (const tr of $("rp-logs").querySelectorAll("tbody tr")) tr.classList.toggle("open", tr.dataset.name === name);
    const tl = $("rp-timeline");
    tl.min = s.start; tl.max = s.end; tl.step = 0.001; tl.value = s.start; tl.disabled = false;
    $("replay-title").textContent = `replay: ${name} (${fmt(s.duration, 1)} s, ${s.frames} frames${s.truncated ? ", truncated" : ""})`;
    C.setPill("conn", "ok", "replay");
    if (s.notice) C.notify("info", s.notice);
    C.notify("ok", `opened ${name}: ${s.frames} frames, ${fmt(s.duration, 1)} s, in ${fmt(s.open_seconds * 1000, 0)} ms`);
    $("rp-csv").href = `/api/replay/series?format=csv&client=${CLIENT}`;
    drawMarks();
    loadSeries(s.name);
    loadEvents(s.name);
    await seek(s.start);
    return true;
  }

  // --- the inspector and the log panel over the log's topics (static/inspector.js) ------
  const offset = () => (R.header && R.extras ? R.header.stamp - R.extras.t_frame : 0); // stamp - log time
  const source = {
    kind: "replay",
    ready: () => !!(R.log && R.extras),
    topics: () => getJson(`/api/replay/topics?t=${R.t.toFixed(4)}&client=${CLIENT}`),
    message: (name) => getJson(`/api/replay/message?topic=${encodeURIComponent(name)}&t=${R.t.toFixed(4)}&client=${CLIENT}`),
    async plot(topic, path) {
      const r = await getJson(`/api/replay/field?topic=${encodeURIComponent(topic)}&path=${encodeURIComponent(path)}&client=${CLIENT}`);
      return r.ok ? r.body : { ok: false, detail: r.body.detail };
    },
    unplot: () => null,
    now: () => (R.log ? R.headerStampT() : null),
    seek: (stamp) => { pause(); return seek(stamp - offset()); },
    get start() { return R.log ? R.log.start + offset() : 0; },
  };
  async function loadEvents(name) {
    const r = await getJson(`/api/replay/events?client=${CLIENT}`);
    if (!r.ok || !R.log || R.log.name !== name) return;
    R.events = r.body.events;
    window.__inspector.addLog(r.body.events, true);
  }

  async function loadSeries(name) {
    const note = $("series-progress");
    for (let i = 0; i < 120; i++) {
      if (!R.log || R.log.name !== name) return;
      const r = await getJson(`/api/replay/series?wait=1&client=${CLIENT}`);
      if (!r.ok || !R.log || R.log.name !== name) { note.hidden = true; return; }
      if (r.body.ready) { note.hidden = true; R.series = r.body.data; feedSeries(); return; }
      note.hidden = false;
      note.textContent = `reading the log for the plots: ${Math.round(100 * (r.body.progress || 0))}%`;
    }
  }

  function bisect(arr, t) { // first index with arr[i][0] > t
    let lo = 0, hi = arr.length;
    while (lo < hi) { const m = (lo + hi) >> 1; if (arr[m][0] <= t) lo = m + 1; else hi = m; }
    return lo;
  }
  function feedSeries() {
    if (!R.series) return;
    const t = R.headerStampT();
    const data = {};
    for (const name of ["zacc", "bumpiness", "speed", "cost", "latency"]) {
      const arr = R.series[name] || [];
      const hi = bisect(arr, t), lo = bisect(arr, t - 31);
      data[name] = arr.slice(lo, hi);
    }
    C.onJson({ type: "series", reset: true, data });
  }
  // series use the messages' stamps; log time and stamps agree in our logs, but take the frame's stamp
  R.headerStampT = () => (R.header ? R.header.stamp + (R.t - R.extras.t_frame) : R.t);

  // --- frames --------------------------------------------------------------------
  // Ask for the frame at t; resolves once it is painted. Only one request in flight:
  // a newer wish replaces an older one that has not started.
  function seek(t) {
    if (!R.log) return Promise.resolve(false);
    t = Math.min(Math.max(t, R.log.start), R.log.end);
    return new Promise((resolve) => {
      if (R.wanted) R.wanted.resolve(false);
      R.wanted = { t, resolve };
      pump();
    });
  }
  async function pump() {
    if (R.inflight || !R.wanted) return;
    const w = R.wanted;
    R.wanted = null;
    R.inflight = true;
    let ok = false;
    try { ok = await fetchFrame(w.t); } finally { R.inflight = false; }
    w.resolve(ok);
    pump();
  }
  async function fetchFrame(t) {
    const seq = ++R.reqSeq;
    const url = `/api/replay/frame?t=${t.toFixed(4)}&seq=${seq}&have_plan=${R.planIndex}&depth=${D.depth ? 1 : 0}&client=${CLIENT}`;
    let r;
    try { r = await fetch(url); } catch (e) { C.notify("error", `frame: ${e}`); return false; }
    if (!r.ok) {
      let j = {}; try { j = await r.json(); } catch (e) { /* */ }
      if (r.status === 401) j.detail = NEEDS_TOKEN;
      C.notify("error", `frame: ${j.detail || r.statusText} (${r.status})`);
      return false;
    }
    const buf = await r.arrayBuffer();
    const n = new DataView(buf).getUint32(0, true);
    const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
    const x = header.replay;
    R.t = t; R.header = header; R.extras = x; R.future = x.future || null; R.truth = x.truth || null;
    if (x.camera && (!D.camera || D.camera.width !== x.camera.width || D.camera.fx !== x.camera.fx)) C.onJson(x.camera);
    if (x.plan_index !== R.planIndex) {
      // the plan the page does not have yet: the live binary plan message, after the JPEG
      if (header.plan_bytes) C.onPlan(buf.slice(buf.byteLength - header.plan_bytes));
      else if (x.plan_index < 0) { D.plan = null; }
      R.planIndex = x.plan_index;
    }
    if (x.status) C.onJson(x.status);
    if (R.prediction && Math.abs(R.prediction.t_frame - x.t_frame) > 1e-6) { R.prediction = null; $("rp-predict-info").textContent = "prediction cleared (another frame)"; }
    C.onFrame(buf);
    await waitPainted(seq);
    R.frames++;
    updateReadout();
    feedSeries();
    drawBump();
    if (window.__inspector.fields.size) window.__inspector.drawFieldPlots();
    return true;
  }
  function waitPainted(seq) {
    return new Promise((resolve) => {
      const t0 = performance.now();
      const check = () => {
        const p = window.__paints;
        if ((p.length && p[p.length - 1].seq >= seq) || performance.now() - t0 > 3000) { R.paintedSeq = seq; resolve(); }
        else requestAnimationFrame(check);
      };
      check();
    });
  }

  function updateReadout() {
    const s = R.log, x = R.extras;
    if (!s || !x) return;
    $("rp-time").textContent = `${fmt(R.t - s.start, 2)} / ${fmt(s.duration, 2)} s  frame ${x.index + 1}/${x.frames}`;
    const tl = $("rp-timeline");
    if (!tl.matches(":active")) tl.value = R.t;
    const tr = R.truth;
    let info = "";
    if (R.future) info += `actual path: ${R.future.points.length} odometry points${R.future.complete ? "" : " (log ends)"}`;
    if (tr && tr.chosen_error) info += ` · chosen plan vs driven: mean ${fmt(tr.chosen_error.ade)} m, final ${fmt(tr.chosen_error.fde)} m over ${tr.chosen_error.steps} steps`;
    else if (!D.plan) info += " · no plan in the log at this time";
    $("rp-truth-info").textContent = info;
  }

  // --- drawing: the actual future path and the predictions -----------------------------
  function strokeRuns(ctx, S, runs) {
    for (const run of runs) {
      if (run.length < 2) continue;
      ctx.moveTo(run[0][0] * S, run[0][1] * S);
      for (let i = 1; i < run.length; i++) ctx.lineTo(run[i][0] * S, run[i][1] * S);
    }
  }
  function errColor(e, lo, hi) { // green (small error) -> red (large)
    let f = hi > lo ? (e - lo) / (hi - lo) : 0;
    if (!(f >= 0)) f = 1;
    f = Math.min(1, f);
    return `rgb(${Math.round(60 + 195 * f)},${Math.round(220 - 170 * f)},60)`;
  }
  D.drawHooks.push((ctx, S) => {
    const p = R.prediction;
    if (p) {
      const errs = p.ade.filter((e) => e !== null);
      const lo = errs.length ? Math.min(...errs) : 0, hi = errs.length ? Math.max(...errs) : 1;
      ctx.lineCap = "round"; ctx.lineJoin = "round";
      for (let k = 0; k < p.K; k++) {
        if (k === p.best) continue;
        ctx.strokeStyle = errColor(p.ade[k], lo, hi);
        ctx.lineWidth = p.sources[k] === "sampled" ? 1.5 : 3;
        ctx.beginPath(); strokeRuns(ctx, S, p.polylines[k]); ctx.stroke();
      }
      if (p.best >= 0) {
        ctx.strokeStyle = "rgba(0,0,0,0.8)"; ctx.lineWidth = 7;
        ctx.beginPath(); strokeRuns(ctx, S, p.polylines[p.best]); ctx.stroke();
        ctx.strokeStyle = errColor(p.ade[p.best], lo, hi); ctx.lineWidth = 4;
        ctx.beginPath(); strokeRuns(ctx, S, p.polylines[p.best]); ctx.stroke();
      }
    }
    if (R.future && $("rp-truth").checked && R.future.runs.length) {
      ctx.lineCap = "round"; ctx.lineJoin = "round";
      ctx.strokeStyle = "rgba(0,0,0,0.85)"; ctx.lineWidth = 7; ctx.setLineDash([]);
      ctx.beginPath(); strokeRuns(ctx, S, R.future.runs); ctx.stroke();
      ctx.strokeStyle = TRUTH; ctx.lineWidth = 3.5;
      ctx.beginPath(); strokeRuns(ctx, S, R.future.runs); ctx.stroke();
      const last = R.future.runs[R.future.runs.length - 1];
      const q = last[last.length - 1];
      ctx.font = "bold 20px system-ui"; ctx.fillStyle = TRUTH;
      ctx.fillText("driven", q[0] * S + 8, q[1] * S);
    }
  });
  $("rp-truth").addEventListener("change", () => C.requestDraw(false));

  function drawBump() {
    const cv = $("rp-bump");
    C.fitCanvas(cv);
    const c = cv.getContext("2d");
    const W = cv.width, H = cv.height;
    c.clearRect(0, 0, W, H);
    const tr = R.truth;
    c.fillStyle = "#8b95a3"; c.font = "10px system-ui";
    if (!tr) { c.fillText("no plan in the log at this time", 8, H / 2); return; }
    const a = tr.bump_actual, p = tr.bump_predicted;
    const vals = [...a, ...p].filter((v) => v !== null && isFinite(v));
    const hi = Math.max(1e-3, ...vals) * 1.1;
    const X = (i) => 30 + (i / Math.max(1, a.length - 1)) * (W - 36);
    const Y = (v) => H - 12 - (v / hi) * (H - 16);
    c.fillText(fmt(hi, 2), 2, 10); c.fillText("0", 2, H - 12);
    c.fillText(`+${fmt(tr.dt, 1)} s`, 30, H - 1); c.fillText(`+${fmt(tr.dt * a.length, 1)} s`, W - 34, H - 1);
    for (const [series, color] of [[a, "#ffffff"], [p, "#ff00aa"]]) {
      c.strokeStyle = color; c.lineWidth = 1.5; c.beginPath();
      let pen = false;
      series.forEach((v, i) => { if (v === null) { pen = false; return; } if (pen) c.lineTo(X(i), Y(v)); else c.moveTo(X(i), Y(v)); pen = true; });
      c.stroke();
    }
  }

  function drawMarks() { // plan times on a strip under the timeline
    const cv = $("rp-marks"), c = cv.getContext("2d");
    c.clearRect(0, 0, cv.width, cv.height);
    if (!R.log) return;
    const s = R.log, span = s.end - s.start || 1;
    c.fillStyle = "#ff00aa";
    for (const t of s.plan_times || []) c.fillRect(((t - s.start) / span) * cv.width, 2, 1, 6);
  }

  // --- transport ----------------------------------------------------------------------
  function frameIndexAt(t) {
    const ft = R.log.frame_times;
    let lo = 0, hi = ft.length;
    while (lo < hi) { const m = (lo + hi) >> 1; if (ft[m] <= t + 1e-6) lo = m + 1; else hi = m; }
    return lo - 1;
  }
  async function step(d) {
    if (!R.log) return;
    pause();
    const ft = R.log.frame_times;
    const i = Math.min(Math.max(frameIndexAt(R.t) + d, 0), ft.length - 1);
    return seek(ft[i]);
  }
  let playToken = 0;
  async function play() {
    if (!R.log || R.playing) return;
    const ft = R.log.frame_times;
    if (frameIndexAt(R.t) >= ft.length - 1) await seek(R.log.start);
    R.playing = true;
    $("rp-play").textContent = "❚❚ Pause";
    const token = ++playToken;
    let wall0 = performance.now(), t0 = R.t, speed = R.speed;
    while (R.playing && token === playToken) {
      if (R.speed !== speed) { speed = R.speed; wall0 = performance.now(); t0 = R.t; }
      const i = frameIndexAt(R.t);
      if (i >= ft.length - 1) break;
      const next = ft[i + 1];
      if (speed !== "max") {
        const due = wall0 + ((next - t0) / speed) * 1000;
        const wait = due - performance.now();
        if (wait > 0) await new Promise((r) => setTimeout(r, wait));
        if (!R.playing || token !== playToken) break;
        // late: skip to the frame that is due now (the wall clock leads)
        const tNow = t0 + ((performance.now() - wall0) / 1000) * speed;
        const j = Math.max(i + 1, Math.min(frameIndexAt(tNow), ft.length - 1));
        await seek(ft[j]);
      } else {
        await seek(next); // as fast as possible: the next frame once this one is painted
      }
    }
    if (token === playToken) pause();
  }
  function pause() {
    R.playing = false;
    playToken++;
    $("rp-play").textContent = "▶ Play";
  }
  $("rp-play").addEventListener("click", () => (R.playing ? pause() : play()));
  $("rp-prev").addEventListener("click", () => step(-1));
  $("rp-next").addEventListener("click", () => step(1));
  $("rp-speed").addEventListener("change", (ev) => { R.speed = ev.target.value === "max" ? "max" : parseFloat(ev.target.value); });
  $("rp-timeline").addEventListener("input", (ev) => { pause(); seek(parseFloat(ev.target.value)); });
  $("rp-refresh").addEventListener("click", loadLogs);
  $("depth-toggle").addEventListener("change", () => { if (R.log) seek(R.t); });
  window.addEventListener("keydown", (ev) => {
    const t = ev.target;
    if (t && ((t.tagName === "INPUT" && t.type !== "checkbox" && t.type !== "range") || t.tagName === "SELECT" || t.tagName === "TEXTAREA")) return;
    if (ev.code === "Space") { ev.preventDefault(); R.playing ? pause() : play(); }
    else if (ev.key === "ArrowRight") { ev.preventDefault(); step(1); }
    else if (ev.key === "ArrowLeft") { ev.preventDefault(); step(-1); }
    else if (ev.key === "Escape") { D.pinned = -1; C.requestDraw(false); }
  });
  // space on a focused button would also click it (on keyup): it is play/pause here
  window.addEventListener("keyup", (ev) => { if (ev.code === "Space" && ev.target && ev.target.tagName === "BUTTON") ev.preventDefault(); });

  // --- predict here -------------------------------------------------------------------
  async function loadModels() {
    const r = await getJson("/api/replay/models");
    if (!r.ok) return;
    const sel = $("rp-model");
    sel.innerHTML = "";
    for (const m of r.body.models) {
      const o = document.createElement("option");
      o.value = m.id; o.textContent = m.label + (m.available ? "" : " (no weights yet)");
      o.disabled = !m.available;
      sel.appendChild(o);
    }
    const first = [...sel.options].find((o) => !o.disabled);
    if (first) sel.value = first.value;
  }
  function parseCommands(text) {
    text = text.trim();
    if (!text) return null;
    return text.split(/[;\n]/).map((s) => s.trim()).filter(Boolean).map((s) => s.split(/[\s,]+/).map(Number));
  }
  async function predict() {
    if (!R.log || !R.extras) return null;
    const body = { t: R.extras.t_frame, model: $("rp-model").value, samples: Math.max(0, parseInt($("rp-k").value || "0", 10)), logged: $("rp-logged").checked };
    const cmds = parseCommands($("rp-commands").value);
    if (cmds) body.commands = cmds;
    cancelPredict();
    const job = { abort: new AbortController(), t0: performance.now(), log: R.log.name, t: R.extras.t_frame };
    R.predicting = job;
    const info = $("rp-predict-info");
    $("rp-predict-progress").hidden = false; $("rp-predict-cancel").hidden = false; $("rp-predict").disabled = true;
    const timer = setInterval(() => { info.textContent = `predicting… ${fmt((performance.now() - job.t0) / 1000, 1)} s`; }, 200);
    info.textContent = "predicting…";
    let r;
    try {
      const resp = await fetch("/api/replay/predict", {
        method: "POST", signal: job.abort.signal, credentials: "same-origin",
        headers: { "Content-Type": "application/json", "X-Client-Id": D.client },
        body: JSON.stringify(body),
      });
      let j = {};
      try { j = await resp.json(); } catch (e) { j = {}; }
      if (resp.status === 401) j.detail = NEEDS_TOKEN;
      r = { ok: resp.ok, status: resp.status, body: j };
    } catch (e) {
      r = { ok: false, status: 0, body: { detail: job.abort.signal.aborted ? "prediction cancelled" : `predict: ${e}` } };
    } finally {
      clearInterval(timer);
      if (R.predicting === job) { R.predicting = null; $("rp-predict-progress").hidden = true; $("rp-predict-cancel").hidden = true; $("rp-predict").disabled = false; }
    }
    if (job.abort.signal.aborted || !R.log || R.log.name !== job.log || !R.extras || Math.abs(R.extras.t_frame - job.t) > 1e-6) {
      if (job.abort.signal.aborted && R.log && R.log.name === job.log) info.textContent = "prediction cancelled";
      return null; // cancelled, or another log or frame since: its result no longer applies
    }
    if (!r.ok) { info.textContent = r.body.detail || "prediction failed"; C.notify("error", `predict: ${r.body.detail || r.status}`); return null; }
    const p = r.body;
    R.prediction = p;
    const b = p.best;
    const logged = p.sources.indexOf("logged");
    let text = `${p.model}: ${p.K} sequences, H=${p.H}, ${fmt(p.latency * 1000, 0)} ms. `;
    if (b >= 0) text += `Best (${p.sources[b]} #${b}): mean error ${fmt(p.ade[b])} m, final ${fmt(p.fde[b])} m over ${p.actual.steps} steps. `;
    if (logged >= 0 && p.ade[logged] !== null) text += `Logged commands: mean error ${fmt(p.ade[logged])} m, final ${fmt(p.fde[logged])} m.`;
    if (p.actual.steps === 0) text += "No driven path after this frame to compare with.";
    $("rp-predict-info").textContent = text;
    C.requestDraw(false);
    return p;
  }
  // The model runs in one piece on the server: "Cancel" drops its answer (the
  // server finishes the forward pass, a fraction of a second to a few seconds).
  function cancelPredict() {
    const job = R.predicting;
    if (!job) return;
    R.predicting = null;
    job.abort.abort();
    $("rp-predict-progress").hidden = true; $("rp-predict-cancel").hidden = true; $("rp-predict").disabled = false;
  }
  $("rp-predict").addEventListener("click", predict);
  $("rp-predict-cancel").addEventListener("click", cancelPredict);
  $("rp-clear").addEventListener("click", () => { R.prediction = null; C.requestDraw(false); $("rp-predict-info").textContent = ""; });

  // --- export ------------------------------------------------------------------------
  $("rp-clip").addEventListener("click", async () => {
    if (!R.log) return;
    const rel = R.t - R.log.start;
    let a = parseFloat($("rp-clip-start").value), b = parseFloat($("rp-clip-end").value);
    if (!isFinite(a)) a = Math.max(0, rel - 2);
    if (!isFinite(b)) b = Math.min(R.log.duration, rel + 3);
    const fmtSel = $("rp-clip-format").value;
    cancelClip();
    const id = "clip" + Math.random().toString(36).slice(2, 12);
    const job = { id, abort: new AbortController(), log: R.log.name };
    R.clipJob = job;
    const url = `/api/replay/clip?start=${(R.log.start + a).toFixed(3)}&end=${(R.log.start + b).toFixed(3)}&format=${fmtSel}&job=${id}&client=${CLIENT}`;
    C.notify("info", `rendering the ${fmtSel.toUpperCase()} clip ${fmt(a, 1)}–${fmt(b, 1)} s…`);
    const bar = $("rp-clip-progress"), info = $("rp-clip-info");
    bar.hidden = false; bar.value = 0; $("rp-clip-cancel").hidden = false; $("rp-clip").disabled = true;
    info.textContent = "waiting for the export to start…";
    const poll = setInterval(async () => {
      const pr = await fetch(`/api/replay/clip/progress?job=${id}`).then((x) => (x.ok ? x.json() : null)).catch(() => null);
      if (!pr || R.clipJob !== job) return;
      if (pr.total) { bar.max = pr.total; bar.value = pr.done; info.textContent = `${pr.state}: frame ${pr.done} of ${pr.total}`; }
      else info.textContent = pr.state === "waiting" ? "waiting behind another export…" : pr.state;
    }, 300);
    let r;
    try { r = await fetch(url, { signal: job.abort.signal }); } catch (e) { r = null; }
    clearInterval(poll);
    const mine = R.clipJob === job;
    if (mine) { R.clipJob = null; bar.hidden = true; $("rp-clip-cancel").hidden = true; $("rp-clip").disabled = false; }
    if (!r || !r.ok) {
      let j = {}; if (r) { try { j = await r.json(); } catch (e) { /* */ } }
      if (r && r.status === 401) j.detail = NEEDS_TOKEN;
      const text = job.cancelled ? "clip export cancelled" : `clip: ${j.detail || (r ? r.status : "failed")}`; // 503: other exports are running or waiting
      if (mine || job.cancelled) info.textContent = text;
      C.notify(job.cancelled ? "info" : "error", text);
      return;
    }
    info.textContent = "";
    const blob = await r.blob();
    const link = document.createElement("a");
    link.href = URL.createObjectURL(blob);
    link.download = `clip_${fmt(a, 1)}-${fmt(b, 1)}.${fmtSel}`;
    document.body.appendChild(link); link.click(); link.remove();
    C.notify("ok", `clip: ${r.headers.get("X-Frames")} frames, ${bytes(blob.size)}`);
  });

  // Cancel asks the server to stop rendering (it stops at the next frame), and drops the answer.
  function cancelClip() {
    const job = R.clipJob;
    if (!job) return;
    job.cancelled = true;
    fetch("/api/replay/clip/cancel", { method: "POST", headers: { "Content-Type": "application/json", "X-Client-Id": D.client }, body: JSON.stringify({ job: job.id }) }).catch(() => null);
    setTimeout(() => job.abort.abort(), 1500); // the 409 "cancelled" normally comes first
  }
  $("rp-clip-cancel").addEventListener("click", cancelClip);

  // test hooks
  R.open = openLog; R.seek = seek; R.play = play; R.pause = pause; R.step = step; R.predict = predict; R.loadLogs = loadLogs;
  R.setSpeed = (s) => { R.speed = s; };

  (async () => {
    document.body.classList.add("no-log"); // the replay lands on the log list
    C.setPill("conn", "warn", "replay");
    $("hud-mode").textContent = "replay";
    const cfg = await getJson("/api/config");
    if (cfg.ok) C.setScene(cfg.body.viser_port);
    await Promise.all([loadLogs(), loadModels()]);
    const want = new URLSearchParams(location.search).get("log") || (cfg.ok && cfg.body.open);
    if (want) await openLog(want);
    R.ready = true;
  })();
})();
