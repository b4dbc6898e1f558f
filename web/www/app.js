// nina browser demo: a NinA flow policy on the LASA handwriting task (2-D), driven through the nina-web
// wasm package (docs/web-api.md). No framework, no bundler; the only network traffic is to this server.
//
// URL parameters: ?model=PATH (default models/lasa-mlp.safetensors), ?backend=auto|webgpu|cpu (default
// auto), ?shape=NAME or index, ?k=1..16.
// Test hooks: window.ninaReady and window.ninaTest (see the end of this file and web/README.md).

const params = new URLSearchParams(location.search);
const DEFAULT_MODEL = 'models/lasa-mlp.safetensors';
const MODEL_URL = params.get('model') || DEFAULT_MODEL;
const INITIAL_BACKEND = params.get('backend') || 'auto';
const NEAR = 0.02;            // "near the origin": stop re-planning inside this radius (state units)
const FAR = 3;                // stop a sample that has wandered this far out (state units)
const MAX_CHUNKS = 30;
const LATENCY_WINDOW = 50;
const STEPS_PER_SECOND = 150; // animation speed of the rollouts
const COLORS = ['#1f77b4', '#ff7f0e', '#2ca02c', '#d62728', '#9467bd', '#8c564b', '#e377c2', '#17becf',
  '#bcbd22', '#393b79', '#e6550d', '#31a354', '#ad494a', '#6b6ecf', '#843c39', '#637939'];

const $ = (id) => document.getElementById(id);
const canvas = $('canvas');
const ctx2d = canvas.getContext('2d');

const S = {
  nina: null,            // the imported package
  demos: null,           // lasa_demos.json
  policy: null,
  info: null,            // policy.backendInfo()
  cfg: null, enc: null, card: null,
  T: 0, D: 0, a2s: 0.0625, a2sSource: '',
  modelUrl: MODEL_URL,
  loadSummary: null,     // { backend, loadMs, fetchMs, wallMs }
  loading: null,         // promise of the latest (re)load
  webgpu: null,          // promise of { ok, reason, adapter }
  task: 0, k: 8, temperature: 1, seed: 0, maxChunks: MAX_CHUNKS,
  start: [0.6, 0.6],
  rollout: null,
  busy: 0,
  latencies: [],
  bytes: new Map(),      // url -> Uint8Array (so a backend switch does not re-fetch)
};

// ---------------------------------------------------------------------------------------------------
// Policy calls are serialised: one call at a time per page, and a backend switch never frees a policy
// while a call on it is in flight.
let queue = Promise.resolve();
function serial(fn) {
  const p = queue.then(fn, fn);
  queue = p.catch(() => {});
  return p;
}

// `seed` is a u64 on the Rust side; depending on the binding it is a Number or a BigInt in JS.
let seedAsBigInt = false;
async function callSample(policy, obs, task, n, temperature, seed) {
  const s = seed >>> 0;
  if (!seedAsBigInt) {
    try {
      return await policy.sample(obs, task, n, temperature, s);
    } catch (e) {
      if (!(e instanceof TypeError && /bigint/i.test(String(e.message)))) throw e;
      seedAsBigInt = true;
    }
  }
  return await policy.sample(obs, task, n, temperature, BigInt(s));
}

// wasm-bindgen/serde may hand JSON objects over as Map; the page (and the test hooks) want plain objects.
function plain(x) {
  if (x instanceof Map) return Object.fromEntries([...x].map(([k, v]) => [k, plain(v)]));
  if (Array.isArray(x)) return x.map(plain);
  if (x && typeof x === 'object' && !ArrayBuffer.isView(x)) return Object.fromEntries(Object.entries(x).map(([k, v]) => [k, plain(v)]));
  return x;
}
const infoOf = (policy) => plain(policy.backendInfo());

function errText(e) {
  return e && e.message ? e.message : String(e);
}

function showError(msg) {
  const el = $('error');
  el.hidden = !msg;
  el.textContent = msg || '';
}

// ---------------------------------------------------------------------------------------------------
// Loading

function setLoad(text, frac, cls) {
  $('load-text').textContent = text;
  const p = $('load-progress');
  if (frac == null) p.removeAttribute('value');
  else p.value = frac;
  const box = $('load-status');
  box.classList.toggle('done', cls === 'done');
  box.classList.toggle('failed', cls === 'failed');
}

const mb = (n) => (n / 1048576).toFixed(n < 1048576 ? 2 : 1);

async function fetchBytes(url) {
  if (S.bytes.has(url)) return { bytes: S.bytes.get(url), fetchMs: 0 };
  const t0 = performance.now();
  setLoad(`fetching ${url}…`, 0);
  const resp = await fetch(url);
  if (!resp.ok) throw new Error(`could not fetch the model ${url}: HTTP ${resp.status} ${resp.statusText}`);
  const total = Number(resp.headers.get('content-length')) || 0;
  let bytes;
  if (!resp.body) {
    bytes = new Uint8Array(await resp.arrayBuffer());
  } else {
    const reader = resp.body.getReader();
    const parts = [];
    let got = 0;
    for (;;) {
      const { done, value } = await reader.read();
      if (done) break;
      parts.push(value);
      got += value.length;
      setLoad(`fetching model ${mb(got)}${total ? ' / ' + mb(total) : ''} MB`, total ? got / total : null);
    }
    bytes = new Uint8Array(got);
    let off = 0;
    for (const p of parts) { bytes.set(p, off); off += p.length; }
  }
  S.bytes.set(url, bytes);
  return { bytes, fetchMs: performance.now() - t0 };
}

async function loadPolicy(url, backend) {
  const { bytes, fetchMs } = await fetchBytes(url);
  setLoad(backend === 'cpu' ? 'preparing the CPU path…' : 'compiling kernels…', null);
  const t0 = performance.now();
  const policy = await S.nina.NinaPolicy.load(bytes, backend);
  return { policy, fetchMs, wallMs: performance.now() - t0 };
}

function checkModel(policy) {
  const cfg = plain(policy.config());
  const enc = plain(policy.encoder());
  if (cfg.action_dim !== 2) {
    throw new Error(`this model has action_dim ${cfg.action_dim}; the LASA demo needs a 2-D action (velocity)`);
  }
  if (!enc || enc.state_dim !== 2) {
    throw new Error('this model has no 2-D state encoder (nina.encoder with state_dim 2); ' +
      'the LASA demo feeds it the pen position');
  }
  return { cfg, enc, card: plain(policy.modelCard()) };
}

function actionToState(card) {
  const d = card && card.data && typeof card.data === 'object' ? card.data : null;
  if (d && Number(d.action_to_state) > 0) return [Number(d.action_to_state), 'model card'];
  return [S.demos.action_to_state, 'lasa_demos.json'];
}

// (Re)load the policy with `backend` ('auto' | 'webgpu' | 'cpu'). On failure the previous policy stays.
function activate(backend) {
  if (S.rollout) S.rollout.cancelled = true;
  setControlsBusy(+1);
  const p = serial(async () => {
    const t0 = performance.now();
    let loaded;
    try {
      loaded = await loadPolicy(S.modelUrl, backend);
    } catch (e) {
      setLoad(`load failed (${backend}): ${errText(e)}`, 0, 'failed');
      throw e;
    }
    let meta;
    try {
      meta = checkModel(loaded.policy);
    } catch (e) {
      loaded.policy.free();
      setLoad(`unusable model: ${errText(e)}`, 0, 'failed');
      throw e;
    }
    if (S.policy) S.policy.free();
    S.policy = loaded.policy;
    S.info = infoOf(S.policy);
    Object.assign(S, meta);
    S.T = meta.cfg.act_window_size;
    S.D = meta.cfg.action_dim;
    [S.a2s, S.a2sSource] = actionToState(meta.card);
    S.latencies = [];
    const loadMs = S.policy.loadMs();
    S.loadSummary = { backend: S.info, loadMs, fetchMs: loaded.fetchMs, wallMs: performance.now() - t0 };
    setLoad(`ready: ${S.info.path === 'wgsl' ? 'WebGPU' : 'CPU'}`, 1, 'done');
    $('load-time').textContent = `loaded in ${Math.round(S.loadSummary.wallMs)} ms` +
      ` (fetch ${Math.round(loaded.fetchMs)} ms, NinaPolicy.load ${loadMs.toFixed(1)} ms)`;
    return S.loadSummary;
  });
  S.loading = p.finally(() => {
    setControlsBusy(-1);
    updatePanel();
  });
  S.loading.catch((e) => showError(errText(e)));
  return S.loading;
}

async function probeWebGPU() {
  if (!navigator.gpu) return { ok: false, reason: 'navigator.gpu is not available' };
  try {
    const a = await navigator.gpu.requestAdapter();
    if (!a) return { ok: false, reason: 'no WebGPU adapter' };
    const i = a.info || {};
    return { ok: true, reason: null, adapter: { vendor: i.vendor, architecture: i.architecture, device: i.device, description: i.description, isFallbackAdapter: !!(a.isFallbackAdapter || i.isFallbackAdapter) } };
  } catch (e) {
    return { ok: false, reason: `requestAdapter failed: ${errText(e)}` };
  }
}

// ---------------------------------------------------------------------------------------------------
// Rollouts: closed loop, re-planning every T steps.

function mixSeed(seed, chunk, sample) {
  let h = (seed >>> 0) ^ Math.imul(chunk + 1, 0x9e3779b1) ^ Math.imul(sample + 1, 0x85ebca77);
  h = Math.imul(h ^ (h >>> 16), 0x7feb352d);
  return (h ^ (h >>> 15)) >>> 0;
}

function makeRollout(o) {
  const ro = {
    ...o,
    samples: Array.from({ length: o.k }, () => ({ states: [o.start.slice()], replans: [0], logps: [], status: 'running' })),
    ms: [],
    cancelled: false,
    finished: false,
    revealed: 0,
    lastFrame: null,
    policy: S.policy,
    error: null,
  };
  let firstResolve;
  ro.firstChunk = new Promise((r) => { firstResolve = r; });
  ro.markFirst = firstResolve;
  return ro;
}

function applyChunk(ro, i, actions, offset, logp) {
  const s = ro.samples[i];
  let [x, y] = s.states[s.states.length - 1];
  for (let t = 0; t < S.T; t++) {
    x += ro.a2s * actions[offset + t * S.D];
    y += ro.a2s * actions[offset + t * S.D + 1];
    s.states.push([x, y]);
  }
  s.logps.push(logp);
  s.replans.push(s.states.length - 1);
  const r = Math.hypot(x, y);
  if (!Number.isFinite(r)) s.status = 'non-finite';
  else if (r < NEAR) s.status = 'reached';
  else if (r > FAR) s.status = 'diverged';
  else if (s.logps.length >= ro.maxChunks) s.status = 'budget';
}

function recordLatency(ro, ms) {
  ro.ms.push(ms);
  S.latencies.push(ms);
  if (S.latencies.length > LATENCY_WINDOW) S.latencies.splice(0, S.latencies.length - LATENCY_WINDOW);
}

async function policyCall(ro, fn) {
  return serial(async () => {
    if (ro.cancelled || ro.policy !== S.policy) return null;
    return fn(S.policy);
  });
}

async function computeRollout(ro) {
  const obs = new Float32Array(2);
  try {
    obs.set(ro.start);
    const r = await policyCall(ro, (p) => callSample(p, obs, ro.task, ro.k, ro.temperature, ro.seed));
    ro.markFirst();
    if (!r) return ro;
    recordLatency(ro, r.ms);
    const TD = S.T * S.D;
    for (let i = 0; i < ro.k; i++) applyChunk(ro, i, r.actions, i * TD, r.logProb[i]);
    requestDraw();
    for (let c = 1; c < ro.maxChunks; c++) {
      const active = ro.samples.map((s, i) => [s, i]).filter(([s]) => s.status === 'running');
      if (!active.length) break;
      for (const [s, i] of active) {
        obs.set(s.states[s.states.length - 1]);
        const rc = await policyCall(ro, (p) => callSample(p, obs, ro.task, 1, ro.temperature, mixSeed(ro.seed, c, i)));
        if (!rc) return ro;
        recordLatency(ro, rc.ms);
        applyChunk(ro, i, rc.actions, 0, rc.logProb[0]);
        requestDraw();
      }
    }
  } catch (e) {
    ro.error = e;
    ro.markFirst();
    showError(`sampling failed: ${errText(e)}`);
    console.error('nina: sampling failed:', e);
  } finally {
    ro.finished = true;
    requestDraw();
  }
  return ro;
}

function startRollout(over = {}) {
  if (S.rollout) S.rollout.cancelled = true;
  if (!S.policy) return null;
  const ro = makeRollout({
    start: over.start || S.start, task: over.task ?? S.task, k: over.k ?? S.k,
    temperature: over.temperature ?? S.temperature, seed: over.seed ?? S.seed,
    maxChunks: Math.max(1, Math.min(MAX_CHUNKS, over.maxChunks ?? S.maxChunks)), a2s: S.a2s,
  });
  S.rollout = ro;
  showError('');
  ro.done = computeRollout(ro);
  requestDraw();
  return ro;
}

// Coalesce drags: at most one rollout start per returned first chunk.
let pumpRunning = false, pumpDirty = false;
function requestRollout() {
  pumpDirty = true;
  if (!pumpRunning) pump();
}
async function pump() {
  pumpRunning = true;
  try {
    while (pumpDirty) {
      pumpDirty = false;
      if (S.loading) await S.loading.catch(() => {});
      const ro = startRollout();
      if (ro) await ro.firstChunk;
    }
  } finally {
    pumpRunning = false;
  }
}

// ---------------------------------------------------------------------------------------------------
// Drawing

let drawPending = false;
function requestDraw() {
  if (drawPending) return;
  drawPending = true;
  requestAnimationFrame(frame);
}

function frame(now) {
  drawPending = false;
  const ro = S.rollout;
  if (ro) {
    const dt = ro.lastFrame == null ? 0 : Math.min(0.1, (now - ro.lastFrame) / 1000);
    ro.lastFrame = now;
    ro.revealed += dt * STEPS_PER_SECOND;
  }
  draw();
  updateSamplesTable();
  if (ro && !ro.cancelled) {
    const longest = Math.max(...ro.samples.map((s) => s.states.length));
    if (!ro.finished || ro.revealed < longest) requestDraw();
  }
}

function fitCanvas() {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.round(canvas.clientWidth * dpr) || 600;
  if (canvas.width !== w || canvas.height !== w) { canvas.width = w; canvas.height = w; }
}

function geom() {
  const s = canvas.width, m = s * 0.04, w = s - 2 * m;
  return { s, m, w, px: (x) => m + ((x + 1) / 2) * w, py: (y) => m + ((1 - y) / 2) * w };
}

function fromEvent(ev) {
  const r = canvas.getBoundingClientRect();
  const g = geom();
  const cx = ((ev.clientX - r.left) / r.width) * g.s, cy = ((ev.clientY - r.top) / r.height) * g.s;
  const clamp = (v) => Math.max(-1, Math.min(1, v));
  return [clamp(((cx - g.m) / g.w) * 2 - 1), clamp(1 - ((cy - g.m) / g.w) * 2)];
}

function polyline(g, pts, n) {
  if (n < 2) return;
  ctx2d.beginPath();
  ctx2d.moveTo(g.px(pts[0][0]), g.py(pts[0][1]));
  for (let i = 1; i < n; i++) ctx2d.lineTo(g.px(pts[i][0]), g.py(pts[i][1]));
  ctx2d.stroke();
}

function dot(g, p, r, fill) {
  ctx2d.beginPath();
  ctx2d.arc(g.px(p[0]), g.py(p[1]), r, 0, 2 * Math.PI);
  ctx2d.fillStyle = fill;
  ctx2d.fill();
}

function draw() {
  fitCanvas();
  const g = geom(), u = g.s / 600;
  const c = ctx2d;
  c.setTransform(1, 0, 0, 1, 0, 0);
  c.clearRect(0, 0, g.s, g.s);
  c.fillStyle = '#fff';
  c.fillRect(0, 0, g.s, g.s);
  // grid and the [-1,1]^2 box
  c.lineWidth = 1 * u;
  c.strokeStyle = '#eeeeea';
  for (let v = -1; v <= 1.0001; v += 0.25) {
    c.beginPath(); c.moveTo(g.px(v), g.py(-1)); c.lineTo(g.px(v), g.py(1)); c.stroke();
    c.beginPath(); c.moveTo(g.px(-1), g.py(v)); c.lineTo(g.px(1), g.py(v)); c.stroke();
  }
  c.strokeStyle = '#d0d0ca';
  c.beginPath(); c.moveTo(g.px(0), g.py(-1)); c.lineTo(g.px(0), g.py(1)); c.stroke();
  c.beginPath(); c.moveTo(g.px(-1), g.py(0)); c.lineTo(g.px(1), g.py(0)); c.stroke();
  c.strokeStyle = '#b8b8b0';
  c.strokeRect(g.px(-1), g.py(1), g.w, g.w);
  c.fillStyle = '#9a9a94';
  c.font = `${11 * u}px system-ui, sans-serif`;
  c.fillText('-1', g.px(-1) + 2 * u, g.py(0) - 3 * u);
  c.fillText('1', g.px(1) - 9 * u, g.py(0) - 3 * u);
  c.fillText('1', g.px(0) + 3 * u, g.py(1) + 11 * u);

  // the held-out demo, faint
  const shape = S.demos && S.demos.shapes[S.task];
  if (shape) {
    c.strokeStyle = 'rgba(60,60,60,0.22)';
    c.lineWidth = 6 * u;
    c.lineCap = 'round'; c.lineJoin = 'round';
    polyline(g, shape.demo, shape.demo.length);
    dot(g, shape.demo[0], 4 * u, 'rgba(60,60,60,0.35)');
    c.fillStyle = '#55554f';
    c.font = `${13 * u}px system-ui, sans-serif`;
    c.fillText(`${shape.name}${shape.multimodal ? ' (multimodal)' : ''}`, g.px(-1) + 6 * u, g.py(1) + 16 * u);
  }
  // the attractor
  c.strokeStyle = '#444'; c.lineWidth = 1.2 * u;
  c.beginPath(); c.arc(g.px(0), g.py(0), Math.max(3 * u, (NEAR / 2) * g.w), 0, 2 * Math.PI); c.stroke();

  const ro = S.rollout;
  if (ro) {
    c.lineWidth = 2 * u;
    ro.samples.forEach((s, i) => {
      const col = COLORS[i % COLORS.length];
      const n = Math.min(s.states.length, 1 + Math.floor(ro.revealed));
      c.strokeStyle = col;
      c.globalAlpha = 0.9;
      polyline(g, s.states, n);
      c.globalAlpha = 1;
      for (const k of s.replans) if (k > 0 && k < n) dot(g, s.states[k], 2 * u, col);
      if (n >= 1) dot(g, s.states[n - 1], 3.5 * u, col);
    });
    // start state
    c.strokeStyle = '#111'; c.lineWidth = 2 * u;
    c.beginPath(); c.arc(g.px(ro.start[0]), g.py(ro.start[1]), 6 * u, 0, 2 * Math.PI); c.stroke();
  } else {
    c.strokeStyle = '#111'; c.lineWidth = 2 * u;
    c.beginPath(); c.arc(g.px(S.start[0]), g.py(S.start[1]), 6 * u, 0, 2 * Math.PI); c.stroke();
  }
}

// ---------------------------------------------------------------------------------------------------
// Panel

function median(xs) {
  if (!xs.length) return NaN;
  const a = [...xs].sort((p, q) => p - q), h = a.length >> 1;
  return a.length % 2 ? a[h] : (a[h - 1] + a[h]) / 2;
}

function updatePanel() {
  const info = S.info;
  if (info) {
    $('backend-desc').textContent = info.description;
    const fb = $('fallback');
    fb.hidden = !info.fallback_reason;
    fb.textContent = info.fallback_reason ? `WebGPU not used: ${info.fallback_reason}` : '';
    if (S.busy === 0) {
      $('backend-webgpu').checked = info.path === 'wgsl';
      $('backend-cpu').checked = info.path === 'cpu';
    }
  }
  if (S.loadSummary) {
    $('load-ms').textContent = `${S.loadSummary.loadMs.toFixed(1)} ms in NinaPolicy.load` +
      (S.loadSummary.fetchMs ? `, ${Math.round(S.loadSummary.fetchMs)} ms fetch` : '');
  }
  if (S.cfg) {
    const name = (S.card && S.card.name) || S.modelUrl.split('/').pop();
    $('model-name').textContent = `${name} (${S.cfg.backbone}, ${S.cfg.n_layers} layers)`;
    $('chunk-shape').textContent = `T = ${S.T} steps × D = ${S.D}`;
    $('hint-T').textContent = String(S.T);
    $('a2s').textContent = `${S.a2s.toPrecision(4)} (from ${S.a2sSource})`;
    const nt = S.enc ? S.enc.num_tasks : 0;
    for (const opt of $('shape').options) opt.disabled = nt > 0 && Number(opt.value) >= nt;
  }
  const m = median(S.latencies);
  $('latency').textContent = !Number.isFinite(m) ? '–'
    : `${m < 0.1 ? '< 0.1' : m.toFixed(2)} ms per sample() call (median of the last ${S.latencies.length})`;
}

function updateSamplesTable() {
  updatePanel();
  const ro = S.rollout;
  const tb = $('samples').tBodies[0];
  if (!ro) { tb.textContent = ''; return; }
  while (tb.rows.length > ro.samples.length) tb.deleteRow(-1);
  ro.samples.forEach((s, i) => {
    const row = tb.rows[i] || tb.insertRow(-1);
    while (row.cells.length < 5) row.insertCell(-1);
    const last = s.states[s.states.length - 1];
    row.cells[0].className = 'swatch';
    row.cells[0].innerHTML = `<span style="background:${COLORS[i % COLORS.length]}"></span>`;
    row.cells[1].textContent = s.logps.length ? s.logps[0].toFixed(2) : '…';
    row.cells[2].textContent = s.logps.length ? s.logps.reduce((a, b) => a + b, 0).toFixed(1) : '…';
    row.cells[3].textContent = `${s.logps.length}${s.status === 'running' ? '' : s.status === 'reached' ? ' ✓' : ' (' + s.status + ')'}`;
    row.cells[4].textContent = Math.hypot(last[0], last[1]).toFixed(3);
  });
}

// Counts pending (re)loads; while one is pending the backend radios show the user's choice, not the old path.
function setControlsBusy(delta) {
  S.busy += delta;
  $('controls').classList.toggle('busy', S.busy > 0);
}

// ---------------------------------------------------------------------------------------------------
// UI wiring

function setTask(t) {
  S.task = t;
  $('shape').value = String(t);
}

function demoStart() {
  const shape = S.demos.shapes[S.task];
  S.start = shape.demo[0].slice();
}

function wireUi() {
  const sel = $('shape');
  for (const sh of S.demos.shapes) {
    const o = document.createElement('option');
    o.value = String(sh.index);
    o.textContent = `${sh.index}: ${sh.name}${sh.multimodal ? '  ◆ multimodal' : ''}`;
    sel.appendChild(o);
  }
  const ksel = $('k');
  for (let k = 1; k <= 16; k++) {
    const o = document.createElement('option');
    o.value = String(k); o.textContent = String(k);
    ksel.appendChild(o);
  }
  const pk = Number(params.get('k'));
  S.k = pk >= 1 && pk <= 16 ? Math.floor(pk) : 8;
  ksel.value = String(S.k);

  const ps = params.get('shape');
  let t = S.demos.shapes.findIndex((s) => s.multimodal);
  if (ps != null) {
    const byName = S.demos.shapes.findIndex((s) => s.name === ps);
    t = byName >= 0 ? byName : Number(ps) >= 0 && Number(ps) < S.demos.shapes.length ? Number(ps) : t;
  }
  setTask(Math.max(0, t));
  demoStart();

  sel.addEventListener('change', () => { setTask(Number(sel.value)); demoStart(); requestRollout(); });
  ksel.addEventListener('change', () => { S.k = Number(ksel.value); requestRollout(); });
  $('temp').addEventListener('input', () => {
    S.temperature = Number($('temp').value);
    $('temp-out').textContent = S.temperature.toFixed(2);
  });
  $('temp').addEventListener('change', () => requestRollout());
  $('seed').addEventListener('change', () => { S.seed = Math.max(0, Math.floor(Number($('seed').value) || 0)) >>> 0; requestRollout(); });
  $('max-chunks').addEventListener('change', () => {
    S.maxChunks = Math.max(1, Math.min(MAX_CHUNKS, Math.floor(Number($('max-chunks').value) || MAX_CHUNKS)));
    $('max-chunks').value = String(S.maxChunks);
    requestRollout();
  });
  $('resample').addEventListener('click', () => { S.seed = (S.seed + 1) >>> 0; $('seed').value = String(S.seed); requestRollout(); });
  $('demo-start').addEventListener('click', () => { demoStart(); requestRollout(); });

  for (const id of ['backend-webgpu', 'backend-cpu']) {
    $(id).addEventListener('change', (ev) => {
      const want = ev.target.value;
      activate(want).then(() => requestRollout(), () => updatePanel());
    });
  }

  let dragging = false;
  canvas.addEventListener('pointerdown', (ev) => {
    dragging = true;
    canvas.setPointerCapture(ev.pointerId);
    S.start = fromEvent(ev);
    requestRollout();
  });
  canvas.addEventListener('pointermove', (ev) => {
    if (!dragging) return;
    S.start = fromEvent(ev);
    requestRollout();
  });
  const end = () => { dragging = false; };
  canvas.addEventListener('pointerup', end);
  canvas.addEventListener('pointercancel', end);
  window.addEventListener('resize', requestDraw);
}

async function setupWebGPUOption() {
  const w = await S.webgpu;
  const opt = $('backend-webgpu');
  opt.disabled = !w.ok;
  const note = $('webgpu-note');
  if (!w.ok) {
    note.textContent = `WebGPU unavailable in this browser: ${w.reason}`;
    opt.parentElement.title = w.reason;
  } else {
    const a = w.adapter;
    note.textContent = `WebGPU adapter: ${[a.vendor, a.architecture, a.description].filter(Boolean).join(' ') || 'unnamed'}` +
      (a.isFallbackAdapter ? ' (software fallback adapter)' : '');
  }
}

// ---------------------------------------------------------------------------------------------------
// Test hooks (web/e2e/run.mjs relies on these; keep them working)

function backendMatches(want, info) {
  if (!info) return false;
  return want === 'auto' || (want === 'webgpu' && info.path === 'wgsl') || (want === 'cpu' && info.path === 'cpu');
}

function sameModel(url) {
  return url == null || new URL(url, location.href).href === new URL(S.modelUrl, location.href).href;
}

// Run fn(policy, info) on the page's policy when it matches (model, backend), else on a temporary one.
async function withPolicy(modelUrl, backend, fn) {
  if (S.loading) await S.loading.catch(() => {});
  if (sameModel(modelUrl) && backendMatches(backend, S.info)) {
    return serial(() => fn(S.policy, infoOf(S.policy)));
  }
  return serial(async () => {
    const { bytes } = await fetchBytes(modelUrl || S.modelUrl);
    const p = await S.nina.NinaPolicy.load(bytes, backend);
    try {
      return await fn(p, infoOf(p));
    } finally {
      p.free();
      setLoad(`ready: ${S.info && S.info.path === 'wgsl' ? 'WebGPU' : 'CPU'}`, 1, 'done');
    }
  });
}

const summary = (s) => ({ backend: s.backend, loadMs: s.loadMs, fetchMs: s.fetchMs, wallMs: s.wallMs });

window.ninaTest = {
  /** Promise of { backend, loadMs, fetchMs, wallMs } for the latest (re)load. */
  ready: () => (S.loading || window.ninaReady).then(summary),
  /** The page policy's backendInfo(), or null before the first load. */
  backendInfo: () => (S.policy ? infoOf(S.policy) : null),
  /** The page's own navigator.gpu probe: { ok, reason, adapter }. */
  webgpu: () => S.webgpu,
  /** Reload the page policy with 'auto' | 'webgpu' | 'cpu'; resolves to backendInfo(). */
  setBackend: async (backend) => { await activate(backend); return infoOf(S.policy); },
  /**
   * Closed-loop rollout without animation on `backend` (switches the page policy first if needed).
   * opts: { start: [x, y], task, k, temperature, seed, maxChunks } (defaults: the page's settings).
   * -> { states: [k][steps][2], logProb: [k][chunks], status: [k], ms: [per call], medianMs, totalMs, T, backend }
   */
  async rollout(backend, opts = {}) {
    if (S.loading) await S.loading.catch(() => {});
    if (backend && !backendMatches(backend, S.info)) await activate(backend);
    await S.loading;
    if (opts.task != null) setTask(opts.task);
    if (opts.k != null) { S.k = opts.k; $('k').value = String(opts.k); }
    if (opts.start) S.start = opts.start.slice();
    const t0 = performance.now();
    const ro = startRollout(opts);
    await ro.done;
    if (ro.error) throw ro.error;
    if (ro.cancelled) throw new Error('rollout was cancelled (the page started another one)');
    ro.revealed = Infinity;
    requestDraw();
    await new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)));
    return {
      states: ro.samples.map((s) => s.states),
      logProb: ro.samples.map((s) => s.logps),
      status: ro.samples.map((s) => s.status),
      ms: ro.ms.slice(),
      medianMs: median(ro.ms),
      totalMs: performance.now() - t0,
      T: S.T,
      backend: infoOf(S.policy),
    };
  },
  /** policy.sample on (modelUrl or the page's model, backend) -> { actions, logProb, ms, backend } (plain arrays). */
  async sample(modelUrl, backend, obs, task, n, temperature, seed) {
    return withPolicy(modelUrl, backend, async (p, info) => {
      const r = await callSample(p, Float32Array.from(obs), task, n, temperature, seed);
      return { actions: Array.from(r.actions), logProb: Array.from(r.logProb), ms: r.ms, backend: info };
    });
  },
  /**
   * Latency yardstick on the page policy's backend: the median of `iters` one-sample sample() calls
   * against the median bare submit-and-readback on the same WebGPU device (policy.bareRoundTripMs;
   * null on the CPU path) -> { sampleMs, bareMs, ratio, backend }.
   */
  async latencyProbe(iters = 30, obs = [0.5, -0.3], task = 13) {
    return withPolicy(null, S.info ? S.info.path === 'wgsl' ? 'webgpu' : 'cpu' : 'auto', async (p, info) => {
      const ms = [];
      for (let i = 0; i < iters; i++) {
        const t0 = performance.now();
        await callSample(p, Float32Array.from(obs), task, 1, 1.0, i);
        ms.push(performance.now() - t0);
      }
      const bare = p.bareRoundTripMs ? await p.bareRoundTripMs(iters) : null;
      const sampleMs = median(ms);
      return { sampleMs, bareMs: bare, ratio: bare ? sampleMs / bare : null, backend: info };
    });
  },
  /** policy.sampleWithNoise (clamp defaults to false, like `nina infer`) -> { actions, logProb, ms, backend }. */
  async sampleWithNoise(modelUrl, backend, obs, task, z, clamp = false) {
    return withPolicy(modelUrl, backend, async (p, info) => {
      const r = await p.sampleWithNoise(Float32Array.from(obs), task, Float32Array.from(z), clamp);
      return { actions: Array.from(r.actions), logProb: Array.from(r.logProb), ms: r.ms, backend: info };
    });
  },
  /** The rollout on screen (started by the UI or by rollout()): settings, progress, per-sample chunk counts. */
  current: () => {
    const ro = S.rollout;
    if (!ro) return null;
    return { start: ro.start.slice(), task: ro.task, k: ro.k, seed: ro.seed, finished: ro.finished, cancelled: ro.cancelled,
      error: ro.error ? errText(ro.error) : null, chunks: ro.samples.map((s) => s.logps.length),
      status: ro.samples.map((s) => s.status), backend: S.info ? S.info.path : null };
  },
  /** Page settings and the latency window. */
  state: () => ({ modelUrl: S.modelUrl, task: S.task, k: S.k, start: S.start.slice(), T: S.T, D: S.D,
    actionToState: S.a2s, actionToStateSource: S.a2sSource, latencies: S.latencies.slice(), medianMs: median(S.latencies) }),
};

// ---------------------------------------------------------------------------------------------------
// Start

async function main() {
  $('model-url').textContent = MODEL_URL;
  draw();
  S.webgpu = probeWebGPU();
  setLoad('loading the wasm package…', null);
  const [demosResp, mod] = await Promise.all([
    fetch('lasa_demos.json').then((r) => {
      if (!r.ok) throw new Error(`could not fetch lasa_demos.json: HTTP ${r.status}`);
      return r.json();
    }),
    import('./pkg/nina_web.js').catch((e) => {
      throw new Error(`could not import ./pkg/nina_web.js (build the nina-web package into web/www/pkg/): ${errText(e)}`);
    }),
  ]);
  S.demos = demosResp;
  S.nina = mod;
  await mod.default();
  wireUi();
  draw();
  await setupWebGPUOption();
  const w = await S.webgpu;
  const first = INITIAL_BACKEND === 'webgpu' && !w.ok ? 'auto' : INITIAL_BACKEND;
  const s = await activate(first);
  requestRollout();
  return s;
}

window.ninaReady = main().then(summary, (e) => {
  const msg = errText(e);
  setLoad(`failed: ${msg}`, 0, 'failed');
  showError(msg);
  throw e;
});
window.ninaReady.catch(() => {}); // rejection is shown on the page; tests read it from the promise
