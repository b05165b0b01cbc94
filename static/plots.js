// cropnav dashboard: the "over time" plots. The series the server sends (z
// acceleration, bumpiness, speed, plan cost, plan latency), kept for 120 s and
// drawn over the last 30 s, at most five times a second. Loaded after app.js.
"use strict";

(() => {
  const C = window.__cropnav;
  const { state, fmt } = C; // app.js's
  const $ = (id) => document.getElementById(id);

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

  Object.assign(C, { addSeries, drawPlots, fitCanvas });
})();
