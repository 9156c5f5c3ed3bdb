// The self-contained HTML player of pj.plot.animate: play / pause, scrub, speed,
// orbit (3D: drag the scene), and the energy and violation curves with a cursor
// at the shown frame. Needs render.js before it.

function pjPlayer(root, data) {
  const geom = data.geometry;
  const n = geom.fixed.length, d = geom.d;
  const frames = data.t.length;
  const q = pjFloats(data.q);
  const view = geom.view.slice();
  const add = (tag, attrs, parent) => {
    const e = document.createElement(tag);
    Object.assign(e, attrs || {});
    (parent || root).appendChild(e);
    return e;
  };
  root.style.fontFamily = "sans-serif";
  root.style.fontSize = "13px";
  root.style.width = data.width + "px";
  const canvas = add("canvas", { width: data.width, height: data.width, className: "pj-scene" });
  canvas.style.border = "1px solid #ddd";
  canvas.style.display = "block";
  const bar = add("div", {});
  bar.style.cssText = "display:flex;align-items:center;gap:6px;margin:4px 0";
  const play = add("button", { className: "pj-play", textContent: "pause" }, bar);
  const scrub = add("input", { className: "pj-scrub", type: "range", min: 0, max: frames - 1, step: 1, value: 0 }, bar);
  scrub.style.flex = "1";
  const speed = add("select", { className: "pj-speed" }, bar);
  for (const s of [0.25, 0.5, 1, 2, 4]) {
    add("option", { value: String(s), textContent: s + "x", selected: s === 1 }, speed);
  }
  const clock = add("span", { className: "pj-time" }, bar);
  clock.style.cssText = "min-width:80px;font-variant-numeric:tabular-nums";
  const curves = add("canvas", { width: data.width, height: 150, className: "pj-curves" });
  curves.style.display = "block";
  const ctx = canvas.getContext("2d");
  const cctx = curves.getContext("2d");

  // Curves, drawn once on a background canvas: E - E0 (top) and max |C| on a log
  // scale (bottom), against the saved rows' times; the cursor goes over a copy.
  const ct = data.curves.t;
  const t0 = ct[0], t1 = ct[ct.length - 1] > t0 ? ct[ct.length - 1] : t0 + 1;
  const left = 44, right = 8;
  const cx = (t) => left + ((t - t0) / (t1 - t0)) * (curves.width - left - right);
  function band(c, values, top, height, label, color, log) {
    const ys = values.map((v) => (v === null ? NaN : log ? (v > 0 ? Math.log10(v) : NaN) : v));
    const ok = ys.filter((v) => Number.isFinite(v));
    let lo = ok.length ? Math.min(...ok) : 0, hi = ok.length ? Math.max(...ok) : 1;
    if (hi - lo < 1e-12 * Math.max(1, Math.abs(hi))) { lo -= 0.5; hi += 0.5; }
    const y = (v) => top + height - 4 - ((v - lo) / (hi - lo)) * (height - 8);
    c.strokeStyle = "#dddddd";
    c.strokeRect(left, top + 1, curves.width - left - right, height - 2);
    c.strokeStyle = color;
    c.lineWidth = 1.2;
    c.beginPath();
    let pen = false;
    ys.forEach((v, k) => {
      if (!Number.isFinite(v)) { pen = false; return; }
      if (pen) c.lineTo(cx(ct[k]), y(v)); else c.moveTo(cx(ct[k]), y(v));
      pen = true;
    });
    c.stroke();
    c.fillStyle = "#555555";
    c.font = "10px sans-serif";
    c.fillText(label, left + 4, top + 12);
    const fmt = (v) =>
      log ? "1e" + v.toFixed(1) : v !== 0 && Math.abs(v) < 0.01 ? v.toExponential(1) : v.toPrecision(2);
    c.fillText(fmt(hi), 2, top + 10);
    c.fillText(fmt(lo), 2, top + height - 4);
  }
  const background = document.createElement("canvas");
  background.width = curves.width;
  background.height = curves.height;
  {
    const b = background.getContext("2d");
    b.fillStyle = "#ffffff";
    b.fillRect(0, 0, curves.width, curves.height);
    const e0 = data.curves.energy[0];
    const has = data.curves.violation !== null;
    const h = has ? curves.height / 2 : curves.height;
    band(b, data.curves.energy.map((e) => (e === null ? null : e - e0)), 0, h, "E - E0", PJ_COLORS.particle, false);
    if (has) band(b, data.curves.violation, h, h, "max |C|", PJ_COLORS.spring, true);
  }

  let frame = 0, playing = true, clockT = data.t[0], last = null;
  function show(k) {
    frame = Math.max(0, Math.min(frames - 1, k));
    const cam = pjCamera(view);
    const size = n * d, history = [];
    for (let k = Math.max(0, frame - data.trail); data.trail && k <= frame; k++) {
      history.push(q.subarray(k * size, (k + 1) * size));
    }
    pjDraw(ctx, geom, q.subarray(frame * size, (frame + 1) * size), cam, { history });
    scrub.value = String(frame);
    clock.textContent = "t = " + data.t[frame].toFixed(2) + " s";
    cctx.drawImage(background, 0, 0);
    cctx.strokeStyle = PJ_COLORS.pointer;
    cctx.lineWidth = 2;
    cctx.beginPath();
    cctx.moveTo(cx(data.t[frame]), 0);
    cctx.lineTo(cx(data.t[frame]), curves.height);
    cctx.stroke();
  }
  // The frame shown at simulated time s: the last frame at or before it.
  function at(s) {
    let lo = 0, hi = frames - 1;
    while (lo < hi) {
      const mid = (lo + hi + 1) >> 1;
      if (data.t[mid] <= s) lo = mid; else hi = mid - 1;
    }
    return lo;
  }
  function tick(now) {
    if (playing) {
      if (last !== null) {
        clockT += ((now - last) / 1000) * data.speed * parseFloat(speed.value);
        if (clockT > data.t[frames - 1]) clockT = data.t[0]; // loop
        const k = at(clockT);
        if (k !== frame) show(k);
      }
      last = now;
    }
    requestAnimationFrame(tick);
  }
  function setPlaying(on) {
    playing = on;
    last = null;
    play.textContent = on ? "pause" : "play";
  }
  play.addEventListener("click", () => setPlaying(!playing));
  scrub.addEventListener("input", () => {
    setPlaying(false);
    clockT = data.t[parseInt(scrub.value, 10)];
    show(parseInt(scrub.value, 10));
  });
  if (d === 3) {
    // orbit: drag the scene to turn it
    let grab = null;
    canvas.addEventListener("pointerdown", (e) => { grab = [e.clientX, e.clientY, view[0], view[1]]; });
    window.addEventListener("pointerup", () => { grab = null; });
    window.addEventListener("pointermove", (e) => {
      if (!grab) return;
      view[0] = grab[2] - (e.clientX - grab[0]) * 0.5;
      view[1] = Math.max(-89, Math.min(89, grab[3] + (e.clientY - grab[1]) * 0.5));
      show(frame);
    });
  }
  show(0);
  requestAnimationFrame(tick);
  // for scripts and tests: the state of this player
  root.pj = { get frame() { return frame; }, get playing() { return playing; }, get view() { return view.slice(); }, geometry: geom, show, setPlaying };
  return root.pj;
}
