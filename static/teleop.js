// cropnav dashboard: driving from this browser. Taking and releasing control,
// the teleop commands (10 Hz while a drive input is on, then zeros), and the
// inputs: the keyboard (also space: e-stop, Esc: unpin), the on-screen joystick
// and a gamepad. Loaded after app.js and overlay.js.
"use strict";

(() => {
  const C = window.__cropnav;
  const { state, CLIENT, REPLAY, notify, api, send, fmt, iHold, setCapability, estop } = C; // app.js's
  const { updateTrajInfo, requestDraw } = C; // overlay.js's
  const $ = (id) => document.getElementById(id);

  // --- teleop -----------------------------------------------------------------------
  const keys = new Set();
  const pad = { active: false, x: 0, y: 0, pointer: null }; // pointer: the id of the one finger (or mouse) that drives
  let gp = { throttle: 0, steer: 0, id: null, estopWas: false };
  let seq = 0; // starts afresh with each take of control
  let zerosLeft = 0, wasActive = false, takePending = false, lastRefusal = 0;
  const KEYMAP = { w: [1, 0], arrowup: [1, 0], s: [-1, 0], arrowdown: [-1, 0], a: [0, 1], arrowleft: [0, 1], d: [0, -1], arrowright: [0, -1] };

  function tookControl(r) {
    setCapability(r.body.capability);
    seq = 0; // the server's count starts afresh with each take
    state.control.holder = CLIENT;
    send({ type: "hold", capability: r.body.capability }); // control lasts while this page is open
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
    if (r.ok) { setCapability(null); state.control.holder = null; updateControl(); notify("ok", "control released"); }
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

  Object.assign(C, { ensureControl, updateControl, dropDriveInputs });
})();
