// The live view of pj.view (an anywidget module: render.js, this, and an export
// of pjView as render). The kernel sends frames (positions as float32 bytes and
// the readouts); this draws them, acknowledges each, and sends back the mouse,
// the buttons and the sliders.

function pjView({ model, el }) {
  const geom = model.get("geometry");
  const d = geom.d;
  const view = geom.view.slice();
  let q = pjFloats(model.get("q0"));
  let drawn = null, held = null, orbit = null, pending = null, frameRate = 0, received = 0;
  const arrivals = [];
  const add = (tag, attrs, parent) => {
    const e = document.createElement(tag);
    Object.assign(e, attrs || {});
    (parent || root).appendChild(e);
    return e;
  };
  const root = add("div", { className: "pj-view" }, el);
  root.style.cssText = "font-family:sans-serif;font-size:13px;width:" + model.get("width") + "px";
  const canvas = add("canvas", { width: model.get("width"), height: model.get("width"), className: "pj-scene" });
  canvas.style.cssText = "border:1px solid #ddd;display:block;touch-action:none;cursor:grab";
  const bar = add("div");
  bar.style.cssText = "display:flex;align-items:center;gap:6px;margin:4px 0";
  const play = add("button", { className: "pj-play" }, bar);
  const reset = add("button", { className: "pj-reset", textContent: "reset" }, bar);
  const readout = add("span", { className: "pj-readout" }, bar);
  readout.style.cssText = "font-variant-numeric:tabular-nums;white-space:pre";
  const status = add("div", { className: "pj-status" });
  status.style.color = "#c53030";
  const sliders = add("div", { className: "pj-sliders" });
  for (const s of model.get("sliders")) {
    const row = add("label", {}, sliders);
    row.style.cssText = "display:flex;align-items:center;gap:6px";
    add("span", { textContent: s.label }, row).style.minWidth = "70px";
    const input = add("input", {
      type: "range", min: s.lo, max: s.hi, step: (s.hi - s.lo) / 200, value: s.value,
      className: "pj-param", name: s.name,
    }, row);
    input.style.flex = "1";
    const shown = add("span", { textContent: (+s.value).toPrecision(3) }, row);
    shown.style.minWidth = "50px";
    input.addEventListener("input", () => {
      shown.textContent = (+input.value).toPrecision(3);
      model.send({ type: "param", name: s.name, value: +input.value });
    });
  }
  const showRunning = () => { play.textContent = model.get("running") ? "pause" : "play"; };
  const showStatus = () => { status.textContent = model.get("status"); };
  model.on("change:running", showRunning);
  model.on("change:status", showStatus);
  showRunning();
  showStatus();
  play.addEventListener("click", () => model.send({ type: model.get("running") ? "pause" : "play" }));
  reset.addEventListener("click", () => model.send({ type: "reset" }));

  const cam = () => pjCamera(view);
  function draw() {
    const ctx = canvas.getContext("2d");
    let extra = null;
    if (held) extra = { pointer: [held.i, held.a, held.b] };
    drawn = pjDraw(ctx, geom, q, cam(), extra);
  }
  model.on("msg:custom", (msg, buffers) => {
    if (msg.type !== "frame") return;
    // a DataView (anywidget, ipywidgets 8), a typed array or an ArrayBuffer
    const b = buffers[0];
    q = new Float32Array(
      b instanceof ArrayBuffer ? b.slice(0) : b.buffer.slice(b.byteOffset, b.byteOffset + b.byteLength),
    );
    received += 1;
    const now = performance.now();
    arrivals.push(now);
    while (arrivals.length && arrivals[0] < now - 1000) arrivals.shift();
    frameRate = arrivals.length;
    readout.textContent =
      "t = " + msg.t.toFixed(2) + " s   max|C| " + msg.C.toExponential(1) +
      "   E " + msg.E.toPrecision(4) + "   " + frameRate + " fps";
    draw();
    model.send({ type: "ack", frame: msg.frame });
  });

  // The pointer, in the scene's coordinates: in 3D, in the plane through the
  // held particle facing the camera.
  function pointer(e) {
    const r = canvas.getBoundingClientRect();
    // inside the border: the canvas' own pixels
    const x = ((e.clientX - r.left - canvas.clientLeft) * canvas.width) / canvas.clientWidth;
    const y = ((e.clientY - r.top - canvas.clientTop) * canvas.height) / canvas.clientHeight;
    return [x, y];
  }
  function world(x, y) {
    const a = drawn.px.a(x), b = drawn.px.b(y);
    if (d === 2) return { a, b, point: [a, b] };
    const c = cam(), P = held.origin, pa = held.oa, pb = held.ob;
    const point = [0, 1, 2].map((k) => P[k] + (a - pa) * c.right[k] + (b - pb) * c.up[k]);
    return { a, b, point };
  }
  canvas.addEventListener("pointerdown", (e) => {
    if (!drawn) return;
    const [x, y] = pointer(e);
    const i = pjPick(geom, drawn, x, y, Math.max(10, 2 + Math.max(...geom.size)));
    canvas.setPointerCapture(e.pointerId);
    if (i < 0) {
      if (d === 3) orbit = [x, y, view[0], view[1]];
      return;
    }
    held = { i, origin: Array.from(q.subarray(d * i, d * i + d)), oa: drawn.p[2 * i], ob: drawn.p[2 * i + 1] };
    const w = world(x, y);
    Object.assign(held, { a: w.a, b: w.b });
    canvas.style.cursor = "grabbing";
    model.send({ type: "grab", i, point: w.point });
    draw();
  });
  canvas.addEventListener("pointermove", (e) => {
    const [x, y] = pointer(e);
    if (orbit) {
      view[0] = orbit[2] - (x - orbit[0]) * 0.5;
      view[1] = Math.max(-89, Math.min(89, orbit[3] + (y - orbit[1]) * 0.5));
      draw();
      return;
    }
    if (!held) return;
    const w = world(x, y);
    Object.assign(held, { a: w.a, b: w.b });
    // at most one move a frame of the browser
    if (pending === null) {
      pending = requestAnimationFrame(() => {
        pending = null;
        if (held) model.send({ type: "move", point: world(...held.last).point });
      });
    }
    held.last = [x, y];
  });
  const up = () => {
    orbit = null;
    if (!held) return;
    held = null;
    canvas.style.cursor = "grab";
    model.send({ type: "release" });
    draw();
  };
  canvas.addEventListener("pointerup", up);
  canvas.addEventListener("pointercancel", up);
  draw();
  model.send({ type: "hello" });
  el.pj = { get view() { return view.slice(); }, get frameRate() { return frameRate; }, get received() { return received; }, geometry: geom, get q() { return q; },
    // where particle i is drawn, in the page's CSS pixels (drawn.p at last draw)
    at(i) {
      const r = canvas.getBoundingClientRect(), k = canvas.clientWidth / canvas.width;
      return [r.left + canvas.clientLeft + k * drawn.px.x(drawn.p[2 * i]),
              r.top + canvas.clientTop + k * drawn.px.y(drawn.p[2 * i + 1])];
    },
  };
  return () => up();
}
