// particlejax's scene drawing, shared by the HTML player (plot.animate) and the
// live widget (pj.view). Plain functions, no imports: the Python side inlines
// this text into a page or a widget module.
//
// geometry (from Python): d, fixed (n,), size (n,) dot radii in pixels, rods and
// springs [[i...], [j...]], pins [[x, y(, z)]...], circles [[cx, cy, r]...],
// floors [h...], wires [[[x, y]...]...] (polylines), center (d,), half (a world
// length: the half-width of the square shown), view [azimuth, elevation] (deg).

const PJ_COLORS = {
  rod: "#333333",
  spring: "#d9822b",
  wire: "#8a8a8a",
  particle: "#2b6cb0",
  fixed: "#000000",
  pin: "#666666",
  floor: "#e2e2e2",
  pointer: "#e53e3e",
};

// The orthographic projection of pj.plot.to_screen: (x, y, z) -> (across, up),
// azimuth about y, elevation tilting the view down onto the x-z plane.
function pjCamera(view) {
  const az = (view[0] * Math.PI) / 180;
  const el = (view[1] * Math.PI) / 180;
  return {
    right: [Math.cos(az), 0, Math.sin(az)],
    up: [-Math.sin(az) * Math.sin(el), Math.cos(el), Math.cos(az) * Math.sin(el)],
  };
}

function pjProject(q, d, cam) {
  // q: flat (n * d) -> flat (n * 2) screen-plane coordinates
  const n = q.length / d;
  const out = new Float64Array(2 * n);
  if (d === 2) {
    for (let k = 0; k < 2 * n; k++) out[k] = q[k];
    return out;
  }
  const r = cam.right, u = cam.up;
  for (let i = 0; i < n; i++) {
    const x = q[3 * i], y = q[3 * i + 1], z = q[3 * i + 2];
    out[2 * i] = r[0] * x + r[1] * y + r[2] * z;
    out[2 * i + 1] = u[0] * x + u[1] * y + u[2] * z;
  }
  return out;
}

// Screen-plane coordinates -> canvas pixels: the projected center in the
// middle, `half` world units to each edge.
function pjPixels(geom, cam, width, height) {
  const c = pjProject(Float64Array.from(geom.center), geom.d, cam);
  const scale = Math.min(width, height) / (2 * geom.half);
  return {
    scale,
    x: (a) => width / 2 + (a - c[0]) * scale,
    y: (b) => height / 2 - (b - c[1]) * scale,
    a: (px) => c[0] + (px - width / 2) / scale,
    b: (py) => c[1] - (py - height / 2) / scale,
  };
}

function pjLines(ctx, p, px, pairs, color, width) {
  if (!pairs || pairs[0].length === 0) return;
  ctx.strokeStyle = color;
  ctx.lineWidth = width;
  ctx.lineCap = "round";
  ctx.beginPath();
  const I = pairs[0], J = pairs[1];
  for (let k = 0; k < I.length; k++) {
    ctx.moveTo(px.x(p[2 * I[k]]), px.y(p[2 * I[k] + 1]));
    ctx.lineTo(px.x(p[2 * J[k]]), px.y(p[2 * J[k] + 1]));
  }
  ctx.stroke();
}

// Springs as zigzags (pj.plot.draw's): straight lead-ins, six teeth.
function pjZigzags(ctx, p, px, pairs) {
  if (!pairs || pairs[0].length === 0) return;
  ctx.strokeStyle = PJ_COLORS.spring;
  ctx.lineWidth = 1.0;
  ctx.beginPath();
  const turns = 6, s = [0];
  for (let k = 0; k <= 2 * turns; k++) s.push(0.15 + (0.7 * k) / (2 * turns));
  s.push(1);
  for (let k = 0; k < pairs[0].length; k++) {
    const ax = px.x(p[2 * pairs[0][k]]), ay = px.y(p[2 * pairs[0][k] + 1]);
    const bx = px.x(p[2 * pairs[1][k]]), by = px.y(p[2 * pairs[1][k] + 1]);
    const dx = bx - ax, dy = by - ay;
    s.forEach((f, m) => {
      const side = m >= 2 && m < s.length - 2 ? (m % 2 ? -1 : 1) * 0.06 : 0;
      const x = ax + f * dx - side * dy, y = ay + f * dy + side * dx;
      if (m) ctx.lineTo(x, y); else ctx.moveTo(x, y);
    });
  }
  ctx.stroke();
}

// Draw positions q (flat n * d) on ctx; returns the projected points (flat
// n * 2) and the pixel map, for picking.
function pjDraw(ctx, geom, q, cam, extra) {
  const W = ctx.canvas.width, H = ctx.canvas.height;
  const px = pjPixels(geom, cam, W, H);
  ctx.fillStyle = "#ffffff";
  ctx.fillRect(0, 0, W, H);
  if (geom.d === 2) {
    for (const h of geom.floors) {
      ctx.fillStyle = PJ_COLORS.floor;
      ctx.fillRect(0, px.y(h), W, H - px.y(h));
    }
    ctx.strokeStyle = PJ_COLORS.wire;
    ctx.lineWidth = 1.2;
    for (const [cx, cy, r] of geom.circles) {
      ctx.beginPath();
      ctx.arc(px.x(cx), px.y(cy), r * px.scale, 0, 2 * Math.PI);
      ctx.stroke();
    }
    for (const line of geom.wires) {
      ctx.beginPath();
      line.forEach(([a, b], k) =>
        k ? ctx.lineTo(px.x(a), px.y(b)) : ctx.moveTo(px.x(a), px.y(b)),
      );
      ctx.stroke();
    }
  }
  if (geom.pins.length) {
    const pins = pjProject(Float64Array.from(geom.pins.flat()), geom.d, cam);
    ctx.fillStyle = PJ_COLORS.pin;
    for (let k = 0; k < pins.length / 2; k++) {
      const x = px.x(pins[2 * k]), y = px.y(pins[2 * k + 1]);
      ctx.beginPath();
      ctx.moveTo(x, y - 7);
      ctx.lineTo(x - 6, y + 5);
      ctx.lineTo(x + 6, y + 5);
      ctx.fill();
    }
  }
  const p = pjProject(q, geom.d, cam);
  if (extra && extra.history && extra.history.length > 1) {
    // trails: each movable particle's path over the earlier frames given
    const h = extra.history.map((x) => pjProject(x, geom.d, cam));
    ctx.strokeStyle = "rgba(43, 108, 176, 0.35)";
    ctx.lineWidth = 1;
    ctx.beginPath();
    for (let i = 0; i < p.length / 2; i++) {
      if (geom.fixed[i]) continue;
      h.forEach((s, k) =>
        k ? ctx.lineTo(px.x(s[2 * i]), px.y(s[2 * i + 1])) : ctx.moveTo(px.x(s[2 * i]), px.y(s[2 * i + 1])),
      );
    }
    ctx.stroke();
  }
  if (geom.zigzag) pjZigzags(ctx, p, px, geom.springs);
  else pjLines(ctx, p, px, geom.springs, PJ_COLORS.spring, 1.0);
  pjLines(ctx, p, px, geom.rods, PJ_COLORS.rod, geom.rods[0].length > 30 ? 1.5 : 2.6);
  const n = p.length / 2;
  for (let i = 0; i < n; i++) {
    const x = px.x(p[2 * i]), y = px.y(p[2 * i + 1]);
    if (geom.fixed[i]) {
      ctx.fillStyle = PJ_COLORS.fixed;
      ctx.fillRect(x - 4, y - 4, 8, 8);
    } else {
      ctx.fillStyle = PJ_COLORS.particle;
      ctx.beginPath();
      ctx.arc(x, y, geom.size[i], 0, 2 * Math.PI);
      ctx.fill();
    }
  }
  if (extra && extra.pointer) {
    // the drag: a dashed line from the grabbed particle to the pointer
    const [i, a, b] = extra.pointer;
    ctx.strokeStyle = PJ_COLORS.pointer;
    ctx.lineWidth = 1.5;
    ctx.setLineDash([4, 3]);
    ctx.beginPath();
    ctx.moveTo(px.x(p[2 * i]), px.y(p[2 * i + 1]));
    ctx.lineTo(px.x(a), px.y(b));
    ctx.stroke();
    ctx.setLineDash([]);
    ctx.fillStyle = PJ_COLORS.pointer;
    ctx.beginPath();
    ctx.arc(px.x(a), px.y(b), 3, 0, 2 * Math.PI);
    ctx.fill();
  }
  return { p, px };
}

// The nearest movable particle within `reach` pixels of (x, y), or -1.
function pjPick(geom, drawn, x, y, reach) {
  let best = -1, bestD = reach * reach;
  const p = drawn.p, px = drawn.px;
  for (let i = 0; i < p.length / 2; i++) {
    if (geom.fixed[i]) continue;
    const dx = px.x(p[2 * i]) - x, dy = px.y(p[2 * i + 1]) - y;
    const dd = dx * dx + dy * dy;
    if (dd <= bestD) { best = i; bestD = dd; }
  }
  return best;
}

// Base64 of little-endian float32 -> Float32Array.
function pjFloats(b64) {
  const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
  return new Float32Array(bytes.buffer);
}
