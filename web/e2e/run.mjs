// End-to-end test of the nina browser pages (web/www) in headless Debian Chromium via playwright-core.
// It drives the pages the way a person does (clicks, the DOM they show, the data-* attributes they set)
// and calls the real wasm package directly (import('./pkg/nina_web.js') inside the page) for parity; the
// pages carry no test hooks.
//
// It starts no server: serve web/www yourself, e.g.
//     python3 -m http.server 8780 --bind 127.0.0.1 --directory web/www &
//     NINA_WEB_URL=http://127.0.0.1:8780/ node web/e2e/run.mjs
//
// Environment:
//   NINA_WEB_URL       base URL of the served web/www (default http://127.0.0.1:8780/)
//   NINA_WEB_MODEL     model path under www passed as ?model= (default: the page's default,
//                      models/lasa-mlp.safetensors)
//   NINA_PARITY_JSON   JSON file { model, obs, task, z, expected[, expected_log_prob] } from the native
//                      CLI; without it the parity tests are skipped
//   NINA_BIN           the native `nina` binary for the bench merge test (default
//                      ${CARGO_TARGET_DIR:-target}/debug/nina in the repository); missing: that test is
//                      skipped (a failure when CI is set)
//   NINA_E2E_BENCH_SECONDS  bench.html's time budget per record (default 0.3)
//   CHROMIUM           browser binary (default /usr/bin/chromium)
//   NINA_E2E_ALLOW_NO_WEBGPU=1   treat "no adapter even with --enable-unsafe-webgpu" as a skip, not a failure
//   NINA_E2E_TIMEOUT_S per-step timeout in seconds (default 300)
//   NINA_E2E_VERBOSE=1 print every console line of the pages
//
// Launch (a), --enable-unsafe-webgpu: auto on a software adapter binds the CPU path and says why; the
// default view; the table in step with the drawing; the WebGPU and CPU switches; cross-backend agreement;
// parity on both; the binding's rules, a given config and describe(); a 390 x 844 phone; a bad
// ?model=; bench.html?autorun=1 (nina's paths and onnxruntime-web's on the same weights) merged
// with a native `nina bench` file. Launch (b), no flag: the CPU fallback with its reason, the controls,
// the presets. Screenshots and the bench JSON go to web/e2e/artifacts/. Prints "N passed, M failed".

import { chromium } from 'playwright-core';
import { execFileSync } from 'node:child_process';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const HERE = path.dirname(fileURLToPath(import.meta.url));
const REPO = path.resolve(HERE, '..', '..');
const ART = path.join(HERE, 'artifacts');
const BASE = (process.env.NINA_WEB_URL || 'http://127.0.0.1:8780/').replace(/\/?$/, '/');
const MODEL = process.env.NINA_WEB_MODEL || '';
const PARITY_PATH = process.env.NINA_PARITY_JSON || '';
const NINA_BIN = process.env.NINA_BIN || path.resolve(REPO, process.env.CARGO_TARGET_DIR || 'target', 'debug', 'nina');
const BENCH_SECONDS = Number(process.env.NINA_E2E_BENCH_SECONDS || 0.3);
// On a software adapter, bench.html skips (as a row saying so) a record whose one call is predicted to
// take longer than this: SwiftShader's NinA-Transformer at batch 64 takes minutes per call.
const BENCH_MAX_CALL_S = Number(process.env.NINA_E2E_BENCH_MAX_CALL_S || 2);
const CHROMIUM = process.env.CHROMIUM || '/usr/bin/chromium';
const ALLOW_NO_WEBGPU = process.env.NINA_E2E_ALLOW_NO_WEBGPU === '1';
const STEP_MS = 1000 * Number(process.env.NINA_E2E_TIMEOUT_S || 300);
const BASE_FLAGS = ['--no-sandbox', '--disable-quic', '--no-first-run', '--disable-background-networking',
  '--disable-component-update', '--disable-sync'];
const WEBGPU_FLAG = '--enable-unsafe-webgpu';
const PARITY_RTOL = 1e-4;
const SHIPPED = ['models/lasa-mlp.safetensors', 'models/lasa-transformer.safetensors'];
const PAGE_K = 8;                 // the page's default K
const SPLIT_MIN = 0.04;           // a preset's samples must split at least this clearly (rollout.js splitScore;
                                  // the README's example, one bundle, scores 0.02)

const results = [];
const timings = [];
const log = (...a) => console.log(...a);
const T_START = performance.now();

function record(status, name, detail = '') {
  results.push({ status, name, detail });
  const tag = status === 'pass' ? 'PASS' : status === 'fail' ? 'FAIL' : 'SKIP';
  log(`${tag}  ${name}${detail ? ': ' + detail : ''}`);
}

function withTimeout(p, ms, what) {
  let timer;
  return Promise.race([
    p,
    new Promise((_, rej) => { timer = setTimeout(() => rej(new Error(`timed out after ${ms / 1000} s: ${what}`)), ms); }),
  ]).finally(() => clearTimeout(timer));
}

class Skip extends Error {}

async function test(name, fn) {
  const t0 = performance.now();
  try {
    const detail = await withTimeout(Promise.resolve().then(fn), STEP_MS, name);
    record('pass', name, `${detail || ''} [${((performance.now() - t0) / 1000).toFixed(1)} s]`);
    return true;
  } catch (e) {
    if (e instanceof Skip) { record('skip', name, e.message); return null; }
    record('fail', name, (e && e.message) || String(e));
    return false;
  }
}

function assert(cond, msg) {
  if (!cond) throw new Error(msg);
}

function loadParity() {
  if (!PARITY_PATH) return { skip: 'NINA_PARITY_JSON is not set (write one with the native nina CLI to enable parity checks)' };
  let p;
  try {
    p = JSON.parse(fs.readFileSync(PARITY_PATH, 'utf8'));
  } catch (e) {
    return { error: `cannot read NINA_PARITY_JSON=${PARITY_PATH}: ${e.message}` };
  }
  for (const k of ['model', 'obs', 'z', 'expected']) {
    if (p[k] == null) return { error: `${PARITY_PATH}: missing field '${k}'` };
  }
  if (!Array.isArray(p.obs) || !Array.isArray(p.z) || !Array.isArray(p.expected)) {
    return { error: `${PARITY_PATH}: obs, z and expected must be arrays of numbers` };
  }
  if (p.z.length !== p.expected.length) {
    return { error: `${PARITY_PATH}: z has ${p.z.length} values but expected has ${p.expected.length}` };
  }
  p.task = p.task ?? 0;
  return { parity: p };
}

function compare(actual, expected, rtol, what) {
  assert(Array.isArray(actual), `${what}: page returned no array`);
  assert(actual.length === expected.length, `${what}: page returned ${actual.length} values, expected ${expected.length}`);
  let maxAbs = 0, worst = 0, worstAt = -1;
  for (let i = 0; i < expected.length; i++) {
    const d = Math.abs(actual[i] - expected[i]);
    if (!Number.isFinite(actual[i])) throw new Error(`${what}: value ${i} is ${actual[i]}`);
    maxAbs = Math.max(maxAbs, d);
    const ratio = d / (rtol * Math.max(1, Math.abs(expected[i])));
    if (ratio > worst) { worst = ratio; worstAt = i; }
  }
  const msg = `max |a - b| = ${maxAbs.toExponential(2)} over ${expected.length} values` +
    (worstAt >= 0 ? ` (worst at ${worstAt}: ${actual[worstAt]} vs ${expected[worstAt]})` : '');
  assert(worst <= 1, `${what}: exceeds ${rtol} * max(1, |b|): ${msg}`);
  return msg;
}

// ---------------------------------------------------------------------------------------------------
// Browser and page helpers

async function launch(label, webgpu) {
  const dir = fs.mkdtempSync(path.join(os.tmpdir(), `nina-e2e-${label}-`));
  const args = [...BASE_FLAGS, ...(webgpu ? [WEBGPU_FLAG] : [])];
  const t0 = performance.now();
  const ctx = await chromium.launchPersistentContext(dir, {
    executablePath: CHROMIUM, headless: true, args, timeout: 120000,
    viewport: { width: 1280, height: 900 }, deviceScaleFactor: 1,
  });
  const L = { ctx, dir, args, launchMs: performance.now() - t0, offsite: [], watched: [] };
  return L;
}

// A page with its errors, console lines and requests watched.
async function watchedPage(L, name) {
  const page = L.watched.length === 0 && L.ctx.pages()[0] ? L.ctx.pages()[0] : await L.ctx.newPage();
  const W = { name, page, errors: [], consoleLines: [] };
  const origin = new URL(BASE).origin;
  page.on('console', (m) => {
    W.consoleLines.push(`[${m.type()}] ${m.text()}`);
    if (m.type() === 'error') W.errors.push(`console error: ${m.text()}`);
  });
  page.on('pageerror', (e) => W.errors.push(`pageerror: ${e && e.stack ? e.stack : e}`));
  page.on('request', (r) => {
    const u = r.url();
    if (!u.startsWith(origin + '/') && !u.startsWith('data:') && !u.startsWith('blob:')) L.offsite.push(`${name}: ${u}`);
  });
  page.on('crash', () => W.errors.push('page crashed'));
  L.watched.push(W);
  return W;
}

async function close(L) {
  try { await L.ctx.close(); } catch { /* already gone */ }
  fs.rmSync(L.dir, { recursive: true, force: true });
}

// Logs the errors each watched page collected, then closes the browser (the end of a launch).
async function closeReporting(L) {
  for (const W of L.watched) if (W.errors.length) log(`      ${W.name} errors:\n        ${W.errors.join('\n        ')}`);
  await close(L);
}

function pageUrl(extra = {}) {
  const q = new URLSearchParams(MODEL ? { model: MODEL } : {});
  for (const [k, v] of Object.entries(extra)) q.set(k, v);
  const s = q.toString();
  return BASE + 'index.html' + (s ? `?${s}` : '');
}

// Waits for body[data-state] to leave 'loading'; throws what the page says when it failed.
async function waitReady(page) {
  await page.waitForFunction(() => ['ready', 'failed'].includes(document.body.dataset.state), null, { timeout: STEP_MS });
  const st = await page.evaluate(() => ({
    state: document.body.dataset.state, backend: document.body.dataset.backend,
    desc: document.getElementById('backend-desc').textContent.trim(),
    error: [document.getElementById('error'), document.getElementById('model-error-text')].map((e) => e.textContent.trim()).filter(Boolean).join(' / '),
    load: document.getElementById('load-text').textContent.trim(),
  }));
  if (st.state !== 'ready') throw new Error(`page failed: ${st.error || st.load}`);
  return st;
}

async function openPage(L, W, label, extra) {
  const t0 = performance.now();
  await W.page.goto(pageUrl(extra), { waitUntil: 'load', timeout: 120000 });
  const st = await waitReady(W.page);
  timings.push(`${label}: launch ${L.launchMs.toFixed(0)} ms, ready ${(performance.now() - t0).toFixed(0)} ms after navigation, backend ${st.backend}`);
  return st;
}

// Clicks the page's backend radio for choice ('webgpu' or 'cpu') and waits until the page is ready on it.
async function switchBackend(page, choice) {
  await page.click(`#backend-${choice}`);
  await page.waitForFunction((c) => document.body.dataset.state === 'ready' && document.body.dataset.backendChoice === c, choice, { timeout: STEP_MS });
  return waitReady(page);
}

// What the page shows about the rollout on screen, once it is drawn to the end.
async function drawnRollout(page) {
  await page.waitForFunction(() => document.body.dataset.rolloutDone === '1', null, { timeout: STEP_MS });
  return readRollout(page);
}

function readRollout(page) {
  return page.evaluate(() => {
    const c = document.getElementById('rollout-caption');
    const rows = [...document.querySelectorAll('#samples tbody tr')].map((r) => ({
      chunks: Number(r.dataset.chunks), status: r.dataset.status, logpFirst: Number(r.dataset.logpFirst),
      logpMean: Number(r.dataset.logpMean), end: (r.dataset.end || '').split(',').map(Number), text: r.innerText,
    }));
    return { caption: { ...c.dataset, text: c.textContent }, rows, latency: document.getElementById('latency').textContent,
      backend: document.body.dataset.backend };
  });
}

function checkRows(r, k) {
  assert(r.rows.length === k, `samples table has ${r.rows.length} rows, expected ${k}`);
  for (const [i, row] of r.rows.entries()) {
    assert(row.chunks >= 1, `sample ${i + 1}: ${row.chunks} chunks`);
    assert(row.status && row.status !== 'running', `sample ${i + 1}: status ${row.status} after the drawing ended`);
    assert(row.status !== 'non-finite', `sample ${i + 1} went non-finite`);
    assert(Number.isFinite(row.logpFirst) && Number.isFinite(row.logpMean), `sample ${i + 1}: log p ${row.logpFirst} / ${row.logpMean}`);
    assert(row.end.length === 2 && row.end.every(Number.isFinite), `sample ${i + 1}: end ${row.end}`);
  }
  const counts = {};
  for (const row of r.rows) counts[row.status] = (counts[row.status] || 0) + 1;
  const ch = r.rows.map((x) => x.chunks);
  return `${k} samples, chunks ${Math.min(...ch)}..${Math.max(...ch)}, status ${JSON.stringify(counts)}`;
}

// Runs fn(nina, arg) inside the page with the real package imported (the same module instance the page
// uses). fn must be self-contained.
function withPackage(page, fn, arg) {
  return page.evaluate(`(async () => {
    const nina = await import('./pkg/nina_web.js');
    await nina.default();
    return await (${fn.toString()})(nina, ${JSON.stringify(arg ?? null)});
  })()`);
}

async function parityOn(page, P, backend, wantPath) {
  if (P.skip) throw new Skip(P.skip);
  if (P.error) throw new Error(P.error);
  const p = P.parity;
  const r = await withPackage(page, async (nina, a) => {
    const bytes = new Uint8Array(await (await fetch(a.model)).arrayBuffer());
    const pol = await nina.NinaPolicy.load(bytes, a.backend);
    try {
      const o = await pol.sampleWithNoise(Float32Array.from(a.obs), a.task, Float32Array.from(a.z), false);
      return { actions: Array.from(o.actions), logProb: Array.from(o.logProb), path: pol.backendInfo().path };
    } finally { pol.free(); }
  }, { model: p.model, backend, obs: p.obs, task: p.task, z: p.z });
  assert(r.path === wantPath, `ran on path ${r.path}, wanted ${wantPath}`);
  let msg = compare(r.actions, p.expected, PARITY_RTOL, `actions on ${wantPath}`);
  if (Array.isArray(p.expected_log_prob)) {
    msg += '; logProb ' + compare(r.logProb, p.expected_log_prob, 1e-3, `logProb on ${wantPath}`);
  }
  return `${p.model}, task ${p.task}: ${msg}`;
}

function noErrors(W, allow = []) {
  if (process.env.NINA_E2E_VERBOSE === '1') for (const l of W.consoleLines) log(`      ${W.name} console ${l}`);
  const errs = W.errors.filter((e) => !allow.some((re) => re.test(e)));
  assert(errs.length === 0, `${errs.length} error(s):\n    ${errs.join('\n    ')}`);
  return `${W.consoleLines.length} console line(s)${allow.length ? '' : ', none an error'}`;
}

function noOffsite(L) {
  assert(L.offsite.length === 0, `requests outside ${BASE}: ${L.offsite.join(', ')}`);
  return `every request of ${L.watched.length} page(s) went to the local server`;
}

async function screenshot(page, name, fullPage = true) {
  fs.mkdirSync(ART, { recursive: true });
  const p = path.join(ART, name);
  await page.screenshot({ path: p, fullPage });
  log(`      screenshot ${p}`);
  return p;
}

// The adapter as the browser reports it (read here, independently of the package).
function adapterOf(page) {
  return page.evaluate(async () => {
    if (!navigator.gpu) return null;
    const a = await navigator.gpu.requestAdapter();
    if (!a) return null;
    const i = a.info || {};
    return { vendor: i.vendor, architecture: i.architecture, device: i.device, description: i.description,
      isFallbackAdapter: !!(a.isFallbackAdapter || i.isFallbackAdapter) };
  });
}

const isSoftware = (a) => a && (a.isFallbackAdapter || /swiftshader|llvmpipe|lavapipe|software/i.test(JSON.stringify(a)));

// ---------------------------------------------------------------------------------------------------
// Launch (a): WebGPU offered (SwiftShader in CI)

async function launchWebGPU(P) {
  const L = await launch('webgpu', true);
  log(`\n== launch (a): ${L.args.join(' ')}`);
  const M = await watchedPage(L, 'demo');
  const page = M.page;
  try {
    const { ready, adapter } = await openDemoAuto(L, M);
    if (!ready) return;
    await defaultViewAndDrawing(page);
    const rWgsl = await webgpuSwitch(page, P, adapter);
    await cpuSwitch(page, P, rWgsl);
    await bindingRules(page, adapter);
    await bindingConfigAndDescribe(page);
    await relaxedBuild(page);
    await cardLink(page);
    await phoneLayout(page);
    await test('(a) no page errors or console errors on the demo', () => noErrors(M));
    await badModel(L);
    await benchTest(L, adapter);
    await test('(a) no requests outside the local server', () => noOffsite(L));
  } finally {
    await closeReporting(L);
  }
}

// The demo loads and binds a backend; auto does not bind a software adapter and says why. Returns { ready, adapter }.
async function openDemoAuto(L, M) {
  const page = M.page;
  const ready = await test('(a) the page loads and binds a backend', async () => {
    const st = await openPage(L, M, '(a) --enable-unsafe-webgpu');
    assert(['wgsl', 'cpu'].includes(st.backend), `body[data-backend] = ${st.backend}`);
    assert(st.desc.length > 10, `empty backend line: "${st.desc}"`);
    return `${st.backend}: ${st.desc}`;
  });
  if (!ready) return { ready, adapter: null };
  const adapter = await adapterOf(page);
  log(`      adapter offered: ${adapter ? JSON.stringify(adapter) : 'none'}`);
  await test('(a) auto does not choose a software adapter: the wasm CPU path, and the backend line says why', async () => {
    if (!adapter) {
      if (ALLOW_NO_WEBGPU) throw new Skip('no adapter offered even with --enable-unsafe-webgpu');
      throw new Error('no WebGPU adapter even with --enable-unsafe-webgpu (set NINA_E2E_ALLOW_NO_WEBGPU=1 on hosts without Vulkan/SwiftShader)');
    }
    const st = await page.evaluate(() => ({ backend: document.body.dataset.backend, choice: document.body.dataset.backendChoice,
      desc: document.getElementById('backend-desc').textContent, fallback: document.getElementById('fallback').hidden ? null : document.getElementById('fallback').textContent,
      auto: document.getElementById('backend-auto').checked }));
    assert(st.choice === 'auto' && st.auto, `the page did not start on auto: choice ${st.choice}, radio ${st.auto}`);
    if (!isSoftware(adapter)) {
      assert(/auto timed/.test(st.desc + (st.fallback || '')), `hardware adapter: auto should say what it timed: "${st.desc}"`);
      throw new Skip(`hardware adapter (${JSON.stringify(adapter)}): auto kept ${st.backend}: ${st.desc}`);
    }
    assert(st.backend === 'cpu', `auto bound ${st.backend} on a software adapter: ${st.desc}`);
    assert(/not chosen automatically/.test(st.desc), `the backend line does not say why: "${st.desc}"`);
    if (/swiftshader/i.test(JSON.stringify(adapter))) assert(/swiftshader/i.test(st.desc), `the backend line does not name SwiftShader: "${st.desc}"`);
    assert(st.fallback === null, `the reason is shown twice (backend line and #fallback): ${st.fallback}`);
    return st.desc;
  });
  return { ready, adapter };
}

// The default view (the README's example, K = 8) and the samples table keeping step with the drawing.
async function defaultViewAndDrawing(page) {
  await test('(a) the default view: the README\'s example (shape 13 from (0.5, -0.3)), K = 8, drawn to the end', async () => {
    const r = await drawnRollout(page);
    if (!MODEL) {
      assert(r.caption.task === '13' && r.caption.start === '0.5,-0.3', `default rollout: task ${r.caption.task} from ${r.caption.start}`);
    }
    assert(r.caption.k === String(PAGE_K), `default K ${r.caption.k}`);
    assert(/K = 8 samples/.test(r.latency) && /per sample\b/.test(r.latency) && /1 sample/.test(r.latency),
      `latency line does not say per call and per sample with K: "${r.latency}"`);
    return `${checkRows(r, PAGE_K)}; latency "${r.latency}"`;
  });
  await test('(a) the samples table follows the drawing (no final figure before the last step is drawn)', async () => {
    const obs = await page.evaluate(() => new Promise((resolve) => {
      const snaps = [];
      const table = () => [...document.querySelectorAll('#samples tbody tr')].map((r) => r.innerText).join('\n');
      let t0 = null;
      const tick = (now) => {
        if (t0 == null) t0 = now;
        snaps.push({ t: now - t0, table: table(), done: document.body.dataset.rolloutDone === '1' });
        if (snaps[snaps.length - 1].done || now - t0 > 60000) resolve(snaps);
        else requestAnimationFrame(tick);
      };
      document.getElementById('resample').click();
      requestAnimationFrame(tick);
    }));
    const last = obs[obs.length - 1];
    assert(last.done, 'the rollout was not drawn to the end within 60 s');
    const firstFinal = obs.findIndex((s) => s.table === last.table);
    const lead = last.t - obs[firstFinal].t;
    const distinct = new Set(obs.map((s) => s.table)).size;
    assert(lead <= 250, `the table showed its final figures ${lead.toFixed(0)} ms before the drawing ended`);
    assert(distinct >= 4, `the table changed only ${distinct} times while the paths were drawn`);
    return `${obs.length} frames over ${(last.t / 1000).toFixed(2)} s, ${distinct} distinct tables, final table ${lead.toFixed(0)} ms before the end`;
  });
  await screenshot(page, 'desktop.png');
}

// The WebGPU switch binds the fused kernels and names the adapter, and parity on WebGPU; returns the rollout it drew.
async function webgpuSwitch(page, P, adapter) {
  let rWgsl = null;
  if (adapter != null) {
    await test('(a) the page\'s WebGPU switch binds the fused kernels and names the adapter', async () => {
      const st = await switchBackend(page, 'webgpu');
      assert(st.backend === 'wgsl', `after the switch: ${st.backend} (${st.desc} ${st.error})`);
      assert(await page.isChecked('#backend-webgpu'), 'WebGPU radio not checked');
      assert(await page.isHidden('#fallback'), 'a fallback reason is shown on the chosen WebGPU path');
      const names = [adapter.description, adapter.device, adapter.architecture, adapter.vendor].filter(Boolean);
      assert(!/not exposed/.test(st.desc), `backend line: "${st.desc}"`);
      if (names.length) assert(names.some((n) => st.desc.includes(n)), `the backend line does not name the adapter (${names.join(' / ')}): "${st.desc}"`);
      rWgsl = await drawnRollout(page);
      assert(rWgsl.caption.backend === 'wgsl', `rollout ran on ${rWgsl.caption.backend}`);
      return `${st.desc}; ${checkRows(rWgsl, PAGE_K)}`;
    });
    await screenshot(page, 'webgpu.png');
    await test('(a) parity with the native CLI on WebGPU (clamp=false)', () => parityOn(page, P, 'webgpu', 'wgsl'));
  } else {
    for (const n of ['(a) the page\'s WebGPU switch binds the fused kernels and names the adapter', '(a) parity with the native CLI on WebGPU (clamp=false)']) {
      record(ALLOW_NO_WEBGPU ? 'skip' : 'fail', n, 'no WebGPU adapter');
    }
  }
  return rWgsl;
}

// The CPU switch binds the CPU path; its rollout and the package agree with WebGPU's; parity on CPU.
async function cpuSwitch(page, P, rWgsl) {
  let rCpu = null;
  await test('(a) the page\'s CPU switch binds the CPU path', async () => {
    const st = await switchBackend(page, 'cpu');
    assert(st.backend === 'cpu', `after the switch: ${st.backend}`);
    assert(await page.isChecked('#backend-cpu'), 'CPU radio not checked');
    assert(await page.isHidden('#fallback'), 'a fallback reason is shown for an explicit CPU choice');
    assert(/CPU path in wasm \(chosen\)/.test(st.desc), `backend line: "${st.desc}"`);
    rCpu = await drawnRollout(page);
    assert(rCpu.caption.backend === 'cpu', `rollout ran on ${rCpu.caption.backend}`);
    return `${st.desc}; ${checkRows(rCpu, PAGE_K)}`;
  });
  if (rWgsl && rCpu) {
    await test('(a) the page\'s WebGPU and CPU rollouts agree (same start and seed: first-chunk log p)', async () => {
      for (const k of ['task', 'start', 'seed', 'k', 'temperature']) assert(rWgsl.caption[k] === rCpu.caption[k], `${k}: ${rWgsl.caption[k]} vs ${rCpu.caption[k]}`);
      return compare(rWgsl.rows.map((r) => r.logpFirst), rCpu.rows.map((r) => r.logpFirst), 1e-3, 'first-chunk log p, wgsl vs cpu');
    });
    await test('(a) the package on WebGPU and on CPU agrees (sample(), same seed, 8 samples)', async () => {
      const r = await withPackage(page, async (nina, a) => {
        const bytes = new Uint8Array(await (await fetch(a.model)).arrayBuffer());
        const out = {};
        for (const b of ['webgpu', 'cpu']) {
          const p = await nina.NinaPolicy.load(bytes, b);
          try {
            const o = await p.sample(Float32Array.from([0.5, -0.3]), 13, 8, 1.0, 7);
            out[b] = { actions: Array.from(o.actions), logProb: Array.from(o.logProb), path: p.backendInfo().path };
          } finally { p.free(); }
        }
        return out;
      }, { model: MODEL || SHIPPED[0] });
      assert(r.webgpu.path === 'wgsl' && r.cpu.path === 'cpu', `paths ${r.webgpu.path} / ${r.cpu.path}`);
      return `actions ${compare(r.webgpu.actions, r.cpu.actions, 1e-4, 'actions')}; logProb ${compare(r.webgpu.logProb, r.cpu.logProb, 1e-3, 'logProb')}`;
    });
  }
  await test('(a) parity with the native CLI on CPU (clamp=false)', () => parityOn(page, P, 'cpu', 'cpu'));
}

// The binding's rules: seed range, one call at a time on WebGPU, presets, withBackend.
async function bindingRules(page, adapter) {
  await test('(a) the binding\'s rules: seeds, one call at a time, presets, withBackend', async () => {
    const r = await withPackage(page, async (nina, a) => {
      const out = {};
      const bytes = new Uint8Array(await (await fetch(a.model)).arrayBuffer());
      const cpu = await nina.NinaPolicy.load(bytes, 'cpu');
      const obs = Float32Array.from([0.5, -0.3]);
      const msg = async (f) => { try { await f(); return null; } catch (e) { return String(e.message || e); } };
      out.maxSeed = await msg(() => cpu.sample(obs, 13, 1, 1, 2 ** 53 - 1));
      out.badSeeds = [];
      for (const s of [-1, 0.5, 2 ** 53, NaN]) out.badSeeds.push([String(s), await msg(() => cpu.sample(obs, 13, 1, 1, s))]);
      out.badBackend = await msg(() => nina.NinaPolicy.load(bytes, 'burn-wgpu'));
      const again = await cpu.withBackend(a.gpu ? 'webgpu' : 'cpu');
      const x = await cpu.sample(obs, 13, 2, 1, 3), y = await again.sample(obs, 13, 2, 1, 3);
      out.withBackend = { path: again.backendInfo().path, diff: Math.max(...Array.from(x.actions, (v, i) => Math.abs(v - y.actions[i]))) };
      if (a.gpu) {
        const [p1, p2] = await Promise.allSettled([again.sample(obs, 13, 4, 1, 1), again.sample(obs, 13, 4, 1, 2)]);
        out.concurrent = [p1.status, p2.status, p2.reason ? String(p2.reason.message) : null];
      }
      again.free(); cpu.free();
      const pre = await nina.NinaPolicy.preset('nina-mlp', 0, 'cpu');
      const cfg = pre.config();
      const h = new Float32Array(cfg.vlm_dim).fill(0.1);
      const s = await pre.sample(h, 0, 2, 1, 0);
      out.preset = { n_layers: cfg.n_layers, vlm_dim: cfg.vlm_dim, T: cfg.act_window_size, D: cfg.action_dim, values: s.actions.length,
        info: pre.modelInfo(), encoder: pre.encoder() };
      pre.free();
      out.badPreset = await msg(() => nina.NinaPolicy.preset('nina-huge', 0, 'cpu'));
      return out;
    }, { model: MODEL || SHIPPED[0], gpu: adapter != null });
    assert(r.maxSeed === null, `seed 2^53 - 1 refused: ${r.maxSeed}`);
    for (const [s, m] of r.badSeeds) assert(m && /seed/.test(m), `seed ${s}: ${m === null ? 'accepted' : m}`);
    assert(r.badBackend && /not in the browser build/.test(r.badBackend), `backend burn-wgpu: ${r.badBackend}`);
    assert(r.withBackend.diff <= 1e-4, `withBackend(${r.withBackend.path}) differs by ${r.withBackend.diff}`);
    if (r.concurrent) {
      assert(r.concurrent[0] === 'fulfilled' && r.concurrent[1] === 'rejected' && /busy/.test(r.concurrent[2]),
        `two calls at once on one WebGPU policy: ${JSON.stringify(r.concurrent)}`);
    }
    const p = r.preset;
    assert(p.n_layers === 28 && p.vlm_dim === 1024 && p.T === 10 && p.D === 7 && p.values === 2 * 70 && p.encoder === null,
      `preset nina-mlp: ${JSON.stringify(p)}`);
    assert(p.info.params > 2e6 && /seeded random weights \(seed 0\)/.test(p.info.source), `preset info ${JSON.stringify(p.info)}`);
    assert(r.badPreset && /unknown preset/.test(r.badPreset), `preset nina-huge: ${r.badPreset}`);
    return `bad seeds refused (${r.badSeeds.map((b) => b[0]).join(', ')}); ${r.concurrent ? 'a second call in flight refused as busy; ' : ''}` +
      `withBackend(${r.withBackend.path}) max diff ${r.withBackend.diff.toExponential(1)}; preset nina-mlp ${p.info.params} parameters`;
  });
}

// load(bytes, backend, config) takes a checkpoint's config as the CLI's --config does, and describe()
// is the runtime's one description, which the getters agree with.
async function bindingConfigAndDescribe(page) {
  await test('(a) the binding loads with a given config and describes itself as the runtime does', async () => {
    const r = await withPackage(page, async (nina, a) => {
      const bytes = new Uint8Array(await (await fetch(a.model)).arrayBuffer());
      const msg = async (f) => { try { await f(); return null; } catch (e) { return String(e.message || e); } };
      const p0 = await nina.NinaPolicy.load(bytes, 'cpu');
      const cfg = p0.config();
      const p1 = await nina.NinaPolicy.load(bytes, 'cpu', JSON.stringify(cfg));
      const obs = Float32Array.from([0.5, -0.3]);
      const x = await p0.sample(obs, 13, 3, 1, 5), y = await p1.sample(obs, 13, 3, 1, 5);
      const out = { diff: Math.max(...Array.from(x.actions, (v, i) => Math.abs(v - y.actions[i]))), d: p0.describe(),
        info: p0.modelInfo(), cfg, enc: p0.encoder(), card: p0.modelCard() };
      out.badJson = await msg(() => nina.NinaPolicy.load(bytes, 'cpu', '{"backbone": '));
      out.badField = await msg(() => nina.NinaPolicy.load(bytes, 'cpu', JSON.stringify({ ...cfg, backbone: 'lstm' })));
      p0.free(); p1.free();
      return out;
    }, { model: MODEL || SHIPPED[0] });
    assert(r.diff === 0, `the same file with its own config given samples differently (max diff ${r.diff})`);
    assert(r.badJson && /config/i.test(r.badJson), `malformed config JSON: ${r.badJson}`);
    assert(r.badField && /backbone/.test(r.badField), `backbone lstm: ${r.badField}`);
    const d = r.d;
    for (const k of ['kind', 'params', 'trainable_params', 'encoder_params', 'format', 'tensors', 'unused_tensors', 'action_stats', 'model_card', 'source', 'config', 'encoder']) {
      assert(k in d, `describe() has no ${k}: ${Object.keys(d)}`);
    }
    assert(d.kind === 'nina' && d.params === r.info.params && d.source === r.info.source, `describe() ${JSON.stringify({ kind: d.kind, params: d.params })} vs modelInfo() ${JSON.stringify(r.info)}`);
    assert(JSON.stringify(d.config) === JSON.stringify(r.cfg) && JSON.stringify(d.encoder) === JSON.stringify(r.enc) &&
      JSON.stringify(d.model_card) === JSON.stringify(r.card), 'config() / encoder() / modelCard() differ from describe()');
    return `config given: same samples; malformed and bad configs refused ("${r.badField.slice(0, 80)}"); describe(): ${d.kind}, ${d.params} params, ${d.format}`;
  });
}

// web/www/nina.js picks the relaxed-SIMD build where the browser validates it (Chromium does), and that
// build (fused multiply-adds in the GEMM tiles) agrees with the simd128 one, the parity tests' package.
async function relaxedBuild(page) {
  await test('(a) the relaxed-SIMD build is the one this Chromium runs, and it agrees with the simd128 build', async () => {
    const r = await page.evaluate(async (a) => {
      const loader = await import('./nina.js');
      const load = async (d) => { const m = await import(`./${d}/nina_web.js`); await m.default(); return m; };
      const base = await load('pkg'), relaxed = await load('pkg-relaxed');
      const out = { picked: loader.PKG, validates: loader.RELAXED_SIMD, simd: [base.buildInfo().simd, relaxed.buildInfo().simd], cases: [] };
      const bytes = new Uint8Array(await (await fetch(a.model)).arrayBuffer());
      const cases = [
        ['lasa', (m) => m.NinaPolicy.load(bytes, 'cpu'), Float32Array.from([0.5, -0.3]), 13],
        ['nina-mlp', (m) => m.NinaPolicy.preset('nina-mlp', 0, 'cpu'), new Float32Array(1024).fill(0.05), 0],
      ];
      for (const [name, make, obs, task] of cases) {
        const p = await make(base), q = await make(relaxed);
        // 16 samples: the 4-row GEMM tiles (the ones relaxed SIMD changes) run.
        const x = await p.sample(obs, task, 16, 1, 3), y = await q.sample(obs, task, 16, 1, 3);
        const d = (u, v) => Math.max(...Array.from(u, (e, i) => Math.abs(e - v[i])));
        out.cases.push({ name, actions: d(x.actions, y.actions), logProb: d(x.logProb, y.logProb),
          scale: Math.max(...Array.from(x.logProb, Math.abs)) });
        p.free(); q.free();
      }
      return out;
    }, { model: MODEL || SHIPPED[0] });
    assert(r.simd[0] === 'simd128' && r.simd[1] === 'relaxed-simd', `buildInfo().simd of pkg / pkg-relaxed: ${r.simd}`);
    assert(r.validates && r.picked === 'pkg-relaxed', `this Chromium has relaxed SIMD, but nina.js picked ${r.picked} (validates: ${r.validates})`);
    for (const c of r.cases) {
      assert(c.actions <= 1e-4 && c.logProb <= 1e-4 * Math.max(1, c.scale), `${c.name}: relaxed vs simd128 differ: actions ${c.actions}, log p ${c.logProb}`);
    }
    return `nina.js picked ${r.picked}; relaxed vs simd128: ` + r.cases.map((c) => `${c.name} actions ${c.actions.toExponential(1)}, log p ${c.logProb.toExponential(1)}`).join('; ');
  });
}

// The model card link points at the card beside the model, and it is served.
async function cardLink(page) {
  await test('(a) the model card link is the card beside the model', async () => {
    const href = await page.getAttribute('#card-link', 'href');
    const want = (MODEL || SHIPPED[0]).replace(/\.safetensors$/, '.md');
    assert(href === want, `card link ${href}, expected ${want}`);
    if (!fs.existsSync(path.join(REPO, want))) throw new Skip(`${want} is not in the repository yet; the link is ${href}`);
    const status = await page.evaluate(async (u) => (await fetch(u, { method: 'HEAD' })).status, href);
    assert(status === 200, `GET ${href}: HTTP ${status}`);
    return `${href}: HTTP 200`;
  });
}

// At 390 x 844 (a phone) nothing reaches past the right edge.
async function phoneLayout(page) {
  await test('(a) at 390 x 844 (a phone) the page fits: no horizontal scroll', async () => {
    await page.setViewportSize({ width: 390, height: 844 });
    await page.reload({ waitUntil: 'load' });
    await waitReady(page);
    await drawnRollout(page);
    const m = await page.evaluate(() => {
      const right = (sel) => Math.round(document.querySelector(sel).getBoundingClientRect().right);
      return { scroll: document.documentElement.scrollWidth, canvas: right('#canvas'), controls: right('#controls'),
        table: right('.table-wrap'), legend: right('.legend'), presets: right('#presets') };
    });
    await screenshot(page, 'phone.png');
    assert(m.scroll <= 390, `document.documentElement.scrollWidth = ${m.scroll} > 390`);
    for (const [k, v] of Object.entries(m)) assert(v <= 390, `${k} reaches x = ${v} > 390`);
    await page.setViewportSize({ width: 1280, height: 900 });
    return `scrollWidth ${m.scroll}; right edges ${JSON.stringify(m)}`;
  });
}

// A bad ?model=: the shipped models are listed, no control is left that looks alive, and no other errors.
async function badModel(L) {
  const B = await watchedPage(L, 'bad-model');
  await test('(a) a bad ?model= lists the shipped models and leaves no live-looking controls', async () => {
    const out = [];
    for (const [bad, why] of [['models/nope.safetensors', /404/], ['models/mt10-mlp.safetensors', /not a LASA policy/]]) {
      await B.page.goto(BASE + `index.html?model=${encodeURIComponent(bad)}`, { waitUntil: 'load' });
      await B.page.waitForFunction(() => ['ready', 'failed'].includes(document.body.dataset.state), null, { timeout: STEP_MS });
      const st = await B.page.evaluate(() => ({
        state: document.body.dataset.state, text: document.getElementById('model-error').innerText,
        message: document.getElementById('model-error-text').textContent,
        links: [...document.querySelectorAll('#model-choices a')].map((a) => a.getAttribute('href')),
        visible: ['#shape', '#canvas', '#backend-cpu', '#resample', '#samples'].filter((s) => {
          const e = document.querySelector(s); return e && e.getClientRects().length > 0;
        }),
      }));
      assert(st.state === 'failed', `${bad}: state ${st.state}`);
      assert(why.test(st.text), `${bad}: the message does not say why (${why}): "${st.text}"`);
      for (const m of SHIPPED) assert(st.links.some((l) => l.includes(`model=${encodeURIComponent(m)}`)), `${bad}: no link to ${m}: ${st.links}`);
      assert(st.visible.length === 0, `${bad}: controls still shown: ${st.visible.join(', ')}`);
      out.push(`${bad}: "${st.message}"`);
    }
    return out.join('; ');
  });
  await test('(a) no page errors on the bad-model pages (the 404 is the only console error)', () => noErrors(B, [/404|Failed to load resource/]));
}

// ---------------------------------------------------------------------------------------------------
// bench.html?autorun=1, its JSON, and `nina bench --merge` with a native file

const BENCH_MODELS = ['nina-mlp', 'nina-transformer', 'lasa-mlp', 'lasa-transformer'];
// bench.html's peers: onnxruntime-web's wasm and WebGPU providers.
const PEERS = ['onnxruntime-web-wasm', 'onnxruntime-web-webgpu'];

async function benchTest(L, adapter) {
  const W = await watchedPage(L, 'bench');
  const jsonPath = path.join(ART, 'bench-page.json');
  const file = await benchAutorun(W, adapter, jsonPath);
  await benchSoftwareFlag(W, adapter, file);
  await benchMerge(adapter, file, jsonPath);
  await test('(a) no page errors or console errors on bench.html', () => noErrors(W));
}

// bench.html?autorun=1 finishes, and its JSON has every record with sane fields; returns that JSON (null if none).
async function benchAutorun(W, adapter, jsonPath) {
  let file = null;
  await test('(a) bench.html?autorun=1 finishes with every record present and checked', async () => {
    const t0 = performance.now();
    const q = `autorun=1&seconds=${BENCH_SECONDS}` + (isSoftware(adapter) ? `&max_call_s=${BENCH_MAX_CALL_S}` : '');
    await W.page.goto(BASE + `bench.html?${q}`, { waitUntil: 'load' });
    await W.page.waitForFunction(() => ['1', 'error'].includes(document.body.dataset.benchDone), null, { timeout: STEP_MS, polling: 250 });
    const st = await W.page.evaluate(() => ({ done: document.body.dataset.benchDone, error: document.getElementById('bench-error').textContent,
      json: document.getElementById('bench-json').textContent, ua: navigator.userAgent, rows: document.querySelectorAll('#results tbody tr').length,
      plotBars: document.querySelectorAll('#plot svg rect').length, warning: document.getElementById('software-warning').hidden ? null : document.getElementById('software-warning').textContent,
      progress: document.getElementById('progress-text').textContent }));
    timings.push(`(a) bench.html?${q}: ${((performance.now() - t0) / 1000).toFixed(1)} s (${st.progress})`);
    assert(st.done === '1', `bench failed: ${st.error}`);
    file = JSON.parse(st.json);
    fs.mkdirSync(ART, { recursive: true });
    fs.writeFileSync(jsonPath, JSON.stringify(file, null, 2));
    log(`      bench JSON ${jsonPath}`);
    await screenshot(W.page, 'bench.png');
    for (const k of ['cpu', 'cores', 'os', 'hostname']) assert(k in file.machine, `machine.${k} missing`);
    assert(file.machine.cpu === 'browser' && Number.isInteger(file.machine.cores) && file.machine.cores > 0, `machine ${JSON.stringify(file.machine)}`);
    assert(file.runner === st.ua, `runner ${file.runner} is not the user agent`);
    assert(typeof file.date === 'string' && /^unix \d+$/.test(file.date), `date ${file.date}`);
    assert(typeof file.revision === 'string' && file.revision && file.revision !== 'unknown', `revision ${file.revision} (web/build.sh writes pkg/build-info.json)`);
    assert(file.versions && file.versions.nina && file.versions.profile, `versions ${JSON.stringify(file.versions)}`);
    const want = [];
    if (adapter) for (const b of [1, 64]) want.push(['bare-round-trip', 'probe', b]);
    // nina's paths, then onnxruntime-web's providers on the same weights (web/peers.sh serves them).
    // cpu-workers: the CPU path on the browser's cores in Web Workers (where it has more than one).
    const workers = file.machine.cores > 1 ? ['cpu-workers'] : [];
    // cpu-threads: the threads build (pkg-threads/) with one helper worker on shared memory; where
    // web/build.sh could not build it (no pinned nightly), its rows must say skipped, naming why.
    const threadsBuilt = fs.existsSync(path.join(REPO, 'web/www/pkg-threads/nina_web_bg.wasm'));
    const paths = adapter ? ['wgsl', 'cpu', ...workers, 'cpu-threads', ...PEERS] : ['cpu', ...workers, 'cpu-threads', PEERS[0]];
    for (const m of BENCH_MODELS) for (const b of [1, 64]) for (const p of paths) want.push([m, p, b]);
    const api = { wgsl: 'webgpu', cpu: 'wasm32', 'cpu-workers': 'wasm32', 'cpu-threads': 'wasm32', probe: 'webgpu', 'onnxruntime-web-wasm': 'wasm32', 'onnxruntime-web-webgpu': 'webgpu' };
    const bad = [], skipped = [];
    for (const [m, p, b] of want) {
      const rs = file.results.filter((r) => r.model === m && r.path === p && r.batch === b);
      const id = `${m} ${p} batch ${b}`;
      if (rs.length !== 1) { bad.push(`${id}: ${rs.length} records`); continue; }
      const r = rs[0];
      const fields = ['adapter', 'api', 'machine', 'setup_ms', 'first_call_ms', 'median_ms', 'p10_ms', 'p90_ms', 'per_sample_us', 'runs',
        'dispatches', 'submissions', 'max_abs_diff', 'status', 'samples_ms', 'reference'];
      const missing = fields.filter((f) => !(f in r));
      if (missing.length) { bad.push(`${id}: no ${missing.join(', ')}`); continue; }
      if (r.api !== api[p]) bad.push(`${id}: api ${r.api}`);
      if (r.reference !== 'wasm32 cpu') bad.push(`${id}: reference ${r.reference}`);
      if (typeof r.max_abs_diff !== 'number' || !Number.isFinite(r.max_abs_diff)) bad.push(`${id}: max_abs_diff ${r.max_abs_diff}`);
      if (/^skipped: one call predicted/.test(r.status) && isSoftware(adapter) && api[p] === 'webgpu' && b > 1) { skipped.push(id); continue; }
      if (p === 'cpu-threads' && !threadsBuilt && /^skipped: could not import \.\/pkg-threads\//.test(r.status)) { skipped.push(id); continue; }
      if (r.status !== 'ok') { bad.push(`${id}: status ${r.status} (max |diff| ${r.max_abs_diff})`); continue; }
      // The helper computes whole output columns with the same tiles: the same bits as one thread.
      if (p === 'cpu-threads' && r.max_abs_diff !== 0) bad.push(`${id}: differs from the one-thread CPU path by ${r.max_abs_diff}`);
      if (p === 'cpu-threads' && !(r.threads === 2 && /threads/.test(r.adapter))) bad.push(`${id}: threads ${r.threads}, adapter ${r.adapter}`);
      if (!(r.runs >= 3 && r.samples_ms.length === r.runs && r.samples_ms.every((v) => Number.isFinite(v) && v >= 0))) bad.push(`${id}: ${r.runs} runs, ${r.samples_ms.length} samples`);
      if (!(r.p10_ms <= r.median_ms && r.median_ms <= r.p90_ms)) bad.push(`${id}: p10 ${r.p10_ms} median ${r.median_ms} p90 ${r.p90_ms}`);
      if (Math.abs(r.per_sample_us - r.median_ms * 1e3 / b) > 1e-6 * Math.max(1, r.per_sample_us)) bad.push(`${id}: per_sample_us ${r.per_sample_us}`);
      if (p === 'wgsl' && !(r.dispatches > 0 && r.submissions > 0)) bad.push(`${id}: ${r.dispatches} dispatches, ${r.submissions} submissions`);
    }
    if (file.results.length !== want.length) bad.push(`${file.results.length} records, expected ${want.length}`);
    // Each runtime's download, as served: nina's package and ort's files for each provider.
    for (const rt of ['nina', ...(threadsBuilt ? ['nina-threads'] : []), ...PEERS]) {
      const d = file.downloads && file.downloads[rt];
      if (!(d && d.bytes > 0 && d.files.length >= 2)) bad.push(`downloads.${rt}: ${JSON.stringify(d)}`);
    }
    if (!/^\d+\.\d+\.\d+$/.test(file.versions['onnxruntime-web'] || '')) bad.push(`versions.onnxruntime-web ${file.versions['onnxruntime-web']}`);
    assert(bad.length === 0, `bad records:\n    ${bad.join('\n    ')}`);
    const ran = want.length - skipped.length;
    assert(st.rows === want.length && st.plotBars === ran, `page shows ${st.rows} table rows and ${st.plotBars} bars for ${want.length} records (${ran} ran)`);
    // The threads rows have the one-thread bits whether or not a helper took part: the package counts
    // the halves its helpers ran (the paper-size heads have products above the split threshold), and
    // its one helper is back in the pool.
    let helpers = '';
    if (threadsBuilt) {
      const hs = await W.page.evaluate(async () => {
        const m = await import(new URL('pkg-threads/nina_web.js', location.href).href);
        return { jobs: m.helperJobs(), free: m.freeHelpers() };
      });
      assert(hs.jobs > 0 && hs.free === 1, `threads build: ${hs.jobs} helper jobs, ${hs.free} helpers free after the run (expected > 0 and 1)`);
      helpers = `; threads build: ${hs.jobs} products' halves on the helper, ${hs.free} helper free after`;
    }
    const gpuRows = file.results.filter((r) => r.path !== 'cpu');
    const byKey = (m, p, b) => file.results.find((r) => r.model === m && r.path === p && r.batch === b);
    const line = (m, p, b) => { const r = byKey(m, p, b); return r ? `${m} ${p} b${b} ${r.median_ms.toFixed(2)} ms` : ''; };
    return `${ran} of ${want.length} records ok (max |diff| <= ${Math.max(...file.results.map((r) => r.max_abs_diff)).toExponential(1)})` +
      `${skipped.length ? `, skipped (too slow on the software adapter, or not built): ${skipped.join(', ')}` : ''}; ` +
      [line('nina-mlp', 'cpu', 1), line('nina-mlp', 'wgsl', 1), line('bare-round-trip', 'probe', 1),
        line('nina-transformer', 'cpu', 1), line('nina-transformer', 'cpu-threads', 1)].filter(Boolean).join(', ') +
      `${threadsBuilt ? helpers : ' (pkg-threads/ not built: its rows skipped)'}` +
      `${gpuRows.length ? '' : ' (no GPU rows)'}`;
  });
  return file;
}

// bench.html and its JSON call a software adapter one, in words (a hardware one: not flagged).
async function benchSoftwareFlag(W, adapter, file) {
  await test('(a) bench.html flags the software adapter in words', async () => {
    if (!adapter) throw new Skip('no adapter');
    if (!file) throw new Error('no bench JSON');
    const warning = await W.page.evaluate(() => (document.getElementById('software-warning').hidden ? null : document.getElementById('software-warning').textContent));
    if (!isSoftware(adapter)) {
      assert(warning === null, `hardware adapter flagged as software: ${warning}`);
      throw new Skip(`hardware adapter ${JSON.stringify(adapter)}: not flagged (right)`);
    }
    const a = file.adapters[0];
    assert(a && /software adapter/.test(a.driver) && /say nothing about real GPUs/.test(a.driver), `adapters[0] ${JSON.stringify(a)}`);
    if (/swiftshader/i.test(JSON.stringify(adapter))) assert(/SwiftShader/.test(a.driver) && /SwiftShader/.test(warning || ''), `SwiftShader not named: ${a.driver} / ${warning}`);
    for (const r of file.results.filter((x) => x.api === 'webgpu')) assert(/\[software\]$/.test(r.adapter), `${r.model} ${r.path}: adapter "${r.adapter}" not flagged`);
    assert(warning, 'no warning on the page');
    return warning;
  });
}

// `nina bench --merge` of the page's JSON and a native run gives one table with both.
async function benchMerge(adapter, file, jsonPath) {
  await test('(a) nina bench --merge of the page\'s JSON and a native file: one table with both', async () => {
    if (!file) throw new Error('no bench JSON');
    if (!fs.existsSync(NINA_BIN)) {
      const m = `no native nina at ${NINA_BIN} (set NINA_BIN)`;
      if (process.env.CI) throw new Error(m);
      throw new Skip(m);
    }
    const native = path.join(ART, 'bench-native.json');
    const t0 = performance.now();
    execFileSync(NINA_BIN, ['bench', '--models', 'nina-mlp', '--paths', 'cpu', '--batch', '1', '--runs', '3', '--json', native],
      { stdio: ['ignore', 'ignore', 'pipe'], timeout: STEP_MS });
    const table = execFileSync(NINA_BIN, ['bench', '--merge', jsonPath, native, '--svg', path.join(ART, 'bench-merged.svg')],
      { encoding: 'utf8', stdio: ['ignore', 'pipe', 'pipe'], timeout: STEP_MS });
    fs.writeFileSync(path.join(ART, 'bench-merged.md'), table);
    timings.push(`(a) native nina bench + merge: ${((performance.now() - t0) / 1000).toFixed(1)} s`);
    const rows = table.split('\n').filter((l) => l.startsWith('| '));
    const web = rows.filter((l) => /\| webgpu \|/.test(l));
    const wasm = rows.filter((l) => /\| wasm32 \|/.test(l));
    const nat = rows.filter((l) => /^\| nina-mlp \| cpu \| cpu \| cpu \| 1 \|/.test(l));
    if (adapter) assert(web.length >= 1, `no webgpu row in the merged table:\n${table}`);
    assert(wasm.length >= 1 && nat.length === 1, `merged table lacks the wasm32 or the native row:\n${table}`);
    return `${rows.length - 2} rows: ${web.length} webgpu, ${wasm.length} wasm32, ${nat.length} native; ${path.join(ART, 'bench-merged.md')}`;
  });
}

// ---------------------------------------------------------------------------------------------------
// Launch (b): no WebGPU

async function launchCpuFallback(P) {
  const L = await launch('cpu', false);
  log(`\n== launch (b): ${L.args.join(' ')}`);
  const M = await watchedPage(L, 'demo');
  const page = M.page;
  try {
    const ok = await openFallback(L, M);
    if (!ok) return;
    await fallbackReason(page);
    await fallbackDefaultRollout(page);
    await fallbackControls(page);
    await fallbackPresets(page);
    await test('(b) parity with the native CLI on the CPU fallback (clamp=false)', () => parityOn(page, P, 'cpu', 'cpu'));
    await test('(b) no page errors or console errors', () => noErrors(M));
    await test('(b) no requests outside the local server', () => noOffsite(L));
  } finally {
    await closeReporting(L);
  }
}

// Without the WebGPU flag the page loads on the CPU path and the backend line says why; returns whether it loaded.
async function openFallback(L, M) {
  return test('(b) without --enable-unsafe-webgpu the page falls back to the CPU path', async () => {
    const st = await openPage(L, M, '(b) no WebGPU flag');
    assert(st.backend === 'cpu', `bound ${st.backend}`);
    assert(/adapter|navigator\.gpu/i.test(st.desc), `the backend line should say why (no adapter): "${st.desc}"`);
    return st.desc;
  });
}

// The page says why it fell back and disables the WebGPU option.
async function fallbackReason(page) {
  await test('(b) the page says why and disables the WebGPU option', async () => {
    const fb = await page.textContent('#backend-desc');
    assert(await page.isVisible('#backend-desc') && /WebGPU not used: .*(adapter|navigator\.gpu)/i.test(fb), `the backend line does not say why: "${fb}"`);
    assert(await page.isDisabled('#backend-webgpu'), 'WebGPU option is not disabled');
    const note = await page.textContent('#webgpu-note');
    assert(/adapter|navigator\.gpu/i.test(note), `#webgpu-note does not give the reason: "${note}"`);
    return `"${fb.trim()}"; note "${note.trim()}"`;
  });
}

// The default rollout runs on the CPU fallback and fills the table.
async function fallbackDefaultRollout(page) {
  await test('(b) the default rollout on the CPU fallback', async () => {
    const r = await drawnRollout(page);
    assert(r.caption.backend === 'cpu', `ran on ${r.caption.backend}`);
    assert(/ms/.test(r.latency), `latency not shown: "${r.latency}"`);
    return checkRows(r, PAGE_K);
  });
}

// The shape selector, K and a click on the canvas drive a new rollout.
async function fallbackControls(page) {
  await test('(b) the page\'s controls drive a rollout (shape, K, click on the canvas)', async () => {
    const shapes = await page.locator('#shape option').count();
    assert(shapes === 30, `shape selector has ${shapes} entries, expected 30`);
    const marked = await page.locator('#shape option', { hasText: 'multimodal' }).count();
    assert(marked === 4, `${marked} shapes marked multimodal, expected 4`);
    await page.selectOption('#shape', '2');
    await page.selectOption('#k', '4');
    const box = await page.locator('#canvas').boundingBox();
    // The square [-1,1]^2 sits inside a 4 % margin; click at state (-0.5, 0.5).
    const m = 0.04 * box.width, w = box.width - 2 * m;
    await page.mouse.click(box.x + m + 0.25 * w, box.y + m + 0.25 * w);
    await page.waitForFunction(() => {
      const c = document.getElementById('rollout-caption').dataset;
      const [x, y] = (c.start || '').split(',').map(Number);
      return c.k === '4' && c.task === '2' && Math.abs(x + 0.5) < 0.02 && Math.abs(y - 0.5) < 0.02 && document.body.dataset.rolloutDone === '1';
    }, null, { timeout: STEP_MS });
    const r = await readRollout(page);
    await screenshot(page, 'cpu-fallback.png');
    return `${r.caption.text}; ${checkRows(r, 4)}`;
  });
}

// Each preset sets its shape and start, the page's rollout matches rollout.js, and its samples split.
async function fallbackPresets(page) {
  await test('(b) each preset sets its shape and start, and its 8 samples split between modes', async () => {
    const buttons = await page.$$eval('#presets button', (bs) => bs.map((b) => ({ label: b.textContent, task: b.dataset.task, start: b.dataset.start })));
    assert(buttons.length === 4, `${buttons.length} presets`);
    const tasks = new Set(buttons.map((b) => b.task));
    assert(['12', '13', '14', '15'].every((t) => tasks.has(t)), `presets cover shapes ${[...tasks]}, not the 4 multimodal ones`);
    const out = [];
    for (const [i, b] of buttons.entries()) {
      await page.click(`#presets button >> nth=${i}`);
      await page.waitForFunction((bt) => {
        const c = document.getElementById('rollout-caption').dataset;
        return c.task === bt.task && c.start === bt.start && document.body.dataset.rolloutDone === '1';
      }, b, { timeout: STEP_MS });
      const r = await readRollout(page);
      checkRows(r, PAGE_K);
      // The split of the same rollout (rollout.js, the package, the preset's seed) measured here.
      const sp = await withPackage(page, async (nina, a) => {
        const R = await import('./rollout.js');
        const bytes = new Uint8Array(await (await fetch(a.model)).arrayBuffer());
        const p = await nina.NinaPolicy.load(bytes, 'cpu');
        try {
          const cfg = p.config(), card = p.modelCard();
          const demos = await (await fetch('lasa_demos.json')).json();
          const a2s = card && card.data && Number(card.data.action_to_state) > 0 ? Number(card.data.action_to_state) : demos.action_to_state;
          const ro = R.newRollout({ start: a.start, task: a.task, k: 8, temperature: 1, seed: a.seed, a2s });
          await R.runRollout(ro, (o, t, n, temp, s) => p.sample(o, t, n, temp, s), { T: cfg.act_window_size, D: cfg.action_dim });
          const s = R.splitScore(ro.samples);
          return { score: s.score, groups: s.groups.map((g) => g.length), logpFirst: ro.samples.map((x) => x.logps[0]) };
        } finally { p.free(); }
      }, { model: MODEL || SHIPPED[0], task: Number(b.task), start: b.start.split(',').map(Number), seed: Number(r.caption.seed) });
      compare(r.rows.map((x) => x.logpFirst), sp.logpFirst, 1e-5, `${b.label}: the page's rollout and rollout.js`);
      if (!MODEL) assert(sp.score >= SPLIT_MIN, `${b.label}: split ${sp.score.toFixed(3)} < ${SPLIT_MIN} (groups ${sp.groups.join('+')})`);
      out.push(`${b.label} (${b.start}): split ${sp.score.toFixed(2)} (${sp.groups.join('+')})`);
    }
    return out.join('; ');
  });
}

async function main() {
  log(`nina web e2e: ${pageUrl()} with ${CHROMIUM}`);
  const P = loadParity();
  if (P.skip) log(`parity: skipped: ${P.skip}`);
  else if (P.error) log(`parity: ${P.error}`);
  else log(`parity: ${PARITY_PATH} (model ${P.parity.model}, ${P.parity.expected.length} values)`);
  try {
    const r = await fetch(pageUrl());
    if (!r.ok) throw new Error(`HTTP ${r.status}`);
  } catch (e) {
    record('fail', 'server reachable', `${pageUrl()}: ${e.message} (start one: python3 -m http.server 8780 --bind 127.0.0.1 --directory web/www)`);
    return;
  }
  for (const [name, fn] of [['launch (a)', launchWebGPU], ['launch (b)', launchCpuFallback]]) {
    try {
      await fn(P);
    } catch (e) {
      record('fail', name, `aborted: ${(e && e.stack) || e}`);
    }
  }
}

await main();
log('\ntimings:');
for (const t of timings) log(`  ${t}`);
log(`  whole run: ${((performance.now() - T_START) / 1000).toFixed(1)} s`);
const passed = results.filter((r) => r.status === 'pass').length;
const failed = results.filter((r) => r.status === 'fail').length;
const skipped = results.filter((r) => r.status === 'skip').length;
log(`\n${passed} passed, ${failed} failed${skipped ? `, ${skipped} skipped` : ''}`);
process.exit(failed ? 1 : 0);
