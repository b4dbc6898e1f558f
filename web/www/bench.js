// nina browser benchmark (bench.html): NinA policies on the fused WGSL kernels (WebGPU) and the CPU
// path in wasm, plus a bare submit-and-readback probe, at batch 1 and 64; every path checked against the
// wasm CPU path on the same noise before it is timed. Writes a file in the `nina bench --json` schema
// (native/src/bench/records.rs, docs/benchmarks.md) that `nina bench --merge` reads beside native files.
//
// URL parameters: ?autorun=1 (run without a click), ?seconds=S (time budget per record, default 1),
// ?runs=N (a fixed number of timed calls instead), ?models=a,b (nina-mlp, nina-transformer, lasa-mlp,
// lasa-transformer), ?paths=wgsl,cpu, ?batch=1,64, ?probe=0 (leave the probe out), ?seed=N,
// ?max_call_s=S (skip, as a row saying so, a WebGPU record whose one call is predicted from a smaller
// batch of the same model to take over S seconds: a software adapter's NinA-Transformer at batch 64).
// ?workers=N (default: the browser's logical cores, at most 8; 1 leaves the row out): the cpu-workers
// rows run the CPU path in wasm on N Web Workers (workers.js), each call split by its samples.
// The cpu-threads rows run the threads build (pkg-threads/, nina.js loadNinaThreads): the page's
// thread and one helper Web Worker on shared memory split every large product of a call, batch 1
// included; they need a cross-origin isolated page (web/serve.py) and say so as skipped elsewhere.
// ?peers=onnxruntime-web-wasm,onnxruntime-web-webgpu (the default; ?peers= leaves them out) times
// onnxruntime-web on the same weights: the graphs tools/onnx_export.py writes from the same files
// (web/peers.sh puts them in onnx/ and ort's runtime in ort/, served from here, no CDN), its wasm
// provider on ?ort_threads=N threads (default 1; more only where the page is cross-origin isolated, as
// web/serve.py serves it) and its WebGPU provider, each checked against the wasm CPU path like nina's
// rows. The presets' graphs are of seed 0's weights: with another ?seed their rows say so.
// When a run ends: body[data-bench-done="1"] and the JSON in <pre id="bench-json">
// (body[data-bench-done="error"] and #bench-error when it could not run at all).
//
// One module of about 600 lines because the page has no bundler (the same reason as app.js); the
// workers are workers.js, ort's runtime and graphs are served files (web/peers.sh).

import { PKG, loadNina, loadNinaThreads, threadsUnavailable } from './nina.js';
import { NinaWorkers } from './workers.js';

const params = new URLSearchParams(location.search);
const list = (k, d) => (params.get(k) || d).split(',').map((s) => s.trim()).filter(Boolean);
const ALL_MODELS = ['nina-mlp', 'nina-transformer', 'lasa-mlp', 'lasa-transformer'];
const CFG = {
  autorun: params.get('autorun') === '1',
  seconds: Number(params.get('seconds')) > 0 ? Number(params.get('seconds')) : 1,
  runs: Number.isInteger(Number(params.get('runs'))) && Number(params.get('runs')) > 0 ? Number(params.get('runs')) : 0,
  models: list('models', ALL_MODELS.join(',')),
  paths: list('paths', 'wgsl,cpu,cpu-workers,cpu-threads'),
  workers: Number.isInteger(Number(params.get('workers'))) && Number(params.get('workers')) > 0
    ? Number(params.get('workers')) : Math.min(8, navigator.hardwareConcurrency || 1),
  batch: list('batch', '1,64').map(Number),
  probe: params.get('probe') !== '0',
  seed: Number.isSafeInteger(Number(params.get('seed'))) && Number(params.get('seed')) >= 0 ? Number(params.get('seed')) : 0,
  // Skip a WebGPU record whose calls would take longer than this, predicted from the same model at a
  // smaller batch (linearly: an upper bound); unset, everything runs. For CI on software adapters.
  maxCallS: Number(params.get('max_call_s')) > 0 ? Number(params.get('max_call_s')) : 0,
  peers: params.has('peers') ? list('peers', '') : ['onnxruntime-web-wasm', 'onnxruntime-web-webgpu'],
  ortThreads: Number.isInteger(Number(params.get('ort_threads'))) && Number(params.get('ort_threads')) > 0 ? Number(params.get('ort_threads')) : 1,
};
// The paper's chunk (T = 10, D = 7): the probe moves batch x 70 floats each way.
const PROBE_FLOATS_PER_SAMPLE = 70;
// The LASA models' observation: the README's example (shape 13 from (0.5, -0.3)).
const LASA_OBS = { state: [0.5, -0.3], task: 13 };
const REFERENCE = 'wasm32 cpu';
const PEER_API = { 'onnxruntime-web-wasm': 'wasm32', 'onnxruntime-web-webgpu': 'webgpu' };
const PATH_API = { wgsl: 'webgpu', cpu: 'wasm32', 'cpu-workers': 'wasm32', 'cpu-threads': 'wasm32', probe: 'webgpu', ...PEER_API };
const COLORS = { wgsl: '#1f77b4', cpu: '#ff7f0e', 'cpu-workers': '#d62728', 'cpu-threads': '#e377c2', probe: '#8c8c8c', 'onnxruntime-web-wasm': '#2ca02c', 'onnxruntime-web-webgpu': '#9467bd' };
// What each runtime downloads (the files the page fetches for it; the models' weights apart).
const RUNTIME_FILES = {
  nina: [`${PKG}/nina_web.js`, `${PKG}/nina_web_bg.wasm`],
  'nina-threads': ['pkg-threads/nina_web.js', 'pkg-threads/nina_web_bg.wasm', 'nina-helper.js'],
  'onnxruntime-web-wasm': ['ort/ort.wasm.min.mjs', 'ort/ort-wasm-simd-threaded.mjs', 'ort/ort-wasm-simd-threaded.wasm'],
  'onnxruntime-web-webgpu': ['ort/ort.webgpu.min.mjs', 'ort/ort-wasm-simd-threaded.asyncify.mjs', 'ort/ort-wasm-simd-threaded.asyncify.wasm'],
};

const $ = (id) => document.getElementById(id);
const B = { nina: null, adapter: null, build: null, timerMs: null, file: null, running: false };

const errText = (e) => (e && e.message ? e.message : String(e));

// Lets the page paint and take input between calls (no 4 ms clamp, unlike nested setTimeout).
function yieldNow() {
  if (globalThis.scheduler && typeof scheduler.yield === 'function') return scheduler.yield();
  return new Promise((r) => {
    const ch = new MessageChannel();
    ch.port1.onmessage = () => r();
    ch.port2.postMessage(0);
  });
}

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

// Seeded standard normals (mulberry32 + Box-Muller): the benchmark's inputs, the same on every run.
function normals(n, seed) {
  let a = (seed * 0x9e3779b1 + 0x6d2b79f5) >>> 0;
  const u = () => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return (((t ^ (t >>> 14)) >>> 0) + 1) / 4294967297;
  };
  const out = new Float32Array(n);
  for (let i = 0; i < n; i += 2) {
    const r = Math.sqrt(-2 * Math.log(u())), th = 2 * Math.PI * u();
    out[i] = r * Math.cos(th);
    if (i + 1 < n) out[i + 1] = r * Math.sin(th);
  }
  return out;
}

function percentile(sorted, p) {
  return sorted[Math.round((sorted.length - 1) * p)];
}

// The native `time_runs`: warm-up, then timed calls until the budget (or CFG.runs) is used.
async function timeRuns(fn, firstMs, onRun) {
  const budgetMs = CFG.seconds * 1000;
  const slow = firstMs > budgetMs / 4;
  for (let i = 0; i < (slow ? 1 : 3); i++) { await fn(); await yieldNow(); }
  const minRuns = slow ? 3 : 10;
  const t = [];
  const start = performance.now();
  for (;;) {
    const t0 = performance.now();
    await fn();
    t.push(performance.now() - t0);
    onRun(t.length);
    await yieldNow();
    const done = CFG.runs > 0 ? t.length >= CFG.runs
      : (performance.now() - start >= budgetMs && t.length >= minRuns) || t.length >= 1000;
    if (done) return t;
  }
}

function summarise(rec, times) {
  rec.samples_ms = times.slice();
  const s = [...times].sort((a, b) => a - b);
  rec.runs = s.length;
  rec.median_ms = percentile(s, 0.5);
  rec.p10_ms = percentile(s, 0.1);
  rec.p90_ms = percentile(s, 0.9);
  rec.per_sample_us = (rec.median_ms * 1e3) / rec.batch;
}

function adapterName(a) {
  if (!a || !a.available) return 'none';
  return a.description || a.device || [a.vendor, a.architecture].filter(Boolean).join(' ') || 'WebGPU adapter (its name is not exposed)';
}

function softwareNote(a) {
  if (!a || !a.available || !a.software) return null;
  const t = JSON.stringify(a);
  const which = /swiftshader/i.test(t) ? 'SwiftShader' : /llvmpipe/i.test(t) ? 'llvmpipe' : /lavapipe/i.test(t) ? 'lavapipe' : 'a CPU rasteriser';
  return `software adapter (${which}${a.is_fallback_adapter ? ', reported by the browser as a fallback adapter' : ''}): figures say nothing about real GPUs`;
}

function browserName() {
  const ua = navigator.userAgent;
  const m = ua.match(/(Firefox|Edg|OPR|Chrome|Chromium|Version)\/([\d.]+)/);
  const name = m ? ({ Edg: 'Edge', OPR: 'Opera', Version: 'Safari' }[m[1]] || m[1]) + ' ' + m[2].split('.')[0] : 'browser';
  const os = (navigator.userAgentData && navigator.userAgentData.platform) || navigator.platform || '';
  return `${name}${os ? ' on ' + os : ''}`;
}

function gpuAdapterLabel() {
  return adapterName(B.adapter) + (B.adapter && B.adapter.software ? ' [software]' : '');
}

function newRecord(model, path, batch) {
  const ort = `onnxruntime-web ${B.ortVersion || '?'}`;
  const simd = B.build && B.build.simd ? ` (${B.build.simd})` : '';
  const adapter = path === 'cpu' ? `cpu${simd}` : path === 'cpu-workers' ? `cpu${simd}, ${CFG.workers} workers`
    : path === 'cpu-threads' ? 'cpu (relaxed-simd+threads), 1 helper thread'
    : path === 'onnxruntime-web-wasm' ? `${ort}, ${ortThreads()} thread${ortThreads() === 1 ? '' : 's'}`
      : path === 'onnxruntime-web-webgpu' ? `${ort} on ${gpuAdapterLabel()}` : gpuAdapterLabel();
  return {
    model, path, adapter, api: PATH_API[path] || path,
    machine: B.host, batch, setup_ms: 0, first_call_ms: 0, median_ms: 0, p10_ms: 0, p90_ms: 0,
    per_sample_us: 0, runs: 0, dispatches: 0, submissions: 0, max_abs_diff: 0, status: 'ok',
    samples_ms: [], reference: REFERENCE,
    threads: path === 'cpu' ? 1 : path === 'cpu-workers' ? CFG.workers : path === 'cpu-threads' ? 2 : path === 'onnxruntime-web-wasm' ? ortThreads() : 0,
  };
}

// The wasm provider's threads: what ?ort_threads asks, where the page may run threads at all (ort
// falls back to one without cross-origin isolation).
function ortThreads() {
  return globalThis.crossOriginIsolated ? CFG.ortThreads : 1;
}

// ---------------------------------------------------------------------------------------------------
// What runs

async function subject(name) {
  const N = B.nina.NinaPolicy;
  if (name === 'nina-mlp' || name === 'nina-transformer') {
    const ref = await N.preset(name, CFG.seed, 'cpu');
    const cfg = ref.config();
    const chunk = cfg.act_window_size * cfg.action_dim;
    return { name, ref, cfg, obs: normals(cfg.vlm_dim, CFG.seed + 1), task: 0,
      workers: () => NinaWorkers.preset(name, CFG.seed, CFG.workers, chunk),
      threaded: async () => (await threadsPackage()).NinaPolicy.preset(name, CFG.seed, 'cpu') };
  }
  const m = /^lasa-(mlp|transformer)$/.exec(name);
  if (!m) throw new Error(`unknown model \`${name}\` (${ALL_MODELS.join(', ')})`);
  const url = `models/${name}.safetensors`;
  const resp = await fetch(url);
  if (!resp.ok) throw new Error(`could not fetch ${url}: HTTP ${resp.status}`);
  const bytes = new Uint8Array(await resp.arrayBuffer());
  const ref = await N.load(bytes, 'cpu');
  const cfg = ref.config();
  return { name, ref, cfg, obs: Float32Array.from(LASA_OBS.state), task: LASA_OBS.task,
    workers: () => NinaWorkers.load(bytes, CFG.workers, cfg.act_window_size * cfg.action_dim),
    threaded: async () => (await threadsPackage()).NinaPolicy.load(bytes, 'cpu') };
}

function plan() {
  const rows = [];
  if (CFG.probe && CFG.paths.includes('wgsl')) for (const b of CFG.batch) rows.push({ model: 'bare-round-trip', path: 'probe', batch: b });
  const paths = CFG.paths.filter((p) => p !== 'cpu-workers' || CFG.workers > 1);
  for (const m of CFG.models) for (const b of CFG.batch) for (const p of [...paths, ...CFG.peers]) rows.push({ model: m, path: p, batch: b });
  return rows;
}

// The progress line, with the seconds the current step has taken (ticking while a GPU call is awaited).
const tick = { text: '', since: 0, timer: null };
function progress(done, total, text) {
  $('progress').max = total;
  $('progress').value = done;
  if (text !== tick.text) { tick.text = text; tick.since = performance.now(); }
  const show = () => {
    const s = (performance.now() - tick.since) / 1000;
    $('progress-text').textContent = tick.text + (s >= 2 && B.running ? ` (${s.toFixed(0)} s)` : '');
  };
  show();
  if (!tick.timer) tick.timer = setInterval(() => { if (B.running) show(); }, 500);
}

// The first call (timed, and checked against the wasm CPU path's actions xRef: beyond 1e-3 * scale the
// record is marked mismatch and kept), then the timed calls.
async function checkAndTime(rec, call, actionsOf, xRef, scale, say) {
  say('first call and check');
  const t1 = performance.now();
  const a = actionsOf(await call());
  rec.first_call_ms = performance.now() - t1;
  if (a.length !== xRef.length) throw new Error(`returned ${a.length} values, expected ${xRef.length}`);
  let d = 0;
  for (let i = 0; i < xRef.length; i++) d = Math.max(d, Math.abs(a[i] - xRef[i]));
  rec.max_abs_diff = d;
  const times = await timeRuns(call, rec.first_call_ms, (n) => say(`timing (${n} runs)`));
  summarise(rec, times);
  if (!(rec.max_abs_diff <= 1e-3 * scale)) rec.status = 'mismatch';
}

async function measurePolicy(rec, s, z, xRef, scale, say) {
  const pol = await s.ref.withBackend(rec.path === 'wgsl' ? 'webgpu' : 'cpu');
  try {
    const info = pol.backendInfo();
    if (info.path !== rec.path) throw new Error(`bound ${info.path}, not ${rec.path}: ${info.description}`);
    rec.setup_ms = pol.setupMs();
    await checkAndTime(rec, () => pol.sampleWithNoise(s.obs, s.task, z, false), (r) => r.actions, xRef, scale, say);
    const st = pol.lastStats();
    rec.dispatches = st.dispatches;
    rec.submissions = st.submissions;
  } finally {
    pol.free();
  }
}

async function measureProbe(rec, gpuPolicy, say) {
  const probe = await gpuPolicy.probe(rec.batch * PROBE_FLOATS_PER_SAMPLE);
  if (!probe) throw new Error('no WebGPU device to probe');
  try {
    rec.setup_ms = probe.setupMs();
    say('first call');
    let worst = 0;
    const t1 = performance.now();
    const first = await probe.run();
    rec.first_call_ms = performance.now() - t1;
    worst = first.maxAbsDiff;
    const times = await timeRuns(async () => { worst = Math.max(worst, (await probe.run()).maxAbsDiff); },
      rec.first_call_ms, (n) => say(`timing (${n} runs)`));
    summarise(rec, times);
    rec.dispatches = 1;
    rec.submissions = 1;
    rec.max_abs_diff = worst;
    if (worst !== 0) rec.status = 'mismatch';
  } finally {
    probe.free();
  }
}

// The CPU path on CFG.workers Web Workers, built once per model (setup_ms: that build, on each of its
// records), each call split by its samples.
async function measureWorkers(rec, s, z, xRef, scale, say) {
  if (!s.pool) {
    say(`starting ${CFG.workers} workers`);
    const t0 = performance.now();
    s.pool = await s.workers();
    s.poolMs = performance.now() - t0;
  }
  rec.setup_ms = s.poolMs;
  await checkAndTime(rec, () => s.pool.sampleWithNoise(s.obs, s.task, z, false), (r) => r.actions, xRef, scale, say);
}

// The threads build with its helper, loaded once for the page (when the page may share memory).
function threadsPackage() {
  if (!B.threads) {
    const why = threadsUnavailable();
    B.threads = why ? Promise.reject(new Error(`skipped: ${why}`)) : loadNinaThreads(1).catch((e) => {
      throw /could not import/.test(errText(e)) ? new Error(`skipped: ${errText(e)}`) : e;
    });
    B.threads.catch(() => {});
  }
  return B.threads;
}

// The CPU path of the threads build on the page's thread and one helper Web Worker (setup_ms: the
// policy's build on that package; the package and its helper are loaded once per page).
async function measureThreads(rec, s, z, xRef, scale, say) {
  say('loading the threads build');
  const t0 = performance.now();
  const pol = await s.threaded();
  try {
    rec.setup_ms = performance.now() - t0;
    const info = pol.backendInfo();
    if (info.path !== 'cpu') throw new Error(`bound ${info.path}, not cpu: ${info.description}`);
    await checkAndTime(rec, () => pol.sampleWithNoise(s.obs, s.task, z, false), (r) => r.actions, xRef, scale, say);
  } finally {
    pol.free();
  }
}

// onnxruntime-web, loaded once per provider (its own bundle each; ort reads env.wasm before the first
// session, so the thread count is fixed per page load).
async function ortModule(path) {
  B.ort = B.ort || {};
  if (!B.ort[path]) {
    B.ort[path] = (async () => {
      const file = path === 'onnxruntime-web-webgpu' ? 'ort.webgpu.min.mjs' : 'ort.wasm.min.mjs';
      let ort;
      try { ort = await import(`./ort/${file}`); } catch (e) {
        throw new Error(`onnxruntime-web is not served here (ort/${file}: ${errText(e)}; run web/peers.sh)`);
      }
      ort.env.wasm.wasmPaths = new URL('ort/', location.href).href;
      ort.env.wasm.numThreads = path === 'onnxruntime-web-wasm' ? ortThreads() : 1;
      return ort;
    })();
  }
  return B.ort[path];
}

// The ONNX graph of a model, fetched once.
async function onnxGraph(model) {
  B.graphs = B.graphs || {};
  if (!B.graphs[model]) {
    B.graphs[model] = (async () => {
      const r = await fetch(`onnx/${model}.onnx`);
      if (!r.ok) throw new Error(`no ONNX graph onnx/${model}.onnx (HTTP ${r.status}; run web/peers.sh)`);
      return new Uint8Array(await r.arrayBuffer());
    })();
  }
  return B.graphs[model];
}

// One peer record: a session on the provider, the same observation and noise as nina's rows, the
// actions checked against the wasm CPU path before the timing.
async function measurePeer(rec, s, z, xRef, scale, say) {
  if (s.name.startsWith('nina-') && CFG.seed !== 0) throw new Error(`the ONNX graphs are of seed 0's weights (this run: ?seed=${CFG.seed})`);
  const ort = await ortModule(rec.path);
  const graph = await onnxGraph(s.name);
  say('creating the session');
  const t0 = performance.now();
  const ep = rec.path === 'onnxruntime-web-webgpu' ? 'webgpu' : 'wasm';
  const sess = await ort.InferenceSession.create(graph, { executionProviders: [ep], graphOptimizationLevel: 'all' });
  try {
    rec.setup_ms = performance.now() - t0;
    const { act_window_size: T, action_dim: D } = s.cfg;
    const b = rec.batch;
    const feeds = { z: new ort.Tensor('float32', z, [1, b, T, D]) };
    if (sess.inputNames.includes('h')) feeds.h = new ort.Tensor('float32', s.obs, [1, s.obs.length]);
    if (sess.inputNames.includes('obs')) feeds.obs = new ort.Tensor('float32', s.obs, [1, s.obs.length]);
    if (sess.inputNames.includes('task')) feeds.task = new ort.Tensor('int64', BigInt64Array.from([BigInt(s.task)]), [1]);
    await checkAndTime(rec, () => sess.run(feeds, ['actions']), (r) => r.actions.data, xRef, scale, say);
  } finally {
    await sess.release();
  }
}

// Bytes of each runtime's files as served (Content-Length of a HEAD request; null where not served).
async function downloads() {
  const size = async (u) => {
    try {
      const r = await fetch(u, { method: 'HEAD' });
      const n = Number(r.headers.get('content-length'));
      return r.ok && Number.isFinite(n) ? n : null;
    } catch { return null; }
  };
  const out = {};
  for (const [rt, files] of Object.entries(RUNTIME_FILES)) {
    const sizes = await Promise.all(files.map(size));
    out[rt] = sizes.some((n) => n == null) ? null : { files, bytes: sizes.reduce((a, b) => a + b, 0) };
  }
  return out;
}

// Seconds one WebGPU call of (model, batch) would take, scaled linearly from the largest smaller batch
// that ran, when that is over ?max_call_s; else null.
function predictedCallS(results, model, path, batch) {
  if (!CFG.maxCallS || PATH_API[path] !== 'webgpu' || path === 'probe') return null;
  const base = results.filter((r) => r.model === model && r.path === path && r.batch < batch && r.status === 'ok')
    .sort((a, b) => b.batch - a.batch)[0];
  if (!base) return null;
  const s = (base.median_ms * batch) / base.batch / 1000;
  return s > CFG.maxCallS ? s : null;
}

async function run() {
  B.running = true;
  $('run').disabled = true;
  $('download').disabled = true;
  $('bench-error').hidden = true;
  document.body.dataset.benchDone = '0';
  const rows = plan();
  const results = [];
  B.results = results;
  render(results);
  let done = 0;
  const t0 = performance.now();
  const say = (row, what) => progress(done, rows.length, `${done + 1}/${rows.length}: ${row.model} ${row.path} batch ${row.batch}: ${what}`);

  // The probe first: the device's own round trip, the yardstick for every GPU row.
  const probeRows = rows.filter((r) => r.path === 'probe');
  if (probeRows.length) {
    let gpu = null, why = null;
    try {
      if (!B.adapter.available) throw new Error(`no WebGPU adapter: ${B.adapter.reason}`);
      gpu = await B.nina.NinaPolicy.preset('nina-mlp', CFG.seed, 'webgpu');
    } catch (e) { why = errText(e); }
    for (const row of probeRows) {
      const rec = newRecord(row.model, 'probe', row.batch);
      try {
        if (!gpu) throw new Error(why);
        await measureProbe(rec, gpu, (w) => say(row, w));
      } catch (e) { rec.status = `failed: ${errText(e)}`; }
      results.push(rec); done++; render(results);
      await yieldNow();
    }
    if (gpu) gpu.free();
  }

  for (const model of CFG.models) {
    const mine = rows.filter((r) => r.model === model);
    let s = null, why = null;
    progress(done, rows.length, `${done + 1}/${rows.length}: ${model}: ${model.startsWith('nina-') ? 'generating seeded random weights' : 'fetching the model'}`);
    await yieldNow();
    try { s = await subject(model); } catch (e) { why = errText(e); }
    for (const b of CFG.batch) {
      let z = null, xRef = null, scale = 1;
      if (s) {
        try {
          z = normals(b * s.cfg.act_window_size * s.cfg.action_dim, CFG.seed + 2 + b);
          xRef = (await s.ref.sampleWithNoise(s.obs, s.task, z, false)).actions;
          for (const v of xRef) scale = Math.max(scale, Math.abs(v));
        } catch (e) { why = `the wasm CPU reference failed: ${errText(e)}`; xRef = null; }
      }
      for (const row of mine.filter((r) => r.batch === b)) {
        const rec = newRecord(model, row.path, b);
        try {
          if (!xRef) throw new Error(why);
          const guess = predictedCallS(results, model, row.path, b);
          if (guess != null) {
            rec.status = `skipped: one call predicted to take ${guess.toFixed(0)} s from a smaller batch (over ?max_call_s=${CFG.maxCallS})`;
            results.push(rec); done++; render(results);
            continue;
          }
          if (PATH_API[row.path] === 'webgpu' && !B.adapter.available) throw new Error(`no WebGPU adapter: ${B.adapter.reason}`);
          if (!(row.path in PATH_API) || row.path === 'probe') throw new Error(`unknown path \`${row.path}\` (wgsl, cpu, cpu-workers, cpu-threads, ${Object.keys(PEER_API).join(', ')})`);
          if (row.path in PEER_API) await measurePeer(rec, s, z, xRef, scale, (w) => say(row, w));
          else if (row.path === 'cpu-workers') await measureWorkers(rec, s, z, xRef, scale, (w) => say(row, w));
          else if (row.path === 'cpu-threads') await measureThreads(rec, s, z, xRef, scale, (w) => say(row, w));
          else await measurePolicy(rec, s, z, xRef, scale, (w) => say(row, w));
        } catch (e) { rec.status = /^skipped: /.test(errText(e)) ? errText(e) : `failed: ${errText(e)}`; }
        results.push(rec); done++; render(results);
        await yieldNow();
      }
    }
    if (s) { s.ref.free(); if (s.pool) s.pool.free(); }
  }

  B.file = benchFile(results);
  const text = JSON.stringify(B.file, null, 2);
  $('bench-json').textContent = text;
  progress(rows.length, rows.length, `done: ${results.length} records in ${((performance.now() - t0) / 1000).toFixed(1)} s` +
    `, ${results.filter((r) => r.status === 'mismatch').length} mismatch, ${results.filter((r) => r.status.startsWith('failed')).length} failed`);
  $('download').disabled = false;
  $('run').disabled = false;
  B.running = false;
  document.body.dataset.benchDone = '1';
}

function benchFile(results) {
  const a = B.adapter;
  const adapters = [];
  if (a && a.available) {
    const detail = `vendor "${a.vendor}", architecture "${a.architecture}", device "${a.device}", description "${a.description}", isFallbackAdapter ${a.is_fallback_adapter}`;
    adapters.push({
      name: gpuAdapterLabel(), backend: 'webgpu', device_type: a.software ? 'Cpu' : 'Other',
      driver: detail + (softwareNote(a) ? `; ${softwareNote(a)}` : ''),
    });
  }
  return {
    machine: { cpu: 'browser', cores: navigator.hardwareConcurrency || 0, os: navigator.userAgentData?.platform || navigator.platform || '', hostname: B.host },
    adapters,
    versions: {
      nina: B.build.nina, profile: B.build.profile, wasm_simd: B.build.simd, wasm_bindgen: B.buildFile.wasm_bindgen || 'unknown',
      browser: browserName(), timer_resolution_ms: B.timerMs, cross_origin_isolated: !!globalThis.crossOriginIsolated,
      ...(B.ortVersion ? { 'onnxruntime-web': B.ortVersion } : {}),
    },
    date: `unix ${Math.floor(Date.now() / 1000)}`,
    revision: B.buildFile.revision || 'unknown',
    runner: navigator.userAgent,
    // What each runtime downloads, in bytes as served (the models' weights apart).
    downloads: B.downloads,
    results,
  };
}

// ---------------------------------------------------------------------------------------------------
// Table and plot

const f = (v, d) => (Number.isFinite(v) ? v.toFixed(d) : '');

function render(results) {
  const tb = $('results').tBodies[0];
  tb.textContent = '';
  for (const r of results) {
    const row = tb.insertRow(-1);
    const ran = r.status === 'ok' || r.status === 'mismatch';
    const cells = [r.model, r.path, r.api, r.batch, ran ? f(r.setup_ms, 1) : '', ran ? f(r.first_call_ms, 2) : '',
      ran ? f(r.median_ms, 3) : '', ran ? f(r.p10_ms, 3) : '', ran ? f(r.p90_ms, 3) : '', ran ? f(r.per_sample_us, 1) : '',
      ran ? r.runs : '', ran ? `${r.dispatches} / ${r.submissions}` : '', ran ? r.max_abs_diff.toExponential(1) : '', r.status];
    for (const c of cells) row.insertCell(-1).textContent = String(c);
    row.dataset.model = r.model; row.dataset.path = r.path; row.dataset.batch = String(r.batch); row.dataset.status = r.status;
    if (r.status !== 'ok') row.cells[13].className = 'bad';
  }
  plot(results);
}

function plot(results) {
  const rows = results.filter((r) => (r.status === 'ok' || r.status === 'mismatch') && r.median_ms > 0);
  const el = $('plot');
  if (!rows.length) { el.textContent = ''; return; }
  const W = 900, left = 260, right = 70, rh = 18, top = 24, H = top + rows.length * rh + 10;
  const lo = Math.floor(Math.log10(Math.max(1e-3, Math.min(...rows.map((r) => r.p10_ms || r.median_ms))))),
    hi = Math.ceil(Math.log10(Math.max(...rows.map((r) => r.p90_ms || r.median_ms))) + 1e-9);
  const span = Math.max(1, hi - lo);
  const x = (ms) => left + ((Math.log10(Math.max(ms, 10 ** lo)) - lo) / span) * (W - left - right);
  let s = `<svg viewBox="0 0 ${W} ${H}" xmlns="http://www.w3.org/2000/svg" role="img" aria-label="median latency per call, log scale">`;
  for (let e = lo; e <= lo + span; e++) {
    s += `<line x1="${x(10 ** e)}" y1="${top - 6}" x2="${x(10 ** e)}" y2="${H - 6}" stroke="#ddd"/>` +
      `<text x="${x(10 ** e)}" y="${top - 10}" text-anchor="middle">${10 ** e >= 1 ? 10 ** e : (10 ** e).toPrecision(1)} ms</text>`;
  }
  rows.forEach((r, i) => {
    const y = top + i * rh;
    const col = COLORS[r.path] || '#555';
    s += `<text x="${left - 6}" y="${y + 12}" text-anchor="end">${r.model} · ${r.path} · batch ${r.batch}${r.status === 'mismatch' ? ' · MISMATCH' : ''}</text>` +
      `<rect x="${left}" y="${y + 3}" width="${Math.max(1, x(r.median_ms) - left)}" height="${rh - 7}" fill="${col}" opacity="0.85"/>` +
      `<line x1="${x(r.p10_ms)}" y1="${y + rh / 2}" x2="${x(r.p90_ms)}" y2="${y + rh / 2}" stroke="#111"/>` +
      `<text x="${Math.min(W - right - 40, x(r.p90_ms) + 4)}" y="${y + 12}">${r.median_ms.toPrecision(3)}</text>`;
  });
  el.innerHTML = s + '</svg>';
}

function download() {
  const blob = new Blob([JSON.stringify(B.file, null, 2)], { type: 'application/json' });
  const a = document.createElement('a');
  a.href = URL.createObjectURL(blob);
  const who = (B.adapter && B.adapter.available ? adapterName(B.adapter) : 'no-webgpu').replace(/[^A-Za-z0-9]+/g, '-').slice(0, 40);
  a.download = `nina-bench-browser-${who}-${new Date().toISOString().slice(0, 10)}.json`;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 1000);
}

// ---------------------------------------------------------------------------------------------------

async function main() {
  document.body.dataset.benchDone = '0';
  $('seconds').value = String(CFG.seconds);
  $('seconds').addEventListener('change', () => {
    const v = Number($('seconds').value);
    if (v > 0) CFG.seconds = v;
  });
  B.timerMs = timerResolution();
  const [mod, buildFile] = await Promise.all([
    loadNina(),
    fetch('pkg/build-info.json').then((r) => (r.ok ? r.json() : {})).catch(() => ({})),
  ]);
  B.nina = mod;
  B.buildFile = buildFile;
  B.build = mod.buildInfo();
  B.adapter = await mod.webgpuAdapter();
  B.host = `browser (${browserName()})`;
  B.ortVersion = await fetch('ort/VERSION').then((r) => (r.ok ? r.text() : null)).then((t) => (t ? t.trim() : null)).catch(() => null);
  B.downloads = await downloads();
  const mb = (d) => (d ? `${(d.bytes / 1e6).toFixed(2)} MB` : 'not served here');
  $('env-downloads').textContent = Object.entries(B.downloads).map(([k, d]) => `${k}: ${mb(d)}`).join('; ');
  const a = B.adapter;
  $('env-adapter').textContent = a.available
    ? `${adapterName(a)}: vendor "${a.vendor}", architecture "${a.architecture}", device "${a.device}", description "${a.description}", isFallbackAdapter ${a.is_fallback_adapter}`
    : `no WebGPU adapter (${a.reason}): the wgsl rows and the probe fail with that reason`;
  $('env-browser').textContent = `${browserName()}, ${navigator.hardwareConcurrency || '?'} logical cores; ${navigator.userAgent}`;
  $('env-revision').textContent = `${buildFile.revision || 'unknown'} (nina ${B.build.nina}, ${B.build.profile})`;
  $('env-timer').textContent = `performance.now() steps by ${B.timerMs.toPrecision(2)} ms` +
    (globalThis.crossOriginIsolated ? ' (cross-origin isolated)' : ' (not cross-origin isolated: browsers coarsen the timer; web/serve.sh serves the page isolated)');
  const sw = softwareNote(a);
  $('software-warning').hidden = !sw;
  $('software-warning').textContent = sw ? `This is a ${sw}.` : '';
  document.body.dataset.adapterSoftware = sw ? '1' : '0';
  $('run').disabled = false;
  $('run').addEventListener('click', () => { if (!B.running) run().catch(fail); });
  $('download').addEventListener('click', download);
  progress(0, 1, `ready: ${plan().length} records to run`);
  if (CFG.autorun) await run();
}

function fail(e) {
  const msg = errText(e);
  $('bench-error').hidden = false;
  $('bench-error').textContent = msg;
  progress(0, 1, 'failed');
  document.body.dataset.benchDone = 'error';
  B.running = false;
  console.error('nina bench:', e);
}

main().catch(fail);
