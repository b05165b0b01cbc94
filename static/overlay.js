// cropnav dashboard: the camera canvas and what is drawn over it (the plan's
// trajectories, the goal, the waypoints, a goal being picked), the colour bar,
// the hover tooltip and pinning, and goals set on the image (a click, a tap to
// confirm, a press and drag for the heading). Loaded after app.js.
"use strict";

(() => {
  const C = window.__cropnav;
  const { state, REPLAY, notify, api, send, fmt, esc, headingText, updateWaypoints } = C; // app.js's
  const $ = (id) => document.getElementById(id);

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

  const paints = []; // {seq, stamp, kind, t}: wall-clock ms of each paint, for tests and the bench
  window.__paints = paints;

  // --- camera + overlay ----------------------------------------------------------------
  const canvas = $("camera");
  const ctx = canvas.getContext("2d");
  let drawPending = false, pendingIsFrame = false;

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
  // a pixel goal; (u2, v2): where a drag ended, its heading (read on the ground by the server)
  async function sendPixelGoal(u, v, u2, v2) {
    if (!(await C.ensureControl())) return;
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

  // test and bench hooks
  state.imageToCanvas = (u, v) => [u * SCALE, v * SCALE];
  state.canvasPixel = (x, y) => Array.from(ctx.getImageData(Math.round(x), Math.round(y), 1, 1).data);

  Object.assign(C, { requestDraw, viridis, resizeCanvas, planApplies, updateTrajInfo, drawColorbar });
})();
