// cropnav dashboard page. No build step, no libraries: one WebSocket (/ws) for
// everything live, REST (/api/...) for every request. See docs/DASHBOARD.md.
// This file is the core: identity, state, notices, REST, the WebSocket and its
// messages, status/HUD, modes and e-stop, goals, waypoints, collection, the 3D
// scene and startup. overlay.js, plots.js and teleop.js, loaded after it in that
// order, add the camera overlay, the plots and teleop to the namespace below.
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
  window.__dash = state;
  // The page's namespace (window.__cropnav): this file puts its part on it (at
  // the end), then overlay.js, plots.js and teleop.js theirs, in that order.
  // Each file takes what the files before it export at load time, and what a
  // later file exports as C.name(...) at the time of the call; replay.js and
  // inspector.js, loaded last, read it. The capability never goes on it.
  const C = (window.__cropnav = {});

  // --- control: whether this page holds it -----------------------------------------
  function iHold() { return CAP !== null && state.control.holder === CLIENT; }
  state.holds = () => iHold();
  // teleop.js takes and releases control; the capability itself stays in this closure
  function setCapability(cap) { CAP = cap; }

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

  // --- formatting ----------------------------------------------------------------------
  function fmt(v, d = 2) {
    if (v === null || v === undefined || !isFinite(v)) return "—";
    const a = Math.abs(v);
    if (a !== 0 && (a < 10 ** -d || a >= 1e5)) return v.toExponential(1);
    return v.toFixed(d);
  }
  function esc(s) { return String(s).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c])); }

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
    if (r.status === 409 && CAP && /take control first|held by another browser/.test(j.detail || "")) { CAP = null; C.updateControl(); }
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
      C.requestDraw(true);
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
        C.resizeCanvas();
        break;
      case "status": {
        const was = state.plan ? C.planApplies(state.plan) : null;
        state.status = m;
        updateStatus();
        if (state.plan && C.planApplies(state.plan) !== was) { C.updateTrajInfo(); C.requestDraw(false); }
        break;
      }
      case "control":
        state.control = m;
        if (m.holder !== CLIENT) CAP = null;
        C.updateControl();
        break;
      case "scene_goal":
        // a shift-click in the 3D scene: filled in here; only the holder can send it
        $("goal-x").value = m.x; $("goal-y").value = m.y; $("goal-frame").value = "odom";
        notify("info", `3D scene: goal (${fmt(m.x)}, ${fmt(m.y)}) odom filled in: ${iHold() ? "press Send goal to set it" : "take control to set it"}`);
        break;
      case "series":
        C.addSeries(m.data, m.reset);
        break;
      case "health":
        state.health = m;
        updateHealth();
        if (m.holder !== state.control.holder) { state.control.holder = m.holder; if (m.holder !== CLIENT) CAP = null; C.updateControl(); }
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
        C.requestDraw(false);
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
    C.drawColorbar();
    C.updateTrajInfo();
    C.requestDraw(false);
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
    C.updateControl();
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
  setInterval(() => {
    const hz = frameRate(performance.now());
    $("hud-fps").textContent = `${hz === null ? "—" : hz.toFixed(1)} Hz #${state.seq}${state.depth ? " depth" : ""}`;
    if (state.header) $("hud-speed").textContent = `${fmt(state.header.speed)} m/s`;
  }, 250);

  // --- modes, e-stop ------------------------------------------------------------------
  for (const b of document.querySelectorAll("#modes button")) {
    b.addEventListener("click", async () => {
      if (!(await C.ensureControl())) return;
      if (b.dataset.mode === "teleop") { notify("ok", "teleop: you hold control"); return; }
      const r = await api("/api/mode", { mode: b.dataset.mode });
      if (r.ok) notify("ok", r.body.message || `mode ${b.dataset.mode}`);
    });
  }
  async function estop() {
    C.dropDriveInputs(); // a held key or finger must be pressed again to drive after an e-stop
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
    if (!(await C.ensureControl())) return;
    const r = await api("/api/release", {});
    if (r.ok) notify("ok", r.body.message);
  });

  // --- goals -------------------------------------------------------------------------
  function headingText(yaw) { return yaw === null || yaw === undefined ? "" : `, heading ${fmt((yaw * 180) / Math.PI, 0)}°`; }
  function typedGoal() {
    const body = { x: parseFloat($("goal-x").value), y: parseFloat($("goal-y").value), frame: $("goal-frame").value };
    const yaw = $("goal-yaw").value.trim();
    if (yaw !== "") body.yaw = (parseFloat(yaw) * Math.PI) / 180; // degrees on the page, radians on the wire
    return body; // NaN becomes null in JSON: the server says what is wrong
  }
  $("goal-send").addEventListener("click", async () => {
    const body = typedGoal();
    if (!(await C.ensureControl())) return;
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
      x.addEventListener("click", async () => { if (await C.ensureControl()) { const r = await api("/api/waypoints/remove", { index: i }); if (r.ok) { state.waypoints = r.body.waypoints; updateWaypoints(); } } });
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
    if (!(await C.ensureControl())) return;
    const r = await api("/api/waypoints", body);
    if (r.ok) { state.waypoints = r.body.waypoints; updateWaypoints(); notify("ok", r.body.message); }
  });
  for (const [id, path] of [["wp-go", "/api/waypoints/go"], ["wp-stop", "/api/waypoints/stop"], ["wp-clear", "/api/waypoints/clear"]]) {
    $(id).addEventListener("click", async () => {
      if (!(await C.ensureControl())) return;
      const r = await api(path, {});
      if (r.ok) { if (r.body.waypoints) { state.waypoints = r.body.waypoints; updateWaypoints(); } notify("ok", `waypoints: ${r.body.message}`); }
    });
  }

  // --- collection ------------------------------------------------------------------
  $("collect-start").addEventListener("click", async () => {
    if (!(await C.ensureControl())) return;
    const r = await api("/api/collection", { start: true });
    if (r.ok) notify("ok", `collection: ${r.body.message}`);
  });
  $("collect-stop").addEventListener("click", async () => {
    if (!(await C.ensureControl())) return;
    const r = await api("/api/collection", { start: false });
    if (r.ok) notify("ok", `collection stopped: ${r.body.message}`);
  });
  $("rec-start").addEventListener("click", async () => {
    if (!(await C.ensureControl())) return;
    const r = await api("/api/recording", { start: true, label: $("collect-label").value });
    if (r.ok) notify("ok", r.body.message);
  });
  $("rec-stop").addEventListener("click", async () => {
    if (!(await C.ensureControl())) return;
    const r = await api("/api/recording", { start: false });
    if (r.ok) notify("ok", r.body.message);
  });
  $("reset").addEventListener("click", async () => {
    const raw = $("reset-seed").value.trim();
    const body = raw === "" ? {} : { world_seed: Number(raw) };
    if (!(await C.ensureControl())) return;
    const r = await api("/api/reset", body);
    if (r.ok) notify("ok", r.body.message);
  });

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

  // the handlers replay.js drives (overlay.js, plots.js and teleop.js add theirs)
  Object.assign(C, {
    onJson, onFrame, onPlan, notify, api, fmt, esc, setPill, setScene,
    // for overlay.js, plots.js and teleop.js
    state, CLIENT, REPLAY, send, iHold, setCapability, headingText, updateWaypoints, estop,
  });

  // startup, once every script of the page has run (the parser may run tasks,
  // a WebSocket message among them, between two scripts): the first message
  // then finds overlay.js's, plots.js's and teleop.js's handlers in place
  document.addEventListener("DOMContentLoaded", () => {
    C.updateControl();
    updateWaypoints();
    C.drawColorbar();
    if (!REPLAY) connect();
    setInterval(() => send({ type: "ping", t: Date.now() }), 2000);
  });
})();
