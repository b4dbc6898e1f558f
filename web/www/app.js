// nina browser demo: a NinA flow policy on the LASA handwriting task (2-D), driven through the nina-web
// wasm package (docs/web-api.md). No framework, no bundler; the only network traffic is to this server.
//
// URL parameters: ?model=PATH (default models/lasa-mlp.safetensors), ?backend=auto|webgpu|cpu (default
// auto), ?shape=NAME or index, ?start=x,y, ?k=1..16, ?seed=N.
// The page reports its state in the DOM (web/README.md): body[data-state], body[data-backend],
// body[data-rollout-done], the rollout caption's data-* and the samples table's rows.
//
// One file of about 700 lines because the page has no bundler: a second module would be one more
// request and import map for a page that must run from a plain static server; rollout.js holds the
// rollout itself.

import { loadNina } from './nina.js';
import { MAX_CHUNKS, NEAR, newRollout, runRollout } from './rollout.js';

const params = new URLSearchParams(location.search);
const SHIPPED = [
  { url: 'models/lasa-mlp.safetensors', label: 'NinA-MLP trained on LASA' },
  { url: 'models/lasa-transformer.safetensors', label: 'NinA-Transformer trained on LASA' },
];
const MODEL_URL = params.get('model') || SHIPPED[0].url;
const BACKENDS = ['auto', 'webgpu', 'cpu'];
const INITIAL_BACKEND = BACKENDS.includes(params.get('backend')) ? params.get('backend') : 'auto';
// The README's example (`nina sample --obs 0.5,-0.3 --task 13`): shape 13, Multi_Models_2, from (0.5, -0.3).
const DEFAULT = { task: 13, start: [0.5, -0.3], seed: 0 };
// Starts where the 8 samples visibly take different ways, one per multimodal shape: the best of a grid
// search by web/e2e/find-presets.mjs (rollout.js's splitScore over a 15 x 15 grid and seeds 0-2; how
// they were chosen and their scores: web/README.md, "Presets").
const PRESETS = [
  { label: 'Multi_Models_1', task: 12, start: [0.875, 0], seed: 0 },
  { label: 'Multi_Models_2', task: 13, start: [0.75, -0.125], seed: 1 },
  { label: 'Multi_Models_3', task: 14, start: [0.125, 0.75], seed: 0 },
  { label: 'Multi_Models_4', task: 15, start: [-0.5, 0.25], seed: 0 },
];
const LATENCY_WINDOW = 50;
const STEPS_PER_SECOND = 150; // animation speed of the rollouts
const COLORS = ['#1f77b4', '#ff7f0e', '#2ca02c', '#d62728', '#9467bd', '#8c564b', '#e377c2', '#17becf',
  '#bcbd22', '#393b79', '#e6550d', '#31a354', '#ad494a', '#6b6ecf', '#843c39', '#637939'];

const $ = (id) => document.getElementById(id);
const canvas = $('canvas');
const ctx2d = canvas.getContext('2d');
const body = document.body;

const S = {
  nina: null,            // the imported package
  demos: null,           // lasa_demos.json
  policy: null,
  info: null,            // policy.backendInfo()
  cfg: null, enc: null, card: null,
  T: 0, D: 0, a2s: 0.0625, a2sSource: '',
  choice: INITIAL_BACKEND,
  loading: null,         // promise of the latest (re)load
  task: DEFAULT.task, k: 8, temperature: 1, seed: DEFAULT.seed, maxChunks: MAX_CHUNKS,
  start: DEFAULT.start.slice(),
  rollout: null,
  busy: 0,
  calls: { many: [], one: [] }, // { n, ms } of the last LATENCY_WINDOW sample() calls of K > 1 and of 1 sample
  timerMs: null,         // the resolution of performance.now() here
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

function errText(e) {
  return e && e.message ? e.message : String(e);
}

function showError(msg) {
  const el = $('error');
  el.hidden = !msg;
  el.textContent = msg || '';
}

// The smallest step performance.now() takes here (browsers coarsen it: 0.1 ms in Chromium unless the
// page is cross-origin isolated).
function timerResolution() {
  let best = Infinity;
  const end = performance.now() + 3;
  let last = performance.now();
  while (last < end) {
    const t = performance.now();
    if (t > last) { best = Math.min(best, t - last); last = t; }
  }
  return best;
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

function checkModel(policy) {
  const cfg = policy.config();
  const enc = policy.encoder();
  if (cfg.action_dim !== 2) {
    throw new Error(`this model has action_dim ${cfg.action_dim}; the LASA demo needs a 2-D action (the pen's velocity)`);
  }
  if (!enc || enc.state_dim !== 2) {
    throw new Error('this model has no 2-D state encoder (nina.encoder with state_dim 2); the LASA demo feeds it the pen position');
  }
  return { cfg, enc, card: policy.modelCard() };
}

function actionToState(card) {
  const d = card && card.data && typeof card.data === 'object' ? card.data : null;
  if (d && Number(d.action_to_state) > 0) return [Number(d.action_to_state), 'model card'];
  return [S.demos.action_to_state, 'lasa_demos.json'];
}

// The model could not be used at all: say why, list the shipped models, and take the controls away.
function modelUnusable(msg) {
  body.dataset.state = 'failed';
  setLoad('no usable model', 0, 'failed');
  $('app').hidden = true;
  const box = $('model-error');
  box.hidden = false;
  $('model-error-text').textContent = msg;
  const ul = $('model-choices');
  ul.textContent = '';
  for (const m of SHIPPED) {
    const li = document.createElement('li');
    const a = document.createElement('a');
    const q = new URLSearchParams(location.search);
    q.set('model', m.url);
    a.href = `?${q}`;
    a.textContent = m.url;
    li.append(a, ` (${m.label})`);
    ul.appendChild(li);
  }
}

// (Re)load the policy with `backend` ('auto' | 'webgpu' | 'cpu'). On failure the previous policy stays
// (and the promise rejects; `unusable` marks a model the page cannot use at all).
function activate(backend) {
  if (S.rollout) S.rollout.cancelled = true;
  setControlsBusy(+1);
  const prev = S.choice;
  S.choice = backend;
  body.dataset.state = 'loading';
  const p = serial(async () => {
    let fetched;
    try {
      fetched = await fetchBytes(MODEL_URL);
    } catch (e) {
      throw Object.assign(new Error(errText(e)), { unusable: true });
    }
    setLoad(backend === 'cpu' ? 'preparing the CPU path…' : backend === 'webgpu' ? 'compiling kernels…' : 'choosing a backend…', null);
    const t0 = performance.now();
    let policy;
    try {
      policy = await S.nina.NinaPolicy.load(fetched.bytes, backend);
    } catch (e) {
      // 'auto' and 'cpu' fall back or need no device: a failure there is the model's.
      throw Object.assign(new Error(`NinaPolicy.load(…, '${backend}') failed: ${errText(e)}`), { unusable: backend !== 'webgpu' });
    }
    let meta;
    try {
      meta = checkModel(policy);
    } catch (e) {
      policy.free();
      throw Object.assign(new Error(`${MODEL_URL} is not a LASA policy: ${errText(e)}`), { unusable: true });
    }
    // One untimed call, so the latency line reports warm calls (the first one runs cold code).
    await policy.sample(Float32Array.from(S.start), S.task, S.k, 1, 0).catch(() => {});
    if (S.policy) S.policy.free();
    S.policy = policy;
    S.info = policy.backendInfo();
    Object.assign(S, meta);
    S.T = meta.cfg.act_window_size;
    S.D = meta.cfg.action_dim;
    [S.a2s, S.a2sSource] = actionToState(meta.card);
    S.calls = { many: [], one: [] };
    S.load = { loadMs: policy.loadMs(), fetchMs: fetched.fetchMs, wallMs: performance.now() - t0 };
    setLoad(`ready: ${S.info.path === 'wgsl' ? 'WebGPU' : 'CPU in wasm'}`, 1, 'done');
    $('load-time').textContent = `loaded in ${Math.round(S.load.wallMs + fetched.fetchMs)} ms`;
    body.dataset.backend = S.info.path;
    return S.info;
  });
  S.loading = p.then((info) => info, (e) => {
    S.choice = prev;
    if (S.policy) {
      setLoad(`switch to ${backend} failed; kept the previous backend`, 1, 'done');
      showError(errText(e));
    }
    throw e;
  }).finally(() => {
    setControlsBusy(-1);
    body.dataset.state = S.policy ? 'ready' : 'failed';
    body.dataset.backendChoice = S.choice;
    updatePanel();
  });
  S.loading.catch(() => {});
  return S.loading;
}

// ---------------------------------------------------------------------------------------------------
// Rollouts: closed loop, re-planning every T steps (rollout.js); drawn step by step.

function startRollout() {
  if (S.rollout) S.rollout.cancelled = true;
  if (!S.policy) return null;
  const ro = newRollout({ start: S.start, task: S.task, k: S.k, temperature: S.temperature, seed: S.seed,
    maxChunks: S.maxChunks, a2s: S.a2s });
  Object.assign(ro, { revealed: 0, lastFrame: null, policy: S.policy, backend: S.info.path });
  let firstResolve;
  ro.firstChunk = new Promise((r) => { firstResolve = r; });
  S.rollout = ro;
  showError('');
  body.dataset.rolloutDone = '0';
  const call = (obs, task, n, temperature, seed) => serial(async () => {
    if (ro.cancelled || ro.policy !== S.policy) return null;
    const r = await S.policy.sample(obs, task, n, temperature, seed);
    const w = n === 1 ? S.calls.one : S.calls.many;
    w.push({ n, ms: r.ms });
    if (w.length > LATENCY_WINDOW) w.splice(0, w.length - LATENCY_WINDOW);
    return r;
  });
  ro.done = runRollout(ro, call, { T: S.T, D: S.D, onChunk: () => { firstResolve(); requestDraw(); } })
    .then(() => {
      firstResolve();
      if (ro.error && !ro.cancelled) {
        showError(`sampling failed: ${errText(ro.error)}`);
        console.error('nina: sampling failed:', ro.error);
      }
      requestDraw();
    });
  updateCaption();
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

// How far each sample is drawn: the animation clock, never past what has been computed.
function shownSteps(ro, s) {
  return Math.min(s.states.length, 1 + Math.floor(ro.revealed));
}

function frame(now) {
  drawPending = false;
  const ro = S.rollout;
  let more = false;
  if (ro && !ro.cancelled) {
    const dt = ro.lastFrame == null ? 0 : Math.min(0.1, (now - ro.lastFrame) / 1000);
    ro.lastFrame = now;
    ro.revealed += dt * STEPS_PER_SECOND;
    const longest = Math.max(...ro.samples.map((s) => s.states.length));
    more = !ro.finished || ro.revealed + 1 < longest;
  }
  draw();
  updateSamplesTable();
  updatePanel();
  if (ro && !ro.cancelled) {
    if (more) requestDraw();
    else if (body.dataset.rolloutDone !== '1') body.dataset.rolloutDone = '1';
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

function ring(g, p, r, stroke, width) {
  ctx2d.strokeStyle = stroke; ctx2d.lineWidth = width;
  ctx2d.beginPath(); ctx2d.arc(g.px(p[0]), g.py(p[1]), r, 0, 2 * Math.PI); ctx2d.stroke();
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
    c.fillStyle = '#55554f';
    c.font = `${13 * u}px system-ui, sans-serif`;
    c.fillText(`${shape.index}: ${shape.name}${shape.multimodal ? ' (multimodal)' : ''}`, g.px(-1) + 6 * u, g.py(1) + 16 * u);
  }
  // the goal: the origin, drawn at the "near" radius
  ring(g, [0, 0], Math.max(3 * u, (NEAR / 2) * g.w), '#444', 1.2 * u);

  const ro = S.rollout;
  if (ro && !ro.cancelled) {
    c.lineWidth = 2 * u;
    ro.samples.forEach((s, i) => {
      const col = COLORS[i % COLORS.length];
      const n = shownSteps(ro, s);
      c.strokeStyle = col;
      c.lineWidth = 2 * u;
      c.globalAlpha = 0.9;
      polyline(g, s.states, n);
      c.globalAlpha = 1;
      for (const k of s.replans) if (k > 0 && k < n) dot(g, s.states[k], 2 * u, col);
      if (n >= 1) dot(g, s.states[n - 1], 4 * u, col);
    });
  }
  ring(g, ro && !ro.cancelled ? ro.start : S.start, 7 * u, '#111', 2 * u);
}

// ---------------------------------------------------------------------------------------------------
// Panel

function median(xs) {
  if (!xs.length) return NaN;
  const a = [...xs].sort((p, q) => p - q), h = a.length >> 1;
  return a.length % 2 ? a[h] : (a[h - 1] + a[h]) / 2;
}

function fmtMs(m) {
  if (!Number.isFinite(m)) return '–';
  if (S.timerMs && m < S.timerMs) return `< ${S.timerMs.toPrecision(1)} ms`;
  return `${m < 1 ? m.toFixed(2) : m.toFixed(1)} ms`;
}

// Latency of what the page calls: the first chunk of a rollout is one sample() call for all K samples,
// each re-plan one call for 1 sample; both as medians of their own recent calls.
function latencyText() {
  const k = S.rollout ? S.rollout.k : S.k;
  const big = S.calls.many.filter((c) => c.n === k).map((c) => c.ms);
  const one = S.calls.one.map((c) => c.ms);
  const parts = [];
  if (big.length) {
    const m = median(big);
    parts.push(`${fmtMs(m)} per sample() call of K = ${k} samples (${fmtMs(m / k)} per sample; median of ${big.length})`);
  }
  if (one.length) parts.push(`${fmtMs(median(one))} per re-plan call of 1 sample (median of ${one.length})`);
  if (!parts.length) return '–';
  return parts.join('; ') + (S.timerMs >= 0.05 ? `; this browser's timer steps by ${S.timerMs.toPrecision(1)} ms` : '');
}

function updatePanel() {
  const info = S.info;
  if (info) {
    $('backend-desc').textContent = info.description;
    // The reason on its own line only when the backend line does not already give it.
    const fb = $('fallback');
    fb.hidden = !info.fallback_reason || info.description.includes(info.fallback_reason);
    fb.textContent = info.fallback_reason ? `WebGPU not used: ${info.fallback_reason}` : '';
  }
  if (S.busy === 0) for (const b of BACKENDS) $(`backend-${b}`).checked = S.choice === b;
  if (S.load) {
    $('load-ms').textContent = `${S.load.loadMs.toFixed(1)} ms in NinaPolicy.load` +
      (S.load.fetchMs ? `, ${Math.round(S.load.fetchMs)} ms fetch` : '');
  }
  if (S.cfg) {
    const name = (S.card && S.card.name) || MODEL_URL.split('/').pop();
    $('model-name').textContent = `${name} (NinA-${S.cfg.backbone === 'mlp' ? 'MLP' : S.cfg.backbone === 'trans' ? 'Transformer' : S.cfg.backbone}, ${S.cfg.n_layers} flow steps)`;
    $('chunk-shape').textContent = `T = ${S.T} steps × D = ${S.D} (dx, dy)`;
    $('a2s').textContent = `${S.a2s.toPrecision(4)} (from ${S.a2sSource})`;
    for (const el of document.querySelectorAll('.T')) el.textContent = String(S.T);
    const nt = S.enc ? S.enc.num_tasks : 0;
    for (const opt of $('shape').options) opt.disabled = nt > 0 && Number(opt.value) >= nt;
  }
  $('latency').textContent = latencyText();
}

function updateCaption() {
  const ro = S.rollout;
  const el = $('rollout-caption');
  if (!ro) { el.textContent = ''; return; }
  const sh = S.demos.shapes[ro.task];
  el.textContent = `${ro.k} sample${ro.k > 1 ? 's' : ''} of shape ${ro.task} (${sh ? sh.name : '?'}) from ` +
    `(${ro.start[0].toFixed(3)}, ${ro.start[1].toFixed(3)}), seed ${ro.seed}, temperature ${ro.temperature.toFixed(2)}, ` +
    `on ${ro.backend === 'wgsl' ? 'WebGPU' : 'the CPU in wasm'}`;
  Object.assign(el.dataset, { task: String(ro.task), k: String(ro.k), seed: String(ro.seed),
    start: ro.start.join(','), temperature: String(ro.temperature), backend: ro.backend });
}

// Each row shows what the drawing shows: the chunks drawn so far, their log-likelihoods, where the dot
// is now; the outcome only once the sample's whole path is drawn.
function updateSamplesTable() {
  const ro = S.rollout;
  const tb = $('samples').tBodies[0];
  if (!ro || ro.cancelled) { if (!ro) tb.textContent = ''; return; }
  while (tb.rows.length > ro.samples.length) tb.deleteRow(-1);
  ro.samples.forEach((s, i) => {
    const row = tb.rows[i] || tb.insertRow(-1);
    while (row.cells.length < 5) row.insertCell(-1);
    const n = shownSteps(ro, s);
    const drawn = s.replans.filter((k) => k > 0 && k <= n - 1).length;
    const complete = s.status !== 'running' && n >= s.states.length;
    const lp = s.logps.slice(0, drawn);
    const pos = s.states[n - 1];
    const mean = lp.length ? lp.reduce((a, b) => a + b, 0) / lp.length : NaN;
    row.cells[0].className = 'swatch';
    row.cells[0].innerHTML = `<span style="background:${COLORS[i % COLORS.length]}"></span>${i + 1}`;
    row.cells[1].textContent = lp.length ? lp[0].toFixed(1) : '…';
    row.cells[2].textContent = lp.length ? mean.toFixed(1) : '…';
    row.cells[3].textContent = `${drawn}${!complete ? '' : s.status === 'reached' ? ' ✓' : ` (${s.status})`}`;
    row.cells[4].textContent = Math.hypot(pos[0], pos[1]).toFixed(3);
    const d = row.dataset;
    const status = complete ? s.status : 'running';
    if (d.chunks !== String(drawn) || d.status !== status) {
      Object.assign(d, { chunks: String(drawn), status, logpFirst: lp.length ? String(lp[0]) : '',
        logpMean: lp.length ? String(mean) : '', end: `${pos[0]},${pos[1]}` });
    }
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

function setSeed(s) {
  S.seed = s;
  $('seed').value = String(s);
}

function demoStart() {
  S.start = S.demos.shapes[S.task].demo[0].slice();
}

function parseStart(s) {
  const v = (s || '').split(',').map(Number);
  return v.length === 2 && v.every((x) => Number.isFinite(x) && Math.abs(x) <= 1) ? v : null;
}

function wireUi() {
  const sel = $('shape');
  for (const sh of S.demos.shapes) {
    const o = document.createElement('option');
    o.value = String(sh.index);
    o.textContent = `${sh.index}: ${sh.name}${sh.multimodal ? ' ◆ multimodal' : ''}`;
    sel.appendChild(o);
  }
  const ksel = $('k');
  for (let k = 1; k <= 16; k++) {
    const o = document.createElement('option');
    o.value = String(k); o.textContent = String(k);
    ksel.appendChild(o);
  }
  const pk = Number(params.get('k'));
  S.k = Number.isInteger(pk) && pk >= 1 && pk <= 16 ? pk : 8;
  ksel.value = String(S.k);
  const msel = $('model-select');
  for (const m of SHIPPED) {
    const o = document.createElement('option');
    o.value = m.url; o.textContent = m.label;
    msel.appendChild(o);
  }
  if (!SHIPPED.some((m) => m.url === MODEL_URL)) {
    const o = document.createElement('option');
    o.value = MODEL_URL; o.textContent = MODEL_URL;
    msel.appendChild(o);
  }
  msel.value = MODEL_URL;
  msel.addEventListener('change', () => {
    const q = new URLSearchParams(location.search);
    q.set('model', msel.value);
    location.search = `?${q}`;
  });

  const ps = params.get('shape');
  let t = DEFAULT.task;
  if (ps != null) {
    const byName = S.demos.shapes.findIndex((s) => s.name === ps);
    const n = Number(ps);
    t = byName >= 0 ? byName : Number.isInteger(n) && n >= 0 && n < S.demos.shapes.length ? n : t;
  }
  setTask(t);
  S.start = parseStart(params.get('start')) || (t === DEFAULT.task ? DEFAULT.start.slice() : S.demos.shapes[t].demo[0].slice());
  const pseed = Number(params.get('seed'));
  setSeed(params.get('seed') != null && Number.isSafeInteger(pseed) && pseed >= 0 ? pseed : DEFAULT.seed);

  const pre = $('presets');
  for (const p of PRESETS) {
    const b = document.createElement('button');
    b.type = 'button';
    b.textContent = p.label;
    b.title = `shape ${p.task} from (${p.start.join(', ')}), seed ${p.seed}`;
    b.dataset.task = String(p.task);
    b.dataset.start = p.start.join(',');
    b.addEventListener('click', () => {
      setTask(p.task); S.start = p.start.slice(); setSeed(p.seed);
      if (S.k !== 8) { S.k = 8; ksel.value = '8'; }
      requestRollout();
    });
    pre.appendChild(b);
  }

  sel.addEventListener('change', () => { setTask(Number(sel.value)); demoStart(); requestRollout(); });
  ksel.addEventListener('change', () => { S.k = Number(ksel.value); requestRollout(); });
  $('temp').addEventListener('input', () => {
    S.temperature = Number($('temp').value);
    $('temp-out').textContent = S.temperature.toFixed(2);
  });
  $('temp').addEventListener('change', () => requestRollout());
  $('seed').addEventListener('change', () => {
    const v = Math.floor(Number($('seed').value));
    setSeed(Number.isSafeInteger(v) && v >= 0 ? v : 0);
    requestRollout();
  });
  $('max-chunks').addEventListener('change', () => {
    S.maxChunks = Math.max(1, Math.min(MAX_CHUNKS, Math.floor(Number($('max-chunks').value) || MAX_CHUNKS)));
    $('max-chunks').value = String(S.maxChunks);
    requestRollout();
  });
  $('resample').addEventListener('click', () => { setSeed(S.seed + 1); requestRollout(); });
  $('demo-start').addEventListener('click', () => { demoStart(); requestRollout(); });

  for (const b of BACKENDS) {
    $(`backend-${b}`).addEventListener('change', () => {
      // On failure the previous policy stays: redraw its rollout (the switch cancelled it).
      activate(b).then(() => requestRollout(), () => { updatePanel(); requestRollout(); });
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
  const w = await S.nina.webgpuAdapter();
  const opt = $('backend-webgpu');
  opt.disabled = !w.available;
  const note = $('webgpu-note');
  if (!w.available) {
    note.textContent = `WebGPU unavailable in this browser: ${w.reason}`;
    opt.parentElement.title = w.reason;
    return w;
  }
  const name = [w.vendor, w.architecture, w.description || w.device].filter(Boolean).join(' ') || 'its name is not exposed';
  note.textContent = `WebGPU adapter: ${name}` + (w.software ? ' (a software adapter: auto leaves it out)' : '');
  return w;
}

// ---------------------------------------------------------------------------------------------------
// Start

async function main() {
  body.dataset.state = 'loading';
  body.dataset.rolloutDone = '0';
  $('model-url').textContent = MODEL_URL;
  $('card-link').href = MODEL_URL.replace(/\.safetensors$/, '') + '.md';
  S.timerMs = timerResolution();
  draw();
  setLoad('loading the wasm package…', null);
  const [demosResp, mod] = await Promise.all([
    fetch('lasa_demos.json').then((r) => {
      if (!r.ok) throw new Error(`could not fetch lasa_demos.json: HTTP ${r.status}`);
      return r.json();
    }),
    loadNina(),
  ]);
  S.demos = demosResp;
  S.nina = mod;
  wireUi();
  draw();
  const gpu = await setupWebGPUOption();
  try {
    await activate(INITIAL_BACKEND === 'webgpu' && !gpu.available ? 'auto' : INITIAL_BACKEND);
  } catch (e) {
    if (e.unusable) throw e;
    // ?backend=webgpu and the device or the kernels failed: say so, and let auto choose.
    showError(errText(e));
    await activate('auto');
  }
  requestRollout();
}

main().catch((e) => {
  const msg = errText(e);
  if (e.unusable) {
    modelUnusable(msg);
  } else {
    body.dataset.state = 'failed';
    setLoad(`failed: ${msg}`, 0, 'failed');
    showError(msg);
  }
});
