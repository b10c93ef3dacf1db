// The static sliders page of `semantify export --web`: the bundle's sliders, its bodies computed by
// its ONNX graph (mapper + the model's coefficients -> vertices) in onnxruntime-web's WebAssembly
// build, drawn with WebGL. Everything it needs is in this folder: data.js (the page's facts),
// model.js (the graph), runtime.js (the WebAssembly binary); index.html runs the runtime's own
// script inline. Nothing is fetched and no text is inserted as HTML (only textContent).
"use strict";

(function () {
  const PAGE = window.SEMANTIFY_PAGE;
  const state = {values: {}, body: {}, notice: null, vertices: null, shown: null, timings: [], busy: false,
                 pending: null, error: null, lowest: 0};
  const api = {state, ready: null};
  window.semantify = api;

  // -- data ------------------------------------------------------------------------------
  function bytes(b64) {
    const bin = atob(b64);
    const out = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
    return out;
  }
  async function gunzip(b64) {
    const stream = new Blob([bytes(b64)]).stream().pipeThrough(new DecompressionStream("gzip"));
    return new Uint8Array(await new Response(stream).arrayBuffer());
  }
  const doubles = (b64) => new Float64Array(bytes(b64).buffer);
  const floats = (b64) => new Float32Array(bytes(b64).buffer);
  const names = PAGE.descriptors.map((d) => d.name);
  const K = names.length;
  const low = PAGE.descriptors.map((d) => d.low), high = PAGE.descriptors.map((d) => d.high);
  const reach = PAGE.reach ? {points: doubles(PAGE.reach.points), rows: PAGE.reach.rows,
                              tolerance: PAGE.reach.tolerance, minPoints: PAGE.reach.min_points} : null;
  const pool = PAGE.pool ? doubles(PAGE.pool.points) : null;

  function format(k, value) {
    const d = PAGE.descriptors[k];
    return value.toFixed(d.decimals) + (d.unit ? " " + d.unit : "");
  }

  // -- reach: what Bundle.reachable / nearest_reachable / unreachable compute --------------
  function reachable(vec) {
    if (!reach) return names.map((_, k) => [low[k], high[k]]);
    const R = reach.rows, P = reach.points, out = [];
    const far = new Float64Array(R);
    for (let k = 0; k < K; k++) {
      for (let r = 0; r < R; r++) {
        let m = 0;
        for (let j = 0; j < K; j++) {
          if (j === k) continue;
          const g = Math.abs(P[r * K + j] - vec[j]) / Math.max(high[j] - low[j], 1e-12);
          if (g > m) m = g;
        }
        far[r] = m;
      }
      let near = [];
      for (let r = 0; r < R; r++) if (far[r] <= reach.tolerance) near.push(r);
      if (near.length < reach.minPoints) {
        // the minPoints nearest, ties to the lower index (numpy's argsort(kind="stable")[:n]),
        // kept in a short sorted list rather than sorting every point on each move
        near = [];
        for (let r = 0; r < R; r++) {
          if (near.length === reach.minPoints && far[r] >= far[near[near.length - 1]]) continue;
          let at = near.length;
          while (at > 0 && far[near[at - 1]] > far[r]) at--;
          near.splice(at, 0, r);
          if (near.length > reach.minPoints) near.pop();
        }
      }
      let lo = Infinity, hi = -Infinity, sum = 0;
      for (const r of near) { const v = P[r * K + k]; lo = Math.min(lo, v); hi = Math.max(hi, v); sum += v; }
      lo = Math.max(lo, low[k]); hi = Math.min(hi, high[k]);
      if (hi >= lo) out.push([lo, hi]);
      else { const m = Math.min(Math.max(sum / near.length, low[k]), high[k]); out.push([m, m]); }
    }
    return out;
  }
  function nearestReachable(vec, first) {
    const full = vec.slice(), spans = reachable(full);
    const order = (first >= 0 ? [first] : []).concat(names.map((_, k) => k).filter((k) => k !== first));
    for (const k of order) {
      const [lo, hi] = spans[k];
      if (!(lo - 1e-9 <= full[k] && full[k] <= hi + 1e-9)) {
        full[k] = Math.min(Math.max(full[k], lo), hi);
        return {body: full, notice: noticeFor(k, vec, spans[k]), spans};
      }
    }
    return {body: full, notice: null, spans};
  }
  function noticeFor(k, vec, span) {
    const others = names.map((n, j) => (j === k ? null : n + " " + format(j, vec[j]))).filter((x) => x);
    const nearest = Math.min(Math.max(vec[k], span[0]), span[1]);
    return names[k] + " " + format(k, vec[k]) + " is not possible" + (others.length ? " at " + others.join(", ") : "") +
      ": nearest " + format(k, nearest) + "; the body shows the nearest";
  }

  // -- the page's elements (text only through textContent) -------------------------------
  const el = (tag, cls, text) => {
    const e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text !== undefined) e.textContent = text;
    return e;
  };
  const panel = document.getElementById("panel");
  panel.appendChild(el("h1", null, PAGE.title));
  panel.appendChild(el("p", "intro", PAGE.intro));
  const sliders = [];
  PAGE.descriptors.forEach((d, k) => {
    const row = el("div", "slider");
    const head = el("div", "head");
    head.appendChild(el("span", "label", d.label));
    const shown = el("span", "value", "");
    head.appendChild(shown);
    const input = el("input");
    input.type = "range";
    input.min = String(d.low); input.max = String(d.high);
    input.step = String(d.step); input.value = String(d.default);
    input.setAttribute("aria-label", d.label);
    input.dataset.index = String(k);
    const ends = el("div", "ends");
    ends.appendChild(el("span", null, d.low_text));
    const reachText = el("span", "reach", "");
    ends.appendChild(reachText);
    ends.appendChild(el("span", null, d.high_text));
    row.appendChild(head); row.appendChild(input); row.appendChild(ends);
    panel.appendChild(row);
    input.addEventListener("input", () => move({[d.name]: parseFloat(input.value)}, k));
    sliders.push({input, shown, reachText});
  });
  const buttons = el("div", "buttons");
  const reset = el("button", null, "reset"), random = el("button", null, "random");
  buttons.appendChild(reset); buttons.appendChild(random);
  panel.appendChild(buttons);
  const notice = el("p", "notice", "");
  panel.appendChild(notice);
  const status = el("p", "status", "loading the model…");
  panel.appendChild(status);
  const facts = el("p", "facts", PAGE.facts);
  panel.appendChild(facts);
  reset.addEventListener("click", () => move(Object.fromEntries(PAGE.descriptors.map((d) => [d.name, d.default])), -1));
  let seed = 1;
  const rand = () => { seed = (seed * 1664525 + 1013904223) >>> 0; return seed / 4294967296; };
  random.addEventListener("click", () => {
    const v = {};
    if (pool) {
      const r = Math.floor(rand() * PAGE.pool.rows);
      names.forEach((n, k) => { v[n] = Math.min(Math.max(pool[r * K + k], low[k]), high[k]); });
    } else {
      names.forEach((n, k) => { v[n] = low[k] + rand() * (high[k] - low[k]); });
    }
    move(v, -1);
  });

  // -- WebGL ------------------------------------------------------------------------------
  const canvas = document.getElementById("view");
  const gl = canvas.getContext("webgl", {antialias: true, preserveDrawingBuffer: true});
  const faces = new Uint32Array(bytes(PAGE.faces).buffer);
  const V = PAGE.vertex_count;
  // model coordinates -> standing: its up to +Y, its front to +Z (right = up x front)
  const up = PAGE.up, front = PAGE.front;
  const right = [up[1] * front[2] - up[2] * front[1], up[2] * front[0] - up[0] * front[2], up[0] * front[1] - up[1] * front[0]];
  const shownPos = new Float32Array(V * 3), normals = new Float32Array(V * 3);
  let program, posBuf, nrmBuf, idxBuf, gridBuf, gridCount = 0, camera = {yaw: 0.5, pitch: 0.25, dist: 3, target: [0, 1, 0]};
  function shader(type, src) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src); gl.compileShader(s);
    return s;
  }
  function setupGL() {
    if (!gl) return;
    gl.getExtension("OES_element_index_uint");
    program = gl.createProgram();
    gl.attachShader(program, shader(gl.VERTEX_SHADER,
      "attribute vec3 p; attribute vec3 n; uniform mat4 m; varying vec3 vn;" +
      "void main(){ vn = n; gl_Position = m * vec4(p, 1.0); }"));
    gl.attachShader(program, shader(gl.FRAGMENT_SHADER,
      "precision mediump float; varying vec3 vn; uniform vec3 c; uniform float lit;" +
      "void main(){ vec3 l = normalize(vec3(0.4, 0.8, 0.6)); float d = max(dot(normalize(vn), l), 0.0);" +
      " gl_FragColor = vec4(c * mix(1.0, 0.35 + 0.65 * d, lit), 1.0); }"));
    gl.linkProgram(program);
    posBuf = gl.createBuffer(); nrmBuf = gl.createBuffer(); idxBuf = gl.createBuffer(); gridBuf = gl.createBuffer();
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, idxBuf);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, faces, gl.STATIC_DRAW);
    const lines = [];
    for (let i = -10; i <= 10; i++) { const x = i * 0.25; lines.push(x, 0, -2.5, x, 0, 2.5, -2.5, 0, x, 2.5, 0, x); }
    gridCount = lines.length / 3;
    gl.bindBuffer(gl.ARRAY_BUFFER, gridBuf);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(lines), gl.STATIC_DRAW);
    let drag = null;
    canvas.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; });
    window.addEventListener("pointerup", () => { drag = null; });
    window.addEventListener("pointermove", (e) => {
      if (!drag) return;
      camera.yaw -= (e.clientX - drag[0]) * 0.01;
      camera.pitch = Math.max(-1.4, Math.min(1.4, camera.pitch + (e.clientY - drag[1]) * 0.01));
      drag = [e.clientX, e.clientY]; draw();
    });
    canvas.addEventListener("wheel", (e) => { e.preventDefault(); camera.dist *= Math.exp(e.deltaY * 0.001); draw(); },
                            {passive: false});
    window.addEventListener("resize", draw);
  }
  function stand(raw) {
    // rotate to +Y up, then put the lowest point on the ground plane (y = 0)
    let lowest = Infinity, top = -Infinity;
    for (let i = 0; i < V; i++) {
      const x = raw[3 * i], y = raw[3 * i + 1], z = raw[3 * i + 2];
      const sx = right[0] * x + right[1] * y + right[2] * z;
      const sy = up[0] * x + up[1] * y + up[2] * z;
      const sz = front[0] * x + front[1] * y + front[2] * z;
      shownPos[3 * i] = sx; shownPos[3 * i + 1] = sy; shownPos[3 * i + 2] = sz;
      if (sy < lowest) lowest = sy;
      if (sy > top) top = sy;
    }
    for (let i = 0; i < V; i++) shownPos[3 * i + 1] -= lowest;
    state.lowest = 0;
    return top - lowest;
  }
  function computeNormals() {
    normals.fill(0);
    const p = shownPos;
    for (let f = 0; f < faces.length; f += 3) {
      const a = 3 * faces[f], b = 3 * faces[f + 1], c = 3 * faces[f + 2];
      const ux = p[b] - p[a], uy = p[b + 1] - p[a + 1], uz = p[b + 2] - p[a + 2];
      const vx = p[c] - p[a], vy = p[c + 1] - p[a + 1], vz = p[c + 2] - p[a + 2];
      const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      normals[a] += nx; normals[a + 1] += ny; normals[a + 2] += nz;  // no array per face: no garbage per move
      normals[b] += nx; normals[b + 1] += ny; normals[b + 2] += nz;
      normals[c] += nx; normals[c + 1] += ny; normals[c + 2] += nz;
    }
  }
  function matrix(aspect) {
    const {yaw, pitch, dist, target} = camera;
    const eye = [target[0] + dist * Math.cos(pitch) * Math.sin(yaw), target[1] + dist * Math.sin(pitch),
                 target[2] + dist * Math.cos(pitch) * Math.cos(yaw)];
    const f = [target[0] - eye[0], target[1] - eye[1], target[2] - eye[2]];
    const fl = Math.hypot(...f); f[0] /= fl; f[1] /= fl; f[2] /= fl;
    let s = [f[1] * 0 - f[2] * 1, f[2] * 0 - f[0] * 0, f[0] * 1 - f[1] * 0];
    const sl = Math.hypot(...s); s = s.map((x) => x / sl);
    const u = [s[1] * f[2] - s[2] * f[1], s[2] * f[0] - s[0] * f[2], s[0] * f[1] - s[1] * f[0]];
    const view = [s[0], u[0], -f[0], 0, s[1], u[1], -f[1], 0, s[2], u[2], -f[2], 0,
      -(s[0] * eye[0] + s[1] * eye[1] + s[2] * eye[2]), -(u[0] * eye[0] + u[1] * eye[1] + u[2] * eye[2]),
      f[0] * eye[0] + f[1] * eye[1] + f[2] * eye[2], 1];
    const near = 0.01, far = 100, t = 1 / Math.tan(0.4);
    const proj = [t / aspect, 0, 0, 0, 0, t, 0, 0, 0, 0, (far + near) / (near - far), -1, 0, 0, 2 * far * near / (near - far), 0];
    const out = new Float32Array(16);
    for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
      let sum = 0;
      for (let k = 0; k < 4; k++) sum += proj[k * 4 + r] * view[c * 4 + k];
      out[c * 4 + r] = sum;
    }
    return out;
  }
  function draw() {
    if (!gl || !state.shown) return;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    gl.viewport(0, 0, w, h);
    gl.clearColor(0.96, 0.96, 0.97, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    gl.useProgram(program);
    const m = matrix(w / Math.max(h, 1));
    gl.uniformMatrix4fv(gl.getUniformLocation(program, "m"), false, m);
    const p = gl.getAttribLocation(program, "p"), n = gl.getAttribLocation(program, "n");
    gl.bindBuffer(gl.ARRAY_BUFFER, gridBuf);
    gl.vertexAttribPointer(p, 3, gl.FLOAT, false, 0, 0); gl.enableVertexAttribArray(p);
    gl.disableVertexAttribArray(n); gl.vertexAttrib3f(n, 0, 1, 0);
    gl.uniform3f(gl.getUniformLocation(program, "c"), 0.75, 0.75, 0.78);
    gl.uniform1f(gl.getUniformLocation(program, "lit"), 0);
    gl.drawArrays(gl.LINES, 0, gridCount);
    gl.bindBuffer(gl.ARRAY_BUFFER, posBuf);
    gl.vertexAttribPointer(p, 3, gl.FLOAT, false, 0, 0);
    gl.bindBuffer(gl.ARRAY_BUFFER, nrmBuf);
    gl.vertexAttribPointer(n, 3, gl.FLOAT, false, 0, 0); gl.enableVertexAttribArray(n);
    gl.uniform3f(gl.getUniformLocation(program, "c"), 0.80, 0.62, 0.52);
    gl.uniform1f(gl.getUniformLocation(program, "lit"), 1);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, idxBuf);
    gl.drawElements(gl.TRIANGLES, faces.length, gl.UNSIGNED_INT, 0);
  }
  function show(raw, first) {
    const height = stand(raw);
    computeNormals();
    state.shown = shownPos;
    if (gl) {
      for (const [buffer, data] of [[posBuf, shownPos], [nrmBuf, normals]]) {
        gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
        if (first) gl.bufferData(gl.ARRAY_BUFFER, data, gl.DYNAMIC_DRAW);
        else gl.bufferSubData(gl.ARRAY_BUFFER, 0, data);  // the same size every move: no new buffer
      }
      if (first) { camera.target = [0, height / 2, 0]; camera.dist = Math.max(height, 0.2) * 1.9; }
      draw();
      gl.finish();
    }
  }

  // -- values -> body ---------------------------------------------------------------------
  let session = null, ort = null;
  const linear = PAGE.linear ? {base: floats(PAGE.linear.base), offsets: floats(PAGE.linear.offsets),
                                keys: PAGE.linear.keys} : null;
  function showValues(spans) {
    PAGE.descriptors.forEach((d, k) => {
      const s = sliders[k];
      s.input.value = String(state.values[d.name]);
      s.shown.textContent = format(k, state.values[d.name]);
      const [lo, hi] = spans[k];
      const whole = Math.abs(lo - d.low) < 1e-9 && Math.abs(hi - d.high) < 1e-9;
      s.reachText.textContent = whole ? "" : "reach " + format(k, lo) + " … " + format(k, hi);
    });
    notice.textContent = state.notice || "";
  }
  async function compute(first) {
    const vec = names.map((n) => state.values[n]);
    const found = nearestReachable(vec, first);
    state.notice = found.notice;
    state.body = Object.fromEntries(names.map((n, k) => [n, found.body[k]]));
    if (linear) {
      // the approximate page: base + sum of weight * target (what a glTF viewer shows for the keys)
      const out = state.vertices && state.vertices.length === linear.base.length ? state.vertices
        : new Float32Array(linear.base.length);
      out.set(linear.base);
      linear.keys.forEach((key, t) => {
        let w = (found.body[key.index] - key.default) / (key.end - key.default);
        if (key.clamp) w = Math.max(0, w);
        if (w === 0) return;
        const off = linear.offsets.subarray(t * out.length, (t + 1) * out.length);
        for (let i = 0; i < out.length; i++) out[i] += w * off[i];
      });
      state.vertices = out;
    } else {
      const input = new ort.Tensor("float32", Float32Array.from(found.body), [1, K]);
      const out = await session.run({[PAGE.graph.input]: input});
      state.vertices = out[PAGE.graph.output].data;
    }
    showValues(found.spans);
  }
  async function move(values, first) {
    const started = performance.now();
    Object.assign(state.values, values);
    for (let k = 0; k < K; k++) state.values[names[k]] = Math.min(Math.max(state.values[names[k]], low[k]), high[k]);
    if (!session && !linear) return;
    if (state.busy) { state.pending = first; return; }  // coalesce: the latest values win
    state.busy = true;
    try {
      await compute(first);
      show(state.vertices, false);
      state.timings.push(performance.now() - started);
      while (state.pending !== null) {
        const again = state.pending;
        state.pending = null;
        await compute(again);
        show(state.vertices, false);
      }
      status.textContent = "";
    } catch (e) {
      state.error = String(e && e.message || e);
      status.textContent = "could not compute the body: " + state.error;
    } finally {
      state.busy = false;
    }
  }

  // -- for tests and benchmarks: set values and read the body back ------------------------
  api.setValues = async (values) => {
    while (state.busy) await new Promise((r) => setTimeout(r, 1));
    await move(values, -1);
    return {values: {...state.values}, body: {...state.body}, notice: state.notice};
  };
  api.vertices = () => Array.from(state.vertices || []);
  api.lowest = () => { let m = Infinity; for (let i = 1; i < shownPos.length; i += 3) m = Math.min(m, shownPos[i]); return m; };
  api.texts = () => ({
    title: panel.querySelector("h1").textContent, intro: panel.querySelector(".intro").textContent,
    values: sliders.map((s) => s.shown.textContent),
    ends: Array.from(panel.querySelectorAll(".ends")).map((e) => [e.firstChild.textContent, e.lastChild.textContent]),
    reach: sliders.map((s) => s.reachText.textContent),
    notice: notice.textContent, facts: facts.textContent, status: status.textContent,
  });

  api.ready = (async () => {
    try {
      setupGL();
      if (!linear) {
        for (let i = 0; i < 2000 && !window.ort; i++) await new Promise((r) => setTimeout(r, 5));
        ort = window.ort;
        if (!ort) throw new Error("the WebAssembly runtime did not load");
        ort.env.wasm.numThreads = 1;  // threads need cross-origin isolation, which file:// pages lack
        ort.env.wasm.proxy = false;
        ort.env.wasm.wasmBinary = await gunzip(window.SEMANTIFY_RUNTIME);
        session = await ort.InferenceSession.create(await gunzip(window.SEMANTIFY_GRAPH),
                                                    {graphOptimizationLevel: "basic", executionProviders: ["wasm"]});
      }
      PAGE.descriptors.forEach((d) => { state.values[d.name] = d.default; });
      await compute(-1);
      show(state.vertices, true);
      status.textContent = "";
      return true;
    } catch (e) {
      state.error = String(e && e.message || e);
      status.textContent = "could not load the model: " + state.error;
      return false;
    }
  })();
})();
