// cropnav dashboard page. No build step, no libraries: one WebSocket (/ws) for
// everything live, REST (/api/...) for every request. See docs/DASHBOARD.md.
"use strict";

(() => {
  // --- identity ------------------------------------------------------------------
  function newId() {
    if (window.crypto && crypto.randomUUID) return crypto.randomUUID().replace(/-/g, "").slice(0, 16);
    return Math.random().toString(36).slice(2, 10) + Math.random().toString(36).slice(2, 10);
  }
  let CLIENT = sessionStorage.getItem("cropnav-client");
  if (!CLIENT || !/^[A-Za-z0-9_-]{4,64}$/.test(CLIENT)) {
    CLIENT = newId();
    sessionStorage.setItem("cropnav-client", CLIENT);
  }
  // The client id is public (every page sees who holds control); what proves
  // control is the capability /api/control/take returns: kept here, in this
  // page's memory only (never in a URL or storage), sent as X-Control. The
  // entrance's token is an HttpOnly cookie the browser sends by itself.
  let CAP = null;

  // Same stops as dashboard/overlay.py (matplotlib viridis at 17 points).
  const VIRIDIS = [
    [0x44, 0x01, 0x54], [0x48, 0x18, 0x6a], [0x47, 0x2d, 0x7b], [0x42, 0x40, 0x86],
    [0x3b, 0x52, 0x8b], [0x33, 0x63, 0x8d], [0x2c, 0x72, 0x8e], [0x26, 0x82, 0x8e],
    [0x21, 0x91, 0x8c], [0x1f, 0xa0, 0x88], [0x28, 0xae, 0x80], [0x3f, 0xbc, 0x73],
    [0x5e, 0xc9, 0x62], [0x84, 0xd4, 0x4b], [0xad, 0xdc, 0x30], [0xd8, 0xe2, 0x19],
    [0xfd, 0xe7, 0x25],
  ];
  const CHOSEN = "rgb(255,0,170)";
  const GOAL = "rgb(255,64,32)";
  const SCALE = 2; // canvas pixels per image pixel

  function viridis(t) {
    if (!(t >= 0)) t = 0;
    if (t > 1) t = 1;
    const x = t * (VIRIDIS.length - 1);
    const i = Math.min(Math.floor(x), VIRIDIS.length - 2);
    const f = x - i;
    const a = VIRIDIS[i], b = VIRIDIS[i + 1];
    return [0, 1, 2].map((c) => Math.round(a[c] * (1 - f) + b[c] * f));
  }

  const $ = (id) => document.getElementById(id);
  // replay mode (dashboard/replay.py serves this page with <body class="replay">):
  // no WebSocket; static/replay.js feeds the same handlers with logged messages
  const REPLAY = document.body.classList.contains("replay");
  const state = {
    client: CLIENT,
    connected: false,
    seq: 0,
    frames: 0,
    header: null,
    bitmap: null,
    plan: null,
    status: null,
    camera: null,
    control: { holder: null },
    health: null,
    hover: -1,
    pinned: -1,
    depth: false,
    showAll: false, // "all": every sample; else the chosen one and the showN cheapest
    showN: 20,
    waypoints: { items: [], running: false, note: "" },
    events: [], // the agent's events seen by this page (arrival, failure, e-stop, ...)
    series: { zacc: [], bumpiness: [], speed: [], cost: [], latency: [] },
    teleopSent: [],
    lastCommand: { speed: 0, steering: 0 },
    viserPort: null,
    notices: [],
    replay: REPLAY,
    drawHooks: [], // extra overlay painters (ctx, SCALE), called after the plan and goal
    logHooks: [], // (entries, reset): the log panel (static/inspector.js)
    fieldHooks: [], // (data, reset): the inspector's field plots
  };
  const paints = []; // {seq, stamp, kind, t}: wall-clock ms of each paint, for tests and the bench
  window.__paints = paints;
  window.__dash = state;

  // --- notices ---------------------------------------------------------------------
  function notify(level, text, { event = false } = {}) {
    const li = document.createElement("li");
    li.className = event ? `ev ev-${level}` : level;
    const t = document.createElement("span");
    t.className = "t";
    t.textContent = new Date().toLocaleTimeString();
    li.appendChild(t);
    li.appendChild(document.createTextNode(text));
    const ul = $("notices");
    ul.insertBefore(li, ul.firstChild);
    while (ul.children.length > 30) ul.removeChild(ul.lastChild);
    state.notices.push({ level, text });
    if (state.notices.length > 100) state.notices.shift();
  }

  // --- REST ------------------------------------------------------------------------
  async function api(path, body, { quiet = false } = {}) {
    let r, j = {};
    try {
      r = await fetch(path, {
        method: "POST",
        headers: Object.assign({ "Content-Type": "application/json", "X-Client-Id": CLIENT }, CAP ? { "X-Control": CAP } : {}),
        body: JSON.stringify(body === undefined ? {} : body),
      });
    } catch (e) {
      if (!quiet) notify("error", `${path}: dashboard unreachable (${e})`);
      return { ok: false, status: 0, body: {} };
    }
    try { j = await r.json(); } catch (e) { j = {}; }
    if (r.status === 401) j.detail = "this page needs the dashboard's token: open the URL the server printed (…/?token=…)";
    // control was lost (taken afresh elsewhere, freed): forget the capability
    if (r.status === 409 && CAP && /take control first|held by another browser/.test(j.detail || "")) { CAP = null; updateControl(); }
    if (!r.ok && !quiet) notify("error", `${path.replace("/api/", "")}: ${j.detail || r.statusText} (${r.status})`);
    return { ok: r.ok, status: r.status, body: j };
  }

  // --- WebSocket ---------------------------------------------------------------------
  let ws = null;
  let backoff = 250;
  function connect() {
    const proto = location.protocol === "https:" ? "wss" : "ws";
    ws = new WebSocket(`${proto}://${location.host}/ws?client=${encodeURIComponent(CLIENT)}`);
    ws.binaryType = "arraybuffer";
    ws.onopen = () => {
      state.connected = true;
      backoff = 250;
      setPill("conn", "ok", "live");
      if (state.depth) send({ type: "view", depth: true });
      if (CAP) send({ type: "hold", capability: CAP });
    };
    ws.onclose = () => {
      state.connected = false;
      setPill("conn", "bad", "offline");
      setTimeout(connect, backoff);
      backoff = Math.min(backoff * 2, 4000);
    };
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") onJson(JSON.parse(ev.data));
      else onBinary(ev.data);
    };
  }
  function send(obj) {
    if (ws && ws.readyState === 1) ws.send(JSON.stringify(obj));
  }

  const decoder = new TextDecoder();
  // dashboard/frames.py: a binary message is a uint32 LE header length, the
  // JSON header, its payload; the header's type says which: "frame" (a camera
  // frame, its JPEG) or "plan" (overlay.plan_payload, its arrays)
  function readHeader(buf) {
    const n = new DataView(buf).getUint32(0, true);
    return { header: JSON.parse(decoder.decode(new Uint8Array(buf, 4, n))), start: 4 + n };
  }
  function onBinary(buf) {
    const m = readHeader(buf);
    if (m.header.type === "plan") onPlan(buf, m);
    else onFrame(buf, m);
  }
  let decoding = 0;
  function onFrame(buf, m) {
    const { header, start } = m || readHeader(buf);
    // a replayed frame may carry the plan message after its JPEG: plan_bytes long
    const end = buf.byteLength - (header.plan_bytes || 0);
    const blob = new Blob([new Uint8Array(buf, start, end - start)], { type: "image/jpeg" });
    decoding++;
    createImageBitmap(blob).then((bmp) => {
      decoding--;
      // a frame that decoded after a newer one is stale: drop it
      if (state.header && header.kind === state.header.kind && header.seq < state.header.seq) { bmp.close(); return; }
      if (state.bitmap) state.bitmap.close();
      state.bitmap = bmp;
      state.header = header;
      applyOverlay(header);
      state.seq = header.seq;
      state.frames++;
      noteFrame(header);
      requestDraw(true);
    }).catch(() => { decoding--; });
  }

  function onJson(m) {
    switch (m.type) {
      case "hello":
        $("robot-name").textContent = m.robot;
        setScene(m.viser_port);
        break;
      case "camera":
        state.camera = m;
        resizeCanvas();
        break;
      case "status": {
        const was = state.plan ? planApplies(state.plan) : null;
        state.status = m;
        updateStatus();
        if (state.plan && planApplies(state.plan) !== was) { updateTrajInfo(); requestDraw(false); }
        break;
      }
      case "control":
        state.control = m;
        if (m.holder !== CLIENT) CAP = null;
        updateControl();
        break;
      case "scene_goal":
        // a shift-click in the 3D scene: filled in here; only the holder can send it
        $("goal-x").value = m.x; $("goal-y").value = m.y; $("goal-frame").value = "odom";
        notify("info", `3D scene: goal (${fmt(m.x)}, ${fmt(m.y)}) odom filled in: ${iHold() ? "press Send goal to set it" : "take control to set it"}`);
        break;
      case "series":
        addSeries(m.data, m.reset);
        break;
      case "health":
        state.health = m;
        updateHealth();
        if (m.holder !== state.control.holder) { state.control.holder = m.holder; if (m.holder !== CLIENT) CAP = null; updateControl(); }
        break;
      case "notice":
        notify(m.level || "info", m.text);
        break;
      case "event":
        onEvent(m);
        break;
      case "log":
        for (const f of state.logHooks) f(m.entries || [], true);
        break;
      case "waypoints":
        state.waypoints = m;
        updateWaypoints();
        requestDraw(false);
        break;
      case "fields":
        for (const f of state.fieldHooks) f(m.data || {}, !!m.reset);
        break;
    }
  }

  // a binary plan message (overlay.plan_payload): live from the WebSocket, in
  // replay after the frame's JPEG (replay.js)
  function onPlan(buf, m) {
    const { header, start } = m || readHeader(buf);
    const p = unpackPlan(header, buf, start);
    state.plan = p;
    if (state.pinned >= p.K) state.pinned = -1;
    state.hover = -1;
    drawColorbar();
    updateTrajInfo();
    requestDraw(false);
  }

  // --- the agent's events: arrival, failure (with its reason), e-stop --------------------
  const BANNER_KINDS = { arrived: "ok", failed: "error", estop: "error", released: "info", cancelled: "info" };
  let bannerTimer = 0;
  function onEvent(m) {
    state.events.push(m);
    if (state.events.length > 200) state.events.shift();
    for (const f of state.logHooks) f([m], false);
    if (m.kind === "fault" || m.kind === "fault_cleared" || m.kind === "mode") return; // the log panel's
    notify(m.level === "warn" ? "error" : m.level, m.text, { event: true });
    if (BANNER_KINDS[m.kind]) {
      const b = $("event-banner");
      b.textContent = m.kind === "arrived" ? "✔ " + m.text : m.kind === "failed" || m.kind === "estop" ? "✖ " + m.text : m.text;
      b.className = "ev-" + BANNER_KINDS[m.kind];
      b.hidden = false;
      clearTimeout(bannerTimer);
      bannerTimer = setTimeout(() => { b.hidden = true; }, m.kind === "estop" ? 10000 : 6000);
    }
  }

  // --- camera + overlay ----------------------------------------------------------------
  const canvas = $("camera");
  const ctx = canvas.getContext("2d");
  let drawPending = false, pendingIsFrame = false;

  // The HUD's frame rate is the camera's: frames counted over a window of their
  // own stamps, (n - 1) / (last stamp - first stamp). Frames that reach the
  // page late and together (a busy page, a stalled network) then cannot read
  // faster than the camera ran; counting arrivals per wall-clock second did
  // (a 10 Hz camera read 23-27 Hz after a stall).
  const FPS_WINDOW = 2.0; // s of camera time
  const fpsFrames = []; // {stamp (s, the camera's), t (ms, when it arrived)}
  function noteFrame(h) {
    const stamp = Number(h.stamp);
    if (!isFinite(stamp)) return;
    const last = fpsFrames[fpsFrames.length - 1];
    // another stream (depth) or a seek back (replay): start again
    if (last && (h.kind !== last.kind || stamp <= last.stamp)) fpsFrames.length = 0;
    fpsFrames.push({ stamp, t: performance.now(), kind: h.kind });
  }
  function frameRate(now) {
    while (fpsFrames.length && fpsFrames[0].t < now - 1000 * (FPS_WINDOW + 1)) fpsFrames.shift();
    while (fpsFrames.length > 2 && fpsFrames[0].stamp < fpsFrames[fpsFrames.length - 1].stamp - FPS_WINDOW) fpsFrames.shift();
    const n = fpsFrames.length;
    if (n < 2) return 0;
    const span = fpsFrames[n - 1].stamp - fpsFrames[0].stamp;
    if (!(span > 0)) return 0;
    if (span < 0.5 && now - fpsFrames[0].t < 1000) return null; // too few frames yet: one late stamp would swing it
    // no frame for a while (more than 2.5 intervals, at least 1 s): stalled
    if (now - fpsFrames[n - 1].t > Math.max(1000, 2500 * span / (n - 1))) return 0;
    return (n - 1) / span;
  }
  state.frameRate = () => frameRate(performance.now());

  function imageSize() {
    if (state.camera) return [state.camera.width, state.camera.height];
    if (state.bitmap) return [state.bitmap.width, state.bitmap.height];
    return [336, 188];
  }
  function resizeCanvas() {
    const [w, h] = imageSize();
    if (canvas.width !== w * SCALE || canvas.height !== h * SCALE) {
      canvas.width = w * SCALE;
      canvas.height = h * SCALE;
    }
  }
  function requestDraw(isFrame) {
    pendingIsFrame = pendingIsFrame || isFrame;
    if (drawPending) return;
    drawPending = true;
    requestAnimationFrame(() => {
      drawPending = false;
      const wasFrame = pendingIsFrame;
      pendingIsFrame = false;
      draw();
      if (wasFrame && state.header) {
        paints.push({ seq: state.header.seq, stamp: state.header.stamp, kind: state.header.kind, t: performance.timeOrigin + performance.now() });
        if (paints.length > 5000) paints.splice(0, paints.length - 5000);
      }
    });
  }

  function draw() {
    resizeCanvas();
    if (!state.bitmap) return;
    $("no-frame").hidden = true;
    ctx.drawImage(state.bitmap, 0, 0, canvas.width, canvas.height);
    drawPlan();
    drawGoal();
    drawPendingGoal();
    for (const f of state.drawHooks) f(ctx, SCALE);
  }

  function strokeRuns(runs) {
    for (const run of runs) {
      if (run.length < 2) continue;
      ctx.moveTo(run[0][0] * SCALE, run[0][1] * SCALE);
      for (let i = 1; i < run.length; i++) ctx.lineTo(run[i][0] * SCALE, run[i][1] * SCALE);
    }
  }

  // The page projects nothing: the server does (dashboard/overlay.py). A plan
  // message carries its trajectories' pixels at the plan's time; a frame taken
  // after the car moved carries them re-projected from where the car is then
  // (header.overlay, for the plan whose stamp it names), so that they stay on
  // the ground they were planned over. Both come packed (Pixels.raw in
  // overlay.py): k trajectories of n points, counts of 0.1 px (u, v), the raw
  // bytes in the plan message, their base64 (o.px) in a frame header's
  // overlay; a point behind the camera is not drawn, and a trajectory is drawn
  // as its runs of consecutive drawn points (Pixels.runs in overlay.py).
  function unpackRuns(o, bytes) {
    // Pixels.raw in overlay.py: per point a varint 0 (not drawn) or u then v
    // as varint zigzag+1 steps from a reference (after two drawn points their
    // straight continuation, else the last drawn point, else the previous
    // trajectory's first drawn point, else 0, 0), in counts of 0.1 px
    const bin = bytes || Uint8Array.from(atob(o.px), (c) => c.charCodeAt(0)), n = bin.length, out = [];
    let i = 0, anchor = [0, 0];
    const varint = () => {
      let v = 0, mul = 1, b;
      do { b = bin[i++]; v += (b & 127) * mul; mul *= 128; } while (b & 128 && i < n);
      return v;
    };
    const step = (code) => { const z = code - 1; return z & 1 ? -(z + 1) / 2 : z / 2; };
    for (let k = 0; k < o.k; k++) {
      const runs = [];
      let run = [], ref = null, prev = null, first = null, lastDrawn = false;
      for (let j = 0; j < o.n; j++) {
        const cu = varint();
        if (cu === 0) {
          if (run.length) { runs.push(run); run = []; }
          prev = null; lastDrawn = false;
          continue;
        }
        const base = j >= 2 && prev && lastDrawn ? [2 * ref[0] - prev[0], 2 * ref[1] - prev[1]] : ref || anchor;
        const u = base[0] + step(cu), v = base[1] + step(varint());
        prev = j >= 1 && lastDrawn ? ref : null;
        ref = [u, v];
        lastDrawn = true;
        if (!first) first = ref;
        run.push([u / 10, v / 10]);
      }
      if (run.length) runs.push(run);
      if (first) anchor = first;
      out.push(runs);
    }
    return out;
  }
  // overlay.py plan_payload: the header's scalars, and its buffers
  // ({name, dtype, shape, offset, length}, from the end of the header) read
  // from the message: total float32, costs/bump_max/command0 float16 as lists
  // with null where not finite, pixels (Pixels.raw) as each trajectory's runs
  function unpackPlan(header, buf, start) {
    const p = { ...header };
    delete p.buffers;
    const half = (h) => {
      const e = (h >> 10) & 31, f = h & 1023, sg = h & 0x8000 ? -1 : 1;
      return e === 31 ? null : sg * (e === 0 ? f * 2 ** -24 : (1 + f / 1024) * 2 ** (e - 15));
    };
    const READ = {
      "<f4": [4, (d, i) => { const x = d.getFloat32(4 * i, true); return isFinite(x) ? x : null; }],
      "<f2": [2, (d, i) => half(d.getUint16(2 * i, true))],
    };
    const bytes = {};
    for (const b of header.buffers) {
      if (b.name === "pixels") { bytes.pixels = new Uint8Array(buf, start + b.offset, b.length); continue; }
      const [size, get] = READ[b.dtype], d = new DataView(buf, start + b.offset, b.length);
      const flat = Array.from({ length: b.length / size }, (_, i) => get(d, i));
      const w = b.shape[1]; // (K,): a list; (K, W): a list of rows
      p[b.name] = b.shape.length > 1 ? Array.from({ length: b.shape[0] }, (_, k) => flat.slice(k * w, (k + 1) * w)) : flat;
    }
    p.polylines = p.planPolylines = p.pixels && bytes.pixels ? unpackRuns(p.pixels, bytes.pixels) : null;
    return p;
  }
  function applyOverlay(header) {
    const p = state.plan;
    if (!p) return;
    const o = header.overlay;
    p.polylines = o && o.plan === p.stamp ? unpackRuns(o) : p.planPolylines;
  }

  // A plan applies while the agent navigates. A status newer than the plan that
  // says another mode (idle after arriving, teleop, e-stop) makes it history: it
  // is drawn grey (the chosen trajectory only, dashed), and so is the goal.
  function planApplies(p) {
    const s = state.status;
    if (!p) return false;
    if (!s || !s.connected || s.stamp === undefined) return true;
    return s.mode === "navigate" || s.stamp < p.stamp;
  }
  state.planApplies = () => planApplies(state.plan);
  // which samples are drawn: all of them, or the showN cheapest (the chosen one always)
  function drawnSamples(p) {
    if (state.showAll || p.K <= state.showN + 1) return null; // null: all
    const key = `${p.stamp}:${state.showN}`;
    if (p._shownKey !== key) {
      const order = [...Array(p.K).keys()].filter((k) => k !== p.chosen);
      order.sort((a, b) => (p.total[a] ?? Infinity) - (p.total[b] ?? Infinity));
      p._shown = new Set(order.slice(0, state.showN));
      p._shownKey = key;
    }
    return p._shown;
  }
  function isShown(p, k) { const s = drawnSamples(p); return k === p.chosen || s === null || s.has(k); }
  state.isShown = (k) => state.plan ? isShown(state.plan, k) : false;

  function drawPlan() {
    const p = state.plan;
    if (!p || !p.polylines) return;
    const applies = planApplies(p);
    const shown = drawnSamples(p);
    // what was drawn, for tests: the frame it was drawn on and every trajectory's runs
    state.drawn = {
      seq: state.header ? state.header.seq : null, plan: p.stamp, polylines: p.polylines, stale: !applies,
      samples: applies ? (shown === null ? p.K : shown.size + 1) : 1,
    };
    const span = p.hi - p.lo || 1;
    ctx.lineJoin = "round";
    ctx.lineCap = "round";
    if (!applies) {
      if (p.polylines[p.chosen]) {
        ctx.setLineDash([10, 8]);
        ctx.strokeStyle = "rgba(0,0,0,0.6)"; ctx.lineWidth = 7;
        ctx.beginPath(); strokeRuns(p.polylines[p.chosen]); ctx.stroke();
        ctx.strokeStyle = "rgba(190,190,190,0.9)"; ctx.lineWidth = 3;
        ctx.beginPath(); strokeRuns(p.polylines[p.chosen]); ctx.stroke();
        ctx.setLineDash([]);
      }
      return;
    }
    {
      // one path per colour bin: thousands of samples stay cheap
      const BINS = 32;
      const bins = Array.from({ length: BINS }, () => []);
      for (let k = 0; k < p.K; k++) {
        if (k === p.chosen || (shown !== null && !shown.has(k))) continue;
        const t = p.total[k] === null ? 1 : (p.total[k] - p.lo) / span;
        bins[Math.max(0, Math.min(BINS - 1, Math.floor(t * BINS)))].push(k);
      }
      ctx.globalAlpha = 0.35;
      ctx.strokeStyle = "#000";
      ctx.lineWidth = 4;
      ctx.beginPath();
      for (let k = 0; k < p.K; k++) if (k !== p.chosen && (shown === null || shown.has(k))) strokeRuns(p.polylines[k]);
      ctx.stroke();
      ctx.globalAlpha = 1;
      ctx.lineWidth = 2;
      for (let b = 0; b < BINS; b++) {
        if (!bins[b].length) continue;
        const c = viridis((b + 0.5) / BINS);
        ctx.strokeStyle = `rgb(${c[0]},${c[1]},${c[2]})`;
        ctx.beginPath();
        for (const k of bins[b]) strokeRuns(p.polylines[k]);
        ctx.stroke();
      }
    }
    const sel = state.pinned >= 0 ? state.pinned : state.hover;
    if (sel >= 0 && sel !== p.chosen && p.polylines[sel]) {
      ctx.strokeStyle = "#fff";
      ctx.lineWidth = 5;
      ctx.beginPath();
      strokeRuns(p.polylines[sel]);
      ctx.stroke();
      const c = viridis(((p.total[sel] ?? p.hi) - p.lo) / span);
      ctx.strokeStyle = `rgb(${c[0]},${c[1]},${c[2]})`;
      ctx.lineWidth = 3;
      ctx.beginPath();
      strokeRuns(p.polylines[sel]);
      ctx.stroke();
    }
    if (p.polylines[p.chosen]) {
      ctx.strokeStyle = "#000";
      ctx.lineWidth = 10;
      ctx.beginPath();
      strokeRuns(p.polylines[p.chosen]);
      ctx.stroke();
      ctx.strokeStyle = CHOSEN;
      ctx.lineWidth = 6;
      ctx.beginPath();
      strokeRuns(p.polylines[p.chosen]);
      ctx.stroke();
    }
  }

  function drawArrow(x0, y0, x1, y1, color) {
    const a = Math.atan2(y1 - y0, x1 - x0), L = Math.hypot(x1 - x0, y1 - y0);
    if (!(L > 4)) return;
    for (const [w, c] of [[8, "#000"], [4, color]]) {
      ctx.lineWidth = w; ctx.strokeStyle = c; ctx.lineCap = "round";
      ctx.beginPath(); ctx.moveTo(x0, y0); ctx.lineTo(x1, y1);
      ctx.moveTo(x1, y1); ctx.lineTo(x1 - 16 * Math.cos(a - 0.45), y1 - 16 * Math.sin(a - 0.45));
      ctx.moveTo(x1, y1); ctx.lineTo(x1 - 16 * Math.cos(a + 0.45), y1 - 16 * Math.sin(a + 0.45));
      ctx.stroke();
    }
  }
  function drawWaypoints() {
    const h = state.header, items = state.waypoints.items || [];
    const px = h && h.waypoints_px;
    if (!px || !items.length) return;
    ctx.font = "bold 18px system-ui, sans-serif";
    for (let i = 0; i < px.length; i++) {
      const g = px[i];
      if (!g) continue;
      const x = g[0] * SCALE, y = g[1] * SCALE;
      if (x < -50 || y < -50 || x > canvas.width + 50 || y > canvas.height + 50) continue;
      ctx.lineWidth = 4; ctx.strokeStyle = "#000";
      ctx.beginPath(); ctx.arc(x, y, 11, 0, 2 * Math.PI); ctx.stroke();
      ctx.fillStyle = i === 0 && state.waypoints.active ? GOAL : "#ffb020";
      ctx.beginPath(); ctx.arc(x, y, 10, 0, 2 * Math.PI); ctx.fill();
      ctx.fillStyle = "#000";
      ctx.fillText(String(i + 1), x - 5, y + 6);
    }
  }
  function drawGoal() {
    drawWaypoints();
    const st = state.status;
    if (st && st.connected && st.has_goal === false) return; // no goal (arrived): not the last plan's either
    const g = (state.header && state.header.goal_px) || (state.plan && state.plan.goal_px);
    if (!g) return;
    const x = g[0] * SCALE, y = g[1] * SCALE;
    if (x < -50 || y < -50 || x > canvas.width + 50 || y > canvas.height + 50) return;
    const s = state.status, applies = !s || !s.connected || s.mode === "navigate";
    const color = applies ? GOAL : "rgb(170,170,170)";
    const tip = state.header && state.header.goal_dir_px;
    if (tip) drawArrow(x, y, tip[0] * SCALE, tip[1] * SCALE, color);
    ctx.lineWidth = 5;
    ctx.strokeStyle = "#fff";
    ctx.beginPath(); ctx.arc(x, y, 13, 0, 2 * Math.PI); ctx.stroke();
    ctx.lineWidth = 3;
    ctx.strokeStyle = color;
    ctx.beginPath(); ctx.arc(x, y, 13, 0, 2 * Math.PI); ctx.stroke();
    ctx.beginPath();
    ctx.moveTo(x - 20, y); ctx.lineTo(x - 6, y); ctx.moveTo(x + 6, y); ctx.lineTo(x + 20, y);
    ctx.moveTo(x, y - 20); ctx.lineTo(x, y - 6); ctx.moveTo(x, y + 6); ctx.lineTo(x, y + 20);
    ctx.stroke();
    ctx.font = "bold 20px system-ui, sans-serif";
    ctx.fillStyle = "#fff";
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 4;
    const label = applies ? "goal" : `goal (${s.mode === "estop" ? "e-stop" : s.mode})`;
    ctx.strokeText(label, x + 16, y - 14);
    ctx.fillText(label, x + 16, y - 14);
  }

  function drawPendingGoal() {
    const g = state.pendingGoal;
    if (!g) return;
    const x = (g.u + 0.5) * SCALE, y = (g.v + 0.5) * SCALE;
    ctx.setLineDash([6, 5]);
    for (const [w, c] of [[6, "#000"], [3, "#fff"]]) {
      ctx.lineWidth = w;
      ctx.strokeStyle = c;
      ctx.beginPath(); ctx.arc(x, y, 16, 0, 2 * Math.PI); ctx.stroke();
    }
    ctx.setLineDash([]);
    ctx.fillStyle = GOAL;
    ctx.beginPath(); ctx.arc(x, y, 4, 0, 2 * Math.PI); ctx.fill();
    if (g.u2 !== undefined) drawArrow(x, y, (g.u2 + 0.5) * SCALE, (g.v2 + 0.5) * SCALE, GOAL);
  }

  function drawColorbar() {
    const cb = $("colorbar");
    const c = cb.getContext("2d");
    const W = cb.width, H = cb.height;
    c.clearRect(0, 0, W, H);
    const x0 = 66, x1 = W - 60, y0 = 4, h = 14; // room on the right for K=4096
    for (let x = x0; x < x1; x++) {
      const v = viridis((x - x0) / (x1 - x0));
      c.fillStyle = `rgb(${v[0]},${v[1]},${v[2]})`;
      c.fillRect(x, y0, 1, h);
    }
    c.fillStyle = "#c8d0db";
    c.font = "11px system-ui, sans-serif";
    c.textBaseline = "middle";
    c.fillText("total cost", 2, y0 + h / 2);
    const p = state.plan;
    if (!p) return;
    c.textBaseline = "top";
    c.fillText(fmt(p.lo, 3), x0, y0 + h + 2);
    const hiText = fmt(p.hi, 3);
    c.fillText(hiText, x1 - c.measureText(hiText).width, y0 + h + 2);
    const tc = p.total[p.chosen];
    if (tc !== null && tc !== undefined) {
      const x = x0 + ((tc - p.lo) / (p.hi - p.lo || 1)) * (x1 - x0);
      c.fillStyle = CHOSEN;
      c.fillRect(x - 2, y0 - 3, 4, h + 6);
      const label = `chosen ${fmt(tc, 3)}`;
      const lw = c.measureText(label).width;
      const loW = c.measureText(fmt(p.lo, 3)).width, hiW = c.measureText(hiText).width;
      let lx = Math.max(x0 + loW + 6, Math.min(x - lw / 2, x1 - hiW - 6 - lw));
      if (lx + lw <= x1 - hiW - 4 && lx >= x0 + loW + 4) c.fillText(label, lx, y0 + h + 2);
    }
    c.fillStyle = "#c8d0db";
    c.textBaseline = "middle";
    c.fillText(`K=${p.K}`, x1 + 6, y0 + h / 2);
  }

  function fmt(v, d = 2) {
    if (v === null || v === undefined || !isFinite(v)) return "—";
    const a = Math.abs(v);
    if (a !== 0 && (a < 10 ** -d || a >= 1e5)) return v.toExponential(1);
    return v.toFixed(d);
  }

  // which trajectory is under the cursor (image pixel coordinates)
  function nearestTrajectory(u, v, maxDist) {
    const p = state.plan;
    if (!p || !p.polylines) return -1;
    let best = -1, bestD = maxDist * maxDist;
    const applies = planApplies(p);
    for (let k = 0; k < p.K; k++) {
      if (!isShown(p, k) || (!applies && k !== p.chosen)) continue;
      for (const run of p.polylines[k]) {
        for (let i = 1; i < run.length; i++) {
          const d = segDist2(u, v, run[i - 1][0], run[i - 1][1], run[i][0], run[i][1]);
          if (d < bestD || (d === bestD && k === p.chosen)) { bestD = d; best = k; }
        }
      }
    }
    return best;
  }
  function segDist2(px, py, ax, ay, bx, by) {
    const dx = bx - ax, dy = by - ay;
    const L = dx * dx + dy * dy;
    let t = L > 0 ? ((px - ax) * dx + (py - ay) * dy) / L : 0;
    t = Math.max(0, Math.min(1, t));
    const x = ax + t * dx - px, y = ay + t * dy - py;
    return x * x + y * y;
  }
  function eventToImage(ev) {
    const r = canvas.getBoundingClientRect();
    const [w, h] = imageSize();
    return [((ev.clientX - r.left) / r.width) * w - 0.5, ((ev.clientY - r.top) / r.height) * h - 0.5];
  }
  function trajTable(k) {
    const p = state.plan;
    const rows = p.cost_names.map((n, i) => `<tr><td>${esc(n)}</td><td class="v">${fmt(p.costs[k][i], 3)}</td></tr>`).join("");
    const cmd = p.command0 && p.command0[k] ? `${fmt(p.command0[k][0])} m/s, ${fmt(p.command0[k][1])} rad` : "—";
    return `<b>#${k}${k === p.chosen ? " (chosen)" : ""}</b> total <b>${fmt(p.total[k], 3)}</b>` +
      `<table>${rows}<tr><td>max bumpiness</td><td class="v">${fmt(p.bump_max[k], 3)}</td></tr>` +
      `<tr><td>first command</td><td class="v">${cmd}</td></tr></table>`;
  }
  function esc(s) { return String(s).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c])); }
  function updateTrajInfo() {
    const el = $("traj-info");
    if (state.pinned >= 0 && state.plan) { el.innerHTML = "Pinned (Esc to unpin): " + trajTable(state.pinned); el.classList.remove("muted"); }
    else if (state.plan) {
      const p = state.plan, shown = drawnSamples(p);
      const drawn = !planApplies(p) ? `the last plan, greyed: the agent is in ${esc(state.status.mode)}` : shown === null ? `all ${p.K} drawn` : `the chosen and the ${shown.size} cheapest of ${p.K} drawn`;
      el.innerHTML = `Plan: ${esc(p.model)}, K=${p.K}, H=${p.H}, latency ${fmt(p.latency, 3)} s; ${drawn}. Hover a trajectory for its costs; shift-click to pin it.`;
      el.classList.add("muted");
    }
  }

  let touchedAt = -1e9; // a tap's compatibility mouse events show no hover tooltip (it would hide what was tapped)
  canvas.addEventListener("pointerdown", (ev) => {
    if (ev.pointerType !== "touch" && ev.pointerType !== "pen") return;
    touchedAt = performance.now();
    $("tooltip").hidden = true;
  });
  canvas.addEventListener("mousemove", (ev) => {
    if (performance.now() - touchedAt < 1500) return;
    const [u, v] = eventToImage(ev);
    const k = nearestTrajectory(u, v, 6);
    const tip = $("tooltip");
    if (k !== state.hover) { state.hover = k; requestDraw(false); }
    if (k >= 0) {
      tip.innerHTML = trajTable(k);
      tip.hidden = false;
      const wrap = $("camera-wrap").getBoundingClientRect();
      let x = ev.clientX - wrap.left + 14, y = ev.clientY - wrap.top + 14;
      if (x + 190 > wrap.width) x -= 210;
      if (y + 120 > wrap.height) y -= 140;
      tip.style.left = x + "px";
      tip.style.top = y + "px";
    } else tip.hidden = true;
  });
  canvas.addEventListener("mouseleave", () => { $("tooltip").hidden = true; state.hover = -1; requestDraw(false); });
  // A mouse click sets the goal at once. A tap (touch or pen) only proposes
  // one: a marker and "Set goal / Cancel" over the image, so that a finger
  // that meant to scroll or to look never sends the robot anywhere.
  let canvasPointer = "mouse";
  canvas.addEventListener("pointerdown", (ev) => { canvasPointer = ev.pointerType || "mouse"; });
  let goalTimer = 0;
  function proposeGoal(u, v) {
    state.pendingGoal = { u, v };
    $("goal-confirm-text").textContent = `Goal at (${Math.round(u)}, ${Math.round(v)})?`;
    $("goal-confirm").hidden = false;
    clearTimeout(goalTimer);
    goalTimer = setTimeout(cancelGoal, 15000);
    requestDraw(false);
  }
  function cancelGoal() {
    clearTimeout(goalTimer);
    state.pendingGoal = null;
    $("goal-confirm").hidden = true;
    requestDraw(false);
  }
  const r1 = (x) => Math.round(x * 10) / 10;
  function headingText(yaw) { return yaw === null || yaw === undefined ? "" : `, heading ${fmt((yaw * 180) / Math.PI, 0)}°`; }
  // a pixel goal; (u2, v2): where a drag ended, its heading (read on the ground by the server)
  async function sendPixelGoal(u, v, u2, v2) {
    if (!(await ensureControl())) return;
    const body = { u: r1(u), v: r1(v) };
    if (u2 !== undefined) { body.u2 = r1(u2); body.v2 = r1(v2); }
    if ($("click-waypoint").checked) {
      const r = await api("/api/waypoints", body);
      if (r.ok) { state.waypoints = r.body.waypoints; updateWaypoints(); notify("ok", `${r.body.message}: (${fmt(r.body.waypoints.items.at(-1).x)}, ${fmt(r.body.waypoints.items.at(-1).y)})${headingText(r.body.waypoints.items.at(-1).yaw)}`); }
      return;
    }
    const r = await api("/api/goal", body);
    if (r.ok) {
      const g = r.body.goal;
      notify("ok", `goal at (${fmt(g.x)}, ${fmt(g.y)}) odom${headingText(g.yaw)} from pixel (${Math.round(u)}, ${Math.round(v)}), depth ${fmt(r.body.source.depth)} m: ${r.body.message}`);
    }
  }
  // rviz's 2D Goal Pose: press where the goal is, drag towards its heading, let go
  let drag = null, dragged = 0;
  canvas.addEventListener("pointerdown", (ev) => {
    if (REPLAY || ev.pointerType !== "mouse" || ev.button !== 0 || ev.shiftKey || ev.altKey || !$("click-goal").checked) return;
    const [u, v] = eventToImage(ev);
    drag = { u, v, x: ev.clientX, y: ev.clientY, moved: false, id: ev.pointerId };
  });
  canvas.addEventListener("pointermove", (ev) => {
    if (!drag || ev.pointerId !== drag.id) return;
    if (!drag.moved && Math.hypot(ev.clientX - drag.x, ev.clientY - drag.y) < 10) return;
    if (!drag.moved) { try { canvas.setPointerCapture(ev.pointerId); } catch (e) { /* */ } }
    drag.moved = true;
    const [u2, v2] = eventToImage(ev);
    state.pendingGoal = { u: drag.u, v: drag.v, u2, v2 };
    $("tooltip").hidden = true;
    requestDraw(false);
  });
  const dragEnd = (ev) => {
    if (!drag || ev.pointerId !== drag.id) return;
    const d = drag;
    drag = null;
    if (!d.moved) return; // a click: the click handler sets the goal
    dragged = performance.now();
    const [u2, v2] = eventToImage(ev);
    state.pendingGoal = null;
    requestDraw(false);
    if (ev.type === "pointerup") sendPixelGoal(d.u, d.v, u2, v2);
  };
  canvas.addEventListener("pointerup", dragEnd);
  canvas.addEventListener("pointercancel", dragEnd);
  $("goal-confirm-yes").addEventListener("click", () => {
    const g = state.pendingGoal;
    cancelGoal();
    if (g) sendPixelGoal(g.u, g.v);
  });
  $("goal-confirm-no").addEventListener("click", cancelGoal);
  canvas.addEventListener("click", async (ev) => {
    const [u, v] = eventToImage(ev);
    if (ev.shiftKey || ev.altKey) {
      state.pinned = nearestTrajectory(u, v, 6);
      updateTrajInfo();
      requestDraw(false);
      return;
    }
    if (REPLAY) { if (state.onReplayClick) state.onReplayClick(u, v, ev); return; }
    if (!$("click-goal").checked) return;
    if (performance.now() - dragged < 400) return; // the end of a heading drag, sent already
    const type = ev.pointerType || canvasPointer;
    if (type === "touch" || type === "pen") { proposeGoal(u, v); return; }
    cancelGoal();
    sendPixelGoal(u, v);
  });

  $("depth-toggle").addEventListener("change", (ev) => {
    state.depth = ev.target.checked;
    send({ type: "view", depth: state.depth });
  });
  $("show-all").addEventListener("change", (ev) => { state.showAll = ev.target.checked; updateTrajInfo(); requestDraw(false); });
  $("overlay-n").addEventListener("input", (ev) => {
    const n = parseInt(ev.target.value, 10);
    state.showN = isFinite(n) && n >= 0 ? Math.min(n, 100000) : 0;
    updateTrajInfo();
    requestDraw(false);
  });

  // --- status / HUD ----------------------------------------------------------------
  function setPill(id, cls, text) {
    const el = $(id);
    el.className = "pill " + cls;
    el.textContent = text;
  }
  function updateStatus() {
    const s = state.status;
    if (!s || !s.connected) return;
    const mode = $("hud-mode");
    mode.textContent = s.mode === "estop" ? "E-STOPPED" : s.mode;
    mode.className = s.mode === "estop" ? "estop-mode" : "";
    $("estop").classList.toggle("engaged", s.mode === "estop");
    $("hud-rec").hidden = !s.recording;
    $("hud-latency").textContent = s.plan_latency ? `${fmt(s.plan_latency * 1000, 0)} ms` : (state.plan ? `${fmt(state.plan.latency * 1000, 0)} ms (last)` : "—");
    $("hud-bump").textContent = fmt(s.bumpiness, 3);
    const faults = $("hud-faults");
    faults.innerHTML = "";
    for (const f of s.faults) {
      const span = document.createElement("span");
      span.className = "fault";
      span.textContent = f;
      faults.appendChild(span);
    }
    for (const b of document.querySelectorAll("#modes button")) b.classList.toggle("active", b.dataset.mode === s.mode);
    const c = s.collection || {};
    $("c-rec").textContent = s.recording ? "● recording" : "no";
    $("c-episodes").textContent = s.episodes;
    $("c-duration").textContent = s.recording ? `${fmt(c.duration, 1)} s` : "—";
    $("c-frames").textContent = s.recording ? c.frames : "—";
    $("c-disk").textContent = c.disk_bytes === null || c.disk_bytes === undefined ? "n/a (not on this machine)" : bytes(c.disk_bytes) + (c.episode_bytes ? ` (this episode ${bytes(c.episode_bytes)})` : "");
    $("c-episode").textContent = s.episode || c.episode || "—";
    updateControl();
  }
  function bytes(n) {
    if (n < 1024) return `${n} B`;
    if (n < 1024 ** 2) return `${(n / 1024).toFixed(1)} KiB`;
    if (n < 1024 ** 3) return `${(n / 1024 ** 2).toFixed(1)} MiB`;
    return `${(n / 1024 ** 3).toFixed(2)} GiB`;
  }
  // The server's verdict (dashboard/live.py health_of): the agent's liveness, the
  // camera's rate from its stamps, the plan's age while navigating, the faults;
  // the reasons on hover.
  function updateHealth() {
    const h = state.health;
    if (!h) return;
    const cls = { ok: "ok", warn: "warn", bad: "bad" }[h.level];
    if (cls) setPill("agent-health", cls, h.text);
    else if (h.agent_age === null) setPill("agent-health", "bad", "agent: no status yet"); // an older server
    else setPill("agent-health", h.agent_age > 2.5 ? "bad" : "ok", h.agent_age > 2.5 ? `agent: silent ${fmt(h.agent_age, 0)} s` : "agent: live");
    const cam = h.camera_hz === null || h.camera_hz === undefined ? "no camera" : `camera ${fmt(h.camera_hz, 1)} Hz`;
    $("agent-health").title = (h.reasons && h.reasons.length ? h.reasons.join("\n") : "all well") +
      `\n(${cam}; status ${h.agent_age === null ? "never" : fmt(h.agent_age, 1) + " s ago"})`;
  }
  setInterval(() => {
    const hz = frameRate(performance.now());
    $("hud-fps").textContent = `${hz === null ? "—" : hz.toFixed(1)} Hz #${state.seq}${state.depth ? " depth" : ""}`;
    if (state.header) $("hud-speed").textContent = `${fmt(state.header.speed)} m/s`;
  }, 250);

  // --- modes, e-stop ------------------------------------------------------------------
  for (const b of document.querySelectorAll("#modes button")) {
    b.addEventListener("click", async () => {
      if (!(await ensureControl())) return;
      if (b.dataset.mode === "teleop") { notify("ok", "teleop: you hold control"); return; }
      const r = await api("/api/mode", { mode: b.dataset.mode });
      if (r.ok) notify("ok", r.body.message || `mode ${b.dataset.mode}`);
    });
  }
  async function estop() {
    dropDriveInputs(); // a held key or finger must be pressed again to drive after an e-stop
    const r = await api("/api/estop", {}, { quiet: true });
    if (r.ok) notify("ok", `E-STOP: ${r.body.message}`);
    else notify("error", `E-STOP NOT CONFIRMED: ${r.body.detail || r.status}`);
  }
  // at the touch (pointerdown), not when the finger lifts; the click that
  // follows is the same press. A keyboard click (Enter) still e-stops.
  let estopDown = -1e9;
  $("estop").addEventListener("pointerdown", (ev) => {
    if (ev.button > 0) return;
    estopDown = performance.now();
    estop();
  });
  $("estop").addEventListener("click", () => { if (performance.now() - estopDown > 1500) estop(); });
  // A pinch zoom moves and shrinks the visual viewport inside the layout one,
  // which position: fixed keeps to: the floating E-STOP then follows the visual
  // viewport's bottom-right corner at its own size, so that it stays on screen.
  const vv = window.visualViewport;
  function pinEstop() {
    const b = $("estop");
    b.style.transform = "";
    if (!vv || getComputedStyle(b).position !== "fixed") return;
    const s = vv.scale || 1;
    if (Math.abs(s - 1) < 1e-3 && Math.abs(vv.offsetLeft) < 0.5 && Math.abs(vv.offsetTop) < 0.5) return;
    const d = document.documentElement, cs = getComputedStyle(b);
    const r = parseFloat(cs.right) || 0, bt = parseFloat(cs.bottom) || 0;
    const tx = vv.offsetLeft + vv.width - r / s - (d.clientWidth - r);
    const ty = vv.offsetTop + vv.height - bt / s - (d.clientHeight - bt);
    b.style.transformOrigin = "100% 100%";
    b.style.transform = `translate(${tx}px, ${ty}px) scale(${1 / s})`;
  }
  if (vv) { vv.addEventListener("resize", pinEstop); vv.addEventListener("scroll", pinEstop); }
  window.addEventListener("resize", pinEstop);
  $("release-estop").addEventListener("click", async () => {
    if (!(await ensureControl())) return;
    const r = await api("/api/release", {});
    if (r.ok) notify("ok", r.body.message);
  });

  // --- goals -------------------------------------------------------------------------
  function typedGoal() {
    const body = { x: parseFloat($("goal-x").value), y: parseFloat($("goal-y").value), frame: $("goal-frame").value };
    const yaw = $("goal-yaw").value.trim();
    if (yaw !== "") body.yaw = (parseFloat(yaw) * Math.PI) / 180; // degrees on the page, radians on the wire
    return body; // NaN becomes null in JSON: the server says what is wrong
  }
  $("goal-send").addEventListener("click", async () => {
    const body = typedGoal();
    if (!(await ensureControl())) return;
    const r = await api("/api/goal", body);
    if (r.ok) notify("ok", `goal (${fmt(r.body.goal.x)}, ${fmt(r.body.goal.y)}) odom${headingText(r.body.goal.yaw)}: ${r.body.message}`);
  });

  // --- the waypoint queue (dashboard/waypoints.py: the server visits them in order) ----
  function updateWaypoints() {
    const w = state.waypoints, ol = $("wp-list");
    ol.innerHTML = "";
    (w.items || []).forEach((it, i) => {
      const li = document.createElement("li");
      li.textContent = `(${fmt(it.x)}, ${fmt(it.y)})${it.yaw === null ? "" : " " + fmt((it.yaw * 180) / Math.PI, 0) + "°"}${i === 0 && w.active ? " ← driving" : ""}`;
      const x = document.createElement("button");
      x.className = "secondary small"; x.textContent = "×"; x.title = `remove waypoint ${i + 1}`;
      x.addEventListener("click", async () => { if (await ensureControl()) { const r = await api("/api/waypoints/remove", { index: i }); if (r.ok) { state.waypoints = r.body.waypoints; updateWaypoints(); } } });
      li.appendChild(x);
      ol.appendChild(li);
    });
    $("wp-note").textContent = w.note || ((w.items || []).length ? "" : "none: tick “click adds waypoint” or use Add");
    $("wp-go").disabled = !(w.items || []).length || (w.running && w.active);
    $("wp-stop").disabled = !w.running;
    $("wp-clear").disabled = !(w.items || []).length;
  }
  $("wp-add").addEventListener("click", async () => {
    const body = typedGoal();
    if (!(await ensureControl())) return;
    const r = await api("/api/waypoints", body);
    if (r.ok) { state.waypoints = r.body.waypoints; updateWaypoints(); notify("ok", r.body.message); }
  });
  for (const [id, path] of [["wp-go", "/api/waypoints/go"], ["wp-stop", "/api/waypoints/stop"], ["wp-clear", "/api/waypoints/clear"]]) {
    $(id).addEventListener("click", async () => {
      if (!(await ensureControl())) return;
      const r = await api(path, {});
      if (r.ok) { if (r.body.waypoints) { state.waypoints = r.body.waypoints; updateWaypoints(); } notify("ok", `waypoints: ${r.body.message}`); }
    });
  }

  // --- teleop -----------------------------------------------------------------------
  const keys = new Set();
  const pad = { active: false, x: 0, y: 0, pointer: null }; // pointer: the id of the one finger (or mouse) that drives
  let gp = { throttle: 0, steer: 0, id: null, estopWas: false };
  let seq = 0; // starts afresh with each take of control
  let zerosLeft = 0, wasActive = false, takePending = false, lastRefusal = 0;
  const KEYMAP = { w: [1, 0], arrowup: [1, 0], s: [-1, 0], arrowdown: [-1, 0], a: [0, 1], arrowleft: [0, 1], d: [0, -1], arrowright: [0, -1] };

  function iHold() { return CAP !== null && state.control.holder === CLIENT; }
  state.holds = () => iHold();
  function tookControl(r) {
    CAP = r.body.capability;
    seq = 0; // the server's count starts afresh with each take
    state.control.holder = CLIENT;
    send({ type: "hold", capability: CAP }); // control lasts while this page is open
    updateControl();
    notify("ok", r.body.message || "control taken");
  }
  function updateControl() {
    const el = $("control-state");
    const h = state.control.holder;
    if (iHold()) { el.textContent = "you are driving (this browser holds control)"; el.className = "mine"; }
    else if (h) { el.textContent = `watching: control is held by another browser (${h.slice(0, 8)})`; el.className = "other"; }
    else { el.textContent = "nobody holds control: press a drive key or Take control"; el.className = "muted"; }
    $("take").disabled = iHold();
    $("give").disabled = !iHold();
  }
  $("take").addEventListener("click", async () => {
    const r = await api("/api/control/take", {});
    if (r.ok) tookControl(r);
  });
  $("give").addEventListener("click", async () => {
    keys.clear();
    await sendTeleop(0, 0);
    const r = await api("/api/control/release", {});
    if (r.ok) { CAP = null; state.control.holder = null; updateControl(); notify("ok", "control released"); }
  });

  function currentInput() {
    let th = 0, st = 0, src = "";
    for (const k of keys) { const m = KEYMAP[k]; if (m) { th += m[0]; st += m[1]; } }
    if (keys.size) src = "keys";
    else if (pad.active) { th = -pad.y; st = -pad.x; src = "pad"; }
    else if (gp.throttle || gp.steer) { th = gp.throttle; st = gp.steer; src = "gamepad"; }
    th = Math.max(-1, Math.min(1, th));
    st = Math.max(-1, Math.min(1, st));
    return { speed: th * parseFloat($("max-speed").value), steering: st * parseFloat($("max-steer").value), src };
  }

  async function sendTeleop(speed, steering) {
    if (!iHold()) return;
    seq += 1;
    const body = { seq, speed: Math.round(speed * 1000) / 1000, steering: Math.round(steering * 1000) / 1000 };
    state.teleopSent.push(body);
    if (state.teleopSent.length > 200) state.teleopSent.shift();
    const r = await api("/api/teleop", body, { quiet: true });
    if (!r.ok && performance.now() - lastRefusal > 2000) {
      lastRefusal = performance.now();
      notify("error", `teleop: ${r.body.detail || r.status}`);
    }
  }

  // Take control if nobody holds it; true when this page holds it.
  async function ensureControl() {
    if (iHold()) return true;
    if (takePending) return false;
    if (state.control.holder && state.control.holder !== CLIENT) {
      if (performance.now() - lastRefusal > 3000) {
        lastRefusal = performance.now();
        notify("error", "another browser holds control: you are watching");
      }
      return false;
    }
    takePending = true;
    const r = await api("/api/control/take", {});
    takePending = false;
    if (r.ok) tookControl(r);
    return iHold();
  }

  function teleopTick() {
    pollGamepad();
    const cmd = currentInput();
    const active = cmd.speed !== 0 || cmd.steering !== 0;
    $("cmd-out").textContent = `cmd ${fmt(cmd.speed)} m/s, ${fmt(cmd.steering)} rad${cmd.src ? " (" + cmd.src + ")" : ""}`;
    if (active) {
      ensureControl();
      if (iHold()) sendTeleop(cmd.speed, cmd.steering);
      zerosLeft = 3;
    } else if (wasActive || zerosLeft > 0) {
      if (iHold()) sendTeleop(0, 0);
      zerosLeft = Math.max(0, zerosLeft - 1);
    }
    wasActive = active;
    state.lastCommand = cmd;
  }
  setInterval(teleopTick, 100);

  function typing(ev) {
    const t = ev.target;
    return t && (t.tagName === "INPUT" && t.type !== "checkbox" && t.type !== "range" || t.tagName === "SELECT" || t.tagName === "TEXTAREA");
  }
  window.addEventListener("keydown", (ev) => {
    if (REPLAY || typing(ev)) return; // replay.js has its own keys
    const k = ev.key.toLowerCase();
    if (ev.code === "Space" || k === " ") {
      ev.preventDefault();
      if (!ev.repeat) estop();
      return;
    }
    if (k === "escape") { state.pinned = -1; updateTrajInfo(); requestDraw(false); return; }
    if (KEYMAP[k]) {
      ev.preventDefault();
      if (!keys.has(k)) { keys.add(k); teleopTick(); }
    }
  });
  window.addEventListener("keyup", (ev) => {
    const k = ev.key.toLowerCase();
    if (keys.delete(k)) {
      ev.preventDefault();
      const cmd = currentInput();
      if (cmd.speed === 0 && cmd.steering === 0) { sendTeleop(0, 0); zerosLeft = 3; wasActive = false; }
      else teleopTick();
    }
  });
  window.addEventListener("blur", () => { if (keys.size) { keys.clear(); sendTeleop(0, 0); zerosLeft = 3; } });

  // on-screen joystick
  const padCanvas = $("pad");
  const pctx = padCanvas.getContext("2d");
  function drawPad() {
    const W = padCanvas.width, R = W / 2;
    pctx.clearRect(0, 0, W, W);
    pctx.strokeStyle = "#3a4350";
    pctx.lineWidth = 1;
    pctx.beginPath(); pctx.moveTo(R, 8); pctx.lineTo(R, W - 8); pctx.moveTo(8, R); pctx.lineTo(W - 8, R); pctx.stroke();
    pctx.fillStyle = "#8b95a3";
    pctx.font = "11px system-ui";
    pctx.fillText("fwd", R - 9, 18); pctx.fillText("rev", R - 9, W - 10);
    const x = R + pad.x * (R - 22), y = R + pad.y * (R - 22);
    pctx.fillStyle = pad.active ? "#4aa3ff" : "#2b5f9e";
    pctx.beginPath(); pctx.arc(x, y, 20, 0, 2 * Math.PI); pctx.fill();
  }
  function padMove(ev) {
    const r = padCanvas.getBoundingClientRect();
    let x = ((ev.clientX - r.left) / r.width) * 2 - 1, y = ((ev.clientY - r.top) / r.height) * 2 - 1;
    const n = Math.hypot(x, y);
    if (n > 1) { x /= n; y /= n; }
    pad.x = Math.abs(x) < 0.08 ? 0 : x;
    pad.y = Math.abs(y) < 0.08 ? 0 : y;
    drawPad();
  }
  // Pointer events, so a finger, a pen and the mouse drive alike. Only the
  // first pointer down on the stick drives it: a second finger (on the stick or
  // anywhere else: a scroll, the E-STOP) changes nothing, and only the driving
  // finger's lift (or cancel, or lost capture) stops, at once, like a key's release.
  padCanvas.addEventListener("pointerdown", (ev) => {
    if (pad.active || ev.button > 0) return;
    ev.preventDefault();
    pad.active = true;
    pad.pointer = ev.pointerId;
    try { padCanvas.setPointerCapture(ev.pointerId); } catch (e) { /* released already */ }
    padMove(ev);
    teleopTick();
  });
  padCanvas.addEventListener("pointermove", (ev) => { if (pad.active && ev.pointerId === pad.pointer) padMove(ev); });
  function padRelease() {
    if (!pad.active) return false;
    pad.active = false;
    pad.pointer = null;
    pad.x = pad.y = 0;
    drawPad();
    return true;
  }
  const padUp = (ev) => {
    if (!pad.active || ev.pointerId !== pad.pointer) return;
    padRelease();
    sendTeleop(0, 0);
    zerosLeft = 3;
    wasActive = false;
  };
  for (const type of ["pointerup", "pointercancel", "lostpointercapture"]) padCanvas.addEventListener(type, padUp);
  padCanvas.addEventListener("contextmenu", (ev) => ev.preventDefault()); // a long press is driving, not a menu
  drawPad();

  // every drive input at rest at once (e-stop; the page hidden, e.g. the phone locked)
  function dropDriveInputs() {
    const had = keys.size > 0 || pad.active;
    keys.clear();
    padRelease();
    return had;
  }
  document.addEventListener("visibilitychange", () => {
    if (document.hidden && dropDriveInputs()) { sendTeleop(0, 0); zerosLeft = 3; wasActive = false; }
  });

  // gamepad (polled; browsers expose it after a button press)
  function pollGamepad() {
    const pads = navigator.getGamepads ? navigator.getGamepads() : [];
    let g = null;
    for (const p of pads) if (p && p.connected) { g = p; break; }
    if (!g) {
      if (gp.id) { gp = { throttle: 0, steer: 0, id: null, estopWas: false }; $("gamepad").textContent = "gamepad disconnected"; }
      return;
    }
    const dz = (v) => (Math.abs(v) < 0.12 ? 0 : v);
    const steerAxis = g.axes.length >= 4 ? g.axes[2] : g.axes[0];
    gp.throttle = -dz(g.axes[1] || 0);
    gp.steer = -dz(steerAxis || 0);
    const estopNow = !!(g.buttons[1] && g.buttons[1].pressed);
    if (estopNow && !gp.estopWas) estop();
    gp.estopWas = estopNow;
    if (gp.id !== g.id) { gp.id = g.id; }
    $("gamepad").textContent = `gamepad: ${g.id.slice(0, 40)} (left stick: speed, ${g.axes.length >= 4 ? "right" : "left"} stick: steering, B: e-stop)`;
  }

  for (const [id, out, d] of [["max-speed", "max-speed-v", 1], ["max-steer", "max-steer-v", 2]]) {
    $(id).addEventListener("input", () => { $(out).textContent = parseFloat($(id).value).toFixed(d); });
  }

  // --- collection ------------------------------------------------------------------
  $("collect-start").addEventListener("click", async () => {
    if (!(await ensureControl())) return;
    const r = await api("/api/collection", { start: true });
    if (r.ok) notify("ok", `collection: ${r.body.message}`);
  });
  $("collect-stop").addEventListener("click", async () => {
    if (!(await ensureControl())) return;
    const r = await api("/api/collection", { start: false });
    if (r.ok) notify("ok", `collection stopped: ${r.body.message}`);
  });
  $("rec-start").addEventListener("click", async () => {
    if (!(await ensureControl())) return;
    const r = await api("/api/recording", { start: true, label: $("collect-label").value });
    if (r.ok) notify("ok", r.body.message);
  });
  $("rec-stop").addEventListener("click", async () => {
    if (!(await ensureControl())) return;
    const r = await api("/api/recording", { start: false });
    if (r.ok) notify("ok", r.body.message);
  });
  $("reset").addEventListener("click", async () => {
    const raw = $("reset-seed").value.trim();
    const body = raw === "" ? {} : { world_seed: Number(raw) };
    if (!(await ensureControl())) return;
    const r = await api("/api/reset", body);
    if (r.ok) notify("ok", r.body.message);
  });

  // --- plots --------------------------------------------------------------------------
  const PLOT_WINDOW = 30;
  const PLOT_COLORS = { zacc: "#4aa3ff", bumpiness: "#e3b341", speed: "#39c27a", cost: "#ff00aa", latency: "#c792ea" };
  function addSeries(data, reset) {
    for (const [name, pts] of Object.entries(data || {})) {
      if (!state.series[name]) continue;
      if (reset) state.series[name] = [];
      const s = state.series[name];
      for (const p of pts) s.push(p);
      const last = s.length ? s[s.length - 1][0] : 0;
      let cut = 0;
      while (cut < s.length && s[cut][0] < last - 120) cut++;
      if (cut) s.splice(0, cut);
    }
    requestPlots();
  }
  let plotsPending = false;
  function requestPlots() {
    if (plotsPending) return;
    plotsPending = true;
    setTimeout(() => { plotsPending = false; drawPlots(); }, 200);
  }
  // A canvas drawn at its CSS size, so that text and lines are not stretched.
  function fitCanvas(cv) {
    const w = Math.round(cv.clientWidth), h = Math.round(cv.clientHeight);
    if (w > 0 && h > 0 && (cv.width !== w || cv.height !== h)) { cv.width = w; cv.height = h; }
  }

  function drawPlots() {
    let tMax = -Infinity;
    for (const s of Object.values(state.series)) if (s.length) tMax = Math.max(tMax, s[s.length - 1][0]);
    if (!isFinite(tMax)) return;
    for (const [name, s] of Object.entries(state.series)) {
      const cv = $("plot-" + name);
      if (!cv) continue;
      fitCanvas(cv);
      const c = cv.getContext("2d");
      const W = cv.width, H = cv.height, L = 36, B = 12;
      c.clearRect(0, 0, W, H);
      const pts = s.filter((p) => p[0] >= tMax - PLOT_WINDOW);
      $("v-" + name).textContent = s.length ? fmt(s[s.length - 1][1], 3) : "";
      c.strokeStyle = "#2e353f";
      c.lineWidth = 1;
      c.beginPath(); c.moveTo(L, 2); c.lineTo(L, H - B); c.lineTo(W - 2, H - B); c.stroke();
      c.fillStyle = "#8b95a3";
      c.font = "10px system-ui";
      c.fillText(`-${PLOT_WINDOW}s`, L, H - 1);
      c.fillText("now", W - 22, H - 1);
      if (!pts.length) continue;
      let lo = Infinity, hi = -Infinity;
      for (const p of pts) { lo = Math.min(lo, p[1]); hi = Math.max(hi, p[1]); }
      const nonNegative = name !== "zacc" && lo >= 0;
      if (nonNegative) lo = 0;
      if (hi - lo < 1e-6) { hi += 0.5; if (!nonNegative) lo -= 0.5; }
      const pad = (hi - lo) * 0.08;
      hi += pad;
      if (!nonNegative) lo -= pad;
      c.fillText(fmt(hi, 2), 2, 10);
      c.fillText(fmt(lo, 2), 2, H - B);
      const X = (t) => L + ((t - (tMax - PLOT_WINDOW)) / PLOT_WINDOW) * (W - L - 2);
      const Y = (v) => 2 + (1 - (v - lo) / (hi - lo)) * (H - B - 4);
      c.strokeStyle = PLOT_COLORS[name];
      c.lineWidth = 1.5;
      c.beginPath();
      pts.forEach((p, i) => (i ? c.lineTo(X(p[0]), Y(p[1])) : c.moveTo(X(p[0]), Y(p[1]))));
      c.stroke();
    }
  }

  // --- 3D scene ---------------------------------------------------------------------
  const sceneWanted = new URLSearchParams(location.search).get("scene") !== "0"; // ?scene=0: no 3D view (bench)
  function setScene(port) {
    state.viserPort = port;
    if (!sceneWanted) port = null;
    const wrap = $("scene-wrap");
    const old = wrap.querySelector("iframe");
    if (!port) { if (old) old.remove(); $("scene-off").hidden = false; return; }
    const src = "/scene/"; // through the dashboard's own entrance (token, Origin), never viser's port
    if (old && old.dataset.src === src) return;
    if (old) old.remove();
    const f = document.createElement("iframe");
    f.src = src;
    f.dataset.src = src;
    f.title = "3D scene (viser)";
    wrap.appendChild(f);
    $("scene-off").hidden = true;
  }

  // test and bench hooks
  state.imageToCanvas = (u, v) => [u * SCALE, v * SCALE];
  state.canvasPixel = (x, y) => Array.from(ctx.getImageData(Math.round(x), Math.round(y), 1, 1).data);

  // the handlers replay.js drives
  window.__cropnav = { onJson, onFrame, onPlan, notify, api, requestDraw, fmt, esc, viridis, setPill, addSeries, drawPlots, setScene, fitCanvas };

  updateControl();
  updateWaypoints();
  drawColorbar();
  if (!REPLAY) connect();
  setInterval(() => send({ type: "ping", t: Date.now() }), 2000);
})();
