// End-to-end test of the nina browser demo (web/www) in headless Debian Chromium via playwright-core.
//
// It starts no server: serve web/www yourself, e.g.
//     python3 -m http.server 8765 --bind 127.0.0.1 --directory web/www &
//     node web/e2e/run.mjs
//
// Environment:
//   NINA_WEB_URL       base URL of the served web/www (default http://127.0.0.1:8765/)
//   NINA_WEB_MODEL     model path under www passed as ?model= (default: the page's default,
//                      models/lasa-mlp.safetensors)
//   NINA_PARITY_JSON   JSON file { model, obs, task, z, expected[, expected_log_prob] } from the native
//                      CLI; without it the parity tests are skipped
//   CHROMIUM           browser binary (default /usr/bin/chromium)
//   NINA_E2E_ALLOW_NO_WEBGPU=1   treat "no adapter even with --enable-unsafe-webgpu" as a skip, not a failure
//   NINA_E2E_TIMEOUT_S per-step timeout in seconds (default 300)
//   NINA_E2E_VERBOSE=1 print every console line of the page
//
// Two launches: (a) with --enable-unsafe-webgpu: WebGPU path, rollout, switch to CPU via the page's
// switch, rollout, cross-backend agreement, parity on both; (b) without it: CPU fallback with a reason.
// Screenshots: web/e2e/artifacts/webgpu.png, cpu-fallback.png. Prints "N passed, M failed".

import { chromium } from 'playwright-core';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const HERE = path.dirname(fileURLToPath(import.meta.url));
const ART = path.join(HERE, 'artifacts');
const BASE = (process.env.NINA_WEB_URL || 'http://127.0.0.1:8765/').replace(/\/?$/, '/');
const MODEL = process.env.NINA_WEB_MODEL || '';
const PARITY_PATH = process.env.NINA_PARITY_JSON || '';
const CHROMIUM = process.env.CHROMIUM || '/usr/bin/chromium';
const ALLOW_NO_WEBGPU = process.env.NINA_E2E_ALLOW_NO_WEBGPU === '1';
const STEP_MS = 1000 * Number(process.env.NINA_E2E_TIMEOUT_S || 300);
const BASE_FLAGS = ['--no-sandbox', '--disable-quic', '--no-first-run', '--disable-background-networking',
  '--disable-component-update', '--disable-sync'];
const WEBGPU_FLAG = '--enable-unsafe-webgpu';
const K = 6;          // samples per rollout in the tests
const PARITY_RTOL = 1e-4;

const results = [];
const timings = [];
const log = (...a) => console.log(...a);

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
  try {
    const detail = await withTimeout(Promise.resolve().then(fn), STEP_MS, name);
    record('pass', name, detail || '');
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
  const msg = `max |page - expected| = ${maxAbs.toExponential(2)} over ${expected.length} values` +
    (worstAt >= 0 ? ` (worst at ${worstAt}: page ${actual[worstAt]}, expected ${expected[worstAt]})` : '');
  assert(worst <= 1, `${what}: exceeds ${rtol} * max(1, |expected|): ${msg}`);
  return msg;
}

function checkRollout(r, k) {
  assert(r && Array.isArray(r.states), 'rollout returned no states');
  assert(r.states.length === k, `expected ${k} samples, got ${r.states.length}`);
  for (const [i, s] of r.states.entries()) {
    assert(s.length >= r.T + 1, `sample ${i} has ${s.length} states, expected at least T+1 = ${r.T + 1}`);
    for (const p of s) assert(p.length === 2 && Number.isFinite(p[0]) && Number.isFinite(p[1]), `sample ${i} has a non-finite state`);
    for (const l of r.logProb[i]) assert(Number.isFinite(l), `sample ${i} has a non-finite logProb`);
  }
  assert(r.ms.length > 0 && r.ms.every((m) => Number.isFinite(m) && m >= 0), 'bad per-call timings');
  const chunks = r.logProb.map((l) => l.length);
  const dist = r.states.map((s) => Math.hypot(...s[s.length - 1]));
  const counts = {};
  for (const st of r.status) counts[st] = (counts[st] || 0) + 1;
  return `${k} samples, chunks ${Math.min(...chunks)}..${Math.max(...chunks)}, ` +
    `final |s| ${Math.min(...dist).toFixed(3)}..${Math.max(...dist).toFixed(3)}, ` +
    `status ${JSON.stringify(counts)}, ${r.ms.length} calls, median ${r.medianMs.toFixed(2)} ms, total ${r.totalMs.toFixed(0)} ms`;
}

async function launch(label, webgpu) {
  const dir = fs.mkdtempSync(path.join(os.tmpdir(), `nina-e2e-${label}-`));
  const args = [...BASE_FLAGS, ...(webgpu ? [WEBGPU_FLAG] : [])];
  const t0 = performance.now();
  const ctx = await chromium.launchPersistentContext(dir, {
    executablePath: CHROMIUM, headless: true, args, timeout: 120000,
    viewport: { width: 1180, height: 800 }, deviceScaleFactor: 1,
  });
  const launchMs = performance.now() - t0;
  const page = ctx.pages()[0] ?? await ctx.newPage();
  const errors = [], offsite = [], consoleLines = [];
  const origin = new URL(BASE).origin;
  page.on('console', (m) => {
    consoleLines.push(`[${m.type()}] ${m.text()}`);
    if (m.type() === 'error') errors.push(`console error: ${m.text()}`);
  });
  page.on('pageerror', (e) => errors.push(`pageerror: ${e && e.stack ? e.stack : e}`));
  page.on('request', (r) => {
    const u = r.url();
    if (!u.startsWith(origin + '/') && !u.startsWith('data:') && !u.startsWith('blob:')) offsite.push(u);
  });
  page.on('crash', () => errors.push('page crashed'));
  return { ctx, page, dir, errors, offsite, consoleLines, launchMs, args };
}

async function close(L) {
  try { await L.ctx.close(); } catch { /* already gone */ }
  fs.rmSync(L.dir, { recursive: true, force: true });
}

function pageUrl() {
  return BASE + 'index.html' + (MODEL ? `?model=${encodeURIComponent(MODEL)}` : '');
}

async function openPage(L, label) {
  const t0 = performance.now();
  await L.page.goto(pageUrl(), { waitUntil: 'load', timeout: 120000 });
  const gotoMs = performance.now() - t0;
  await L.page.waitForFunction(() => window.ninaReady && window.ninaTest, null, { timeout: 60000 });
  const ready = await withTimeout(L.page.evaluate(() => window.ninaReady), STEP_MS, 'window.ninaReady');
  const readyMs = performance.now() - t0;
  timings.push(`${label}: launch ${L.launchMs.toFixed(0)} ms, page load event ${gotoMs.toFixed(0)} ms, ` +
    `ninaReady ${readyMs.toFixed(0)} ms after navigation (NinaPolicy.load ${ready.loadMs.toFixed(1)} ms, ` +
    `fetch ${ready.fetchMs.toFixed(0)} ms), backend ${ready.backend.path}`);
  return ready;
}

async function rollout(page, backend, opts) {
  return page.evaluate(([b, o]) => window.ninaTest.rollout(b, o), [backend, opts]);
}

async function parityOn(page, P, backend, wantPath) {
  if (P.skip) throw new Skip(P.skip);
  if (P.error) throw new Error(P.error);
  const p = P.parity;
  const r = await page.evaluate(([m, b, obs, task, z]) => window.ninaTest.sampleWithNoise(m, b, obs, task, z, false),
    [p.model, backend, p.obs, p.task, p.z]);
  assert(r.backend.path === wantPath, `ran on path ${r.backend.path}, wanted ${wantPath}`);
  let msg = compare(r.actions, p.expected, PARITY_RTOL, `actions on ${wantPath}`);
  if (Array.isArray(p.expected_log_prob)) {
    msg += '; logProb ' + compare(r.logProb, p.expected_log_prob, 1e-3, `logProb on ${wantPath}`);
  }
  return `${p.model}, task ${p.task}: ${msg}`;
}

function noErrors(L) {
  if (process.env.NINA_E2E_VERBOSE === '1') for (const l of L.consoleLines) log(`      console ${l}`);
  assert(L.errors.length === 0, `${L.errors.length} error(s):\n    ${L.errors.join('\n    ')}`);
  return `${L.consoleLines.length} console line(s), none an error`;
}

function noOffsite(L) {
  assert(L.offsite.length === 0, `requests outside ${BASE}: ${L.offsite.join(', ')}`);
  return 'all requests went to the local server';
}

async function launchWebGPU(P) {
  const L = await launch('webgpu', true);
  log(`\n== launch (a): ${L.args.join(' ')}`);
  let ready = null, adapter = null, rWgsl = null, rCpu = null;
  try {
    const ok = await test('(a) page loads and binds a backend', async () => {
      ready = await openPage(L, '(a) --enable-unsafe-webgpu');
      assert(ready.backend && ['wgsl', 'cpu'].includes(ready.backend.path), `bad backendInfo ${JSON.stringify(ready.backend)}`);
      assert(typeof ready.backend.description === 'string' && ready.backend.description.length > 0, 'empty description');
      return `${ready.backend.path}: ${ready.backend.description}`;
    });
    if (!ok) return;
    adapter = await L.page.evaluate(async () => {
      if (!navigator.gpu) return null;
      const a = await navigator.gpu.requestAdapter();
      if (!a) return null;
      const i = a.info || {};
      return { vendor: i.vendor, architecture: i.architecture, device: i.device, description: i.description, isFallbackAdapter: !!(a.isFallbackAdapter || i.isFallbackAdapter) };
    });
    log(`      adapter offered: ${adapter ? JSON.stringify(adapter) : 'none'}`);
    const haveGpu = await test('(a) WebGPU path (wgsl) bound when an adapter is offered', async () => {
      if (!adapter) {
        if (ALLOW_NO_WEBGPU) throw new Skip('no adapter offered even with --enable-unsafe-webgpu');
        throw new Error('no WebGPU adapter even with --enable-unsafe-webgpu (set NINA_E2E_ALLOW_NO_WEBGPU=1 on hosts without Vulkan/SwiftShader)');
      }
      const b = ready.backend;
      assert(b.path === 'wgsl', `adapter offered but the page bound ${b.path} (fallback_reason: ${b.fallback_reason})`);
      assert(b.fallback_reason == null, `fallback_reason set on the WebGPU path: ${b.fallback_reason}`);
      const desc = await L.page.textContent('#backend-desc');
      assert(desc.trim() === b.description, `panel shows "${desc}", backendInfo().description is "${b.description}"`);
      return `adapter ${JSON.stringify(b.adapter)}`;
    });
    if (haveGpu) {
      await test('(a) closed-loop rollout on WebGPU', async () => {
        rWgsl = await rollout(L.page, 'webgpu', { k: K, seed: 7 });
        assert(rWgsl.backend.path === 'wgsl', `ran on ${rWgsl.backend.path}`);
        timings.push(`(a) WebGPU rollout: ${rWgsl.ms.length} sample() calls, first ${rWgsl.ms[0].toFixed(1)} ms, median ${rWgsl.medianMs.toFixed(2)} ms, total ${rWgsl.totalMs.toFixed(0)} ms`);
        return checkRollout(rWgsl, K);
      });
      await test('(a) WebGPU latency against a bare submit-and-readback (measured, not asserted)', async () => {
        const r = await L.page.evaluate(() => window.ninaTest.latencyProbe(30));
        assert(r.backend.path === 'wgsl', `ran on ${r.backend.path}`);
        assert(Number.isFinite(r.sampleMs) && Number.isFinite(r.bareMs) && r.bareMs > 0, `bad probe result ${JSON.stringify(r)}`);
        const line = `(a) WebGPU one-sample sample() median ${r.sampleMs.toFixed(2)} ms vs bare submit-and-readback ` +
          `median ${r.bareMs.toFixed(2)} ms on the same device: ${r.ratio.toFixed(2)}x`;
        timings.push(line);
        return line;
      });
      fs.mkdirSync(ART, { recursive: true });
      await L.page.screenshot({ path: path.join(ART, 'webgpu.png') });
      log(`      screenshot ${path.join(ART, 'webgpu.png')}`);
      await test('(a) parity with the native CLI on WebGPU (clamp=false)', () => parityOn(L.page, P, 'webgpu', 'wgsl'));
    } else {
      record('skip', '(a) closed-loop rollout on WebGPU', 'no WebGPU path');
      record('skip', '(a) parity with the native CLI on WebGPU (clamp=false)', 'no WebGPU path');
    }

    await test('(a) switch to CPU with the page\'s backend switch', async () => {
      await L.page.click('#backend-cpu');
      await L.page.waitForFunction(() => window.ninaTest.backendInfo() && window.ninaTest.backendInfo().path === 'cpu',
        null, { timeout: STEP_MS });
      const s = await L.page.evaluate(() => window.ninaTest.ready());
      assert(s.backend.path === 'cpu', `after the switch: ${s.backend.path}`);
      assert(s.backend.fallback_reason == null, `explicit CPU choice has a fallback_reason: ${s.backend.fallback_reason}`);
      const checked = await L.page.isChecked('#backend-cpu');
      assert(checked, 'CPU radio not checked after the switch');
      const desc = await L.page.textContent('#backend-desc');
      assert(desc.trim() === s.backend.description, `panel shows "${desc}"`);
      return `${s.backend.description} (reload ${s.wallMs.toFixed(0)} ms)`;
    });
    await test('(a) closed-loop rollout on CPU', async () => {
      rCpu = await rollout(L.page, 'cpu', { k: K, seed: 7 });
      assert(rCpu.backend.path === 'cpu', `ran on ${rCpu.backend.path}`);
      timings.push(`(a) CPU rollout: ${rCpu.ms.length} sample() calls, first ${rCpu.ms[0].toFixed(1)} ms, median ${rCpu.medianMs.toFixed(2)} ms, total ${rCpu.totalMs.toFixed(0)} ms`);
      return checkRollout(rCpu, K);
    });
    if (rWgsl && rCpu) {
      await test('(a) WebGPU and CPU agree on the first chunk (same seed)', async () => {
        const T = rCpu.T, a = [], b = [];
        for (let i = 0; i < K; i++) {
          for (let t = 1; t <= T; t++) { a.push(...rWgsl.states[i][t]); b.push(...rCpu.states[i][t]); }
        }
        const m = compare(a, b, 1e-4, 'first-chunk states, wgsl vs cpu');
        const lp = compare(rWgsl.logProb.map((l) => l[0]), rCpu.logProb.map((l) => l[0]), 1e-3, 'first-chunk logProb, wgsl vs cpu');
        return `states ${m}; logProb ${lp}`;
      });
    } else {
      record('skip', '(a) WebGPU and CPU agree on the first chunk (same seed)', 'needs both rollouts');
    }
    await test('(a) parity with the native CLI on CPU (clamp=false)', () => parityOn(L.page, P, 'cpu', 'cpu'));
    await test('(a) no page errors or console errors', () => noErrors(L));
    await test('(a) no requests outside the local server', () => noOffsite(L));
  } finally {
    if (L.errors.length) log(`      errors:\n        ${L.errors.join('\n        ')}`);
    await close(L);
  }
}

async function launchCpuFallback(P) {
  const L = await launch('cpu', false);
  log(`\n== launch (b): ${L.args.join(' ')}`);
  let ready = null;
  try {
    const ok = await test('(b) without --enable-unsafe-webgpu the page falls back to the CPU path', async () => {
      ready = await openPage(L, '(b) no WebGPU flag');
      const b = ready.backend;
      assert(b.path === 'cpu', `bound ${b.path}`);
      assert(typeof b.fallback_reason === 'string' && /adapter|navigator\.gpu/i.test(b.fallback_reason),
        `fallback_reason should say why (no adapter): ${JSON.stringify(b.fallback_reason)}`);
      return `fallback_reason: ${b.fallback_reason}`;
    });
    if (!ok) return;
    await test('(b) the page says why and disables the WebGPU option', async () => {
      const reason = ready.backend.fallback_reason;
      const fb = await L.page.textContent('#fallback');
      assert(await L.page.isVisible('#fallback'), 'fallback reason not visible');
      assert(fb.includes(reason), `#fallback shows "${fb}", not the reason "${reason}"`);
      assert(await L.page.isDisabled('#backend-webgpu'), 'WebGPU option is not disabled');
      const note = await L.page.textContent('#webgpu-note');
      assert(/adapter|navigator\.gpu/i.test(note), `#webgpu-note does not give the reason: "${note}"`);
      return `"${fb.trim()}"; note "${note.trim()}"`;
    });
    await test('(b) closed-loop rollout on the CPU fallback', async () => {
      const r = await rollout(L.page, 'cpu', { k: K, seed: 7 });
      assert(r.backend.path === 'cpu', `ran on ${r.backend.path}`);
      timings.push(`(b) CPU rollout: ${r.ms.length} sample() calls, first ${r.ms[0].toFixed(1)} ms, median ${r.medianMs.toFixed(2)} ms, total ${r.totalMs.toFixed(0)} ms`);
      const lat = await L.page.textContent('#latency');
      assert(/ms/.test(lat), `latency not shown: "${lat}"`);
      const rows = await L.page.locator('#samples tbody tr').count();
      assert(rows === K, `samples table has ${rows} rows`);
      return checkRollout(r, K);
    });
    await test('(b) the page\'s controls drive a rollout (shape, K, click on the canvas)', async () => {
      const shapes = await L.page.locator('#shape option').count();
      assert(shapes === 30, `shape selector has ${shapes} entries, expected 30`);
      const marked = await L.page.locator('#shape option', { hasText: 'multimodal' }).count();
      assert(marked === 4, `${marked} shapes marked multimodal, expected 4`);
      await L.page.selectOption('#shape', '2');
      await L.page.selectOption('#k', '4');
      const box = await L.page.locator('#canvas').boundingBox();
      // The square [-1,1]^2 sits inside a 4 % margin; click at state (-0.5, 0.5).
      const m = 0.04 * box.width, w = box.width - 2 * m;
      await L.page.mouse.click(box.x + m + 0.25 * w, box.y + m + 0.25 * w);
      await L.page.waitForFunction(() => {
        const c = window.ninaTest.current();
        return c && c.k === 4 && c.task === 2 && Math.abs(c.start[0] + 0.5) < 0.02 && Math.abs(c.start[1] - 0.5) < 0.02 && c.finished;
      }, null, { timeout: STEP_MS });
      const c = await L.page.evaluate(() => window.ninaTest.current());
      assert(!c.error, `rollout error: ${c.error}`);
      assert(c.chunks.every((n) => n >= 1), `chunks ${c.chunks}`);
      const rows = await L.page.locator('#samples tbody tr').count();
      assert(rows === 4, `samples table has ${rows} rows`);
      return `start (${c.start.map((v) => v.toFixed(3)).join(', ')}), chunks ${c.chunks.join(',')}, status ${c.status.join(',')}`;
    });
    await L.page.evaluate(() => new Promise((r) => setTimeout(r, 1500))); // let the animation finish
    fs.mkdirSync(ART, { recursive: true });
    await L.page.screenshot({ path: path.join(ART, 'cpu-fallback.png') });
    log(`      screenshot ${path.join(ART, 'cpu-fallback.png')}`);
    await test('(b) parity with the native CLI on the CPU fallback (clamp=false)', () => parityOn(L.page, P, 'cpu', 'cpu'));
    await test('(b) no page errors or console errors', () => noErrors(L));
    await test('(b) no requests outside the local server', () => noOffsite(L));
  } finally {
    if (L.errors.length) log(`      errors:\n        ${L.errors.join('\n        ')}`);
    await close(L);
  }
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
    record('fail', 'server reachable', `${pageUrl()}: ${e.message} (start one: python3 -m http.server 8765 --bind 127.0.0.1 --directory web/www)`);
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
const passed = results.filter((r) => r.status === 'pass').length;
const failed = results.filter((r) => r.status === 'fail').length;
const skipped = results.filter((r) => r.status === 'skip').length;
log(`\n${passed} passed, ${failed} failed${skipped ? `, ${skipped} skipped` : ''}`);
process.exit(failed ? 1 : 0);
