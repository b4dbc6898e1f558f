// The npm package as a web developer meets it: the tarball `web/pack.sh` makes, installed into a fresh
// directory, a ten-line page that imports it bundled by esbuild (from npm, pinned in this folder's
// package.json), its TypeScript declarations checked by tsc against a small program that uses the whole
// loader, and the page run in headless Chromium against `nina sample` on the same noise.
//
//     NINA_NPM_TGZ=target/npm/nina-rs-nina-0.1.0.tgz NINA_PARITY_JSON=parity.json NINA_BIN=target/debug/nina \
//       node web/e2e/npm-app.mjs
//
// NINA_PARITY_JSON: { model, obs, task, z, expected } written by `nina sample --json --model-url` (as
// run.mjs takes it); the model path is relative to the repository. The page serves the package's folder
// from /nina/ (setAssetBase), as docs/web-api.md ("From npm") tells an app to. The threads build is run
// too when the package has it (the server sends COOP/COEP). Prints "N passed, M failed"; exits 1 on a
// failure.

import { chromium } from 'playwright-core';
import { execFileSync } from 'node:child_process';
import fs from 'node:fs';
import http from 'node:http';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath, pathToFileURL } from 'node:url';

const HERE = path.dirname(fileURLToPath(import.meta.url));
const REPO = path.resolve(HERE, '..', '..');
const BIN = path.join(HERE, 'node_modules', '.bin');
const TGZ = path.resolve(process.env.NINA_NPM_TGZ || '');
const PARITY = JSON.parse(fs.readFileSync(process.env.NINA_PARITY_JSON, 'utf8'));
const NINA_BIN = process.env.NINA_BIN || path.join(REPO, 'target', 'debug', 'nina');
const CHROMIUM = process.env.CHROMIUM || '/usr/bin/chromium';
const RTOL = 1e-4;
const NAME = '@nina-rs/nina';

let passed = 0, failed = 0;
async function test(name, fn) {
  const t0 = performance.now();
  try {
    const detail = await fn();
    passed++;
    console.log(`PASS  ${name}${detail ? `: ${detail}` : ''} [${((performance.now() - t0) / 1000).toFixed(1)} s]`);
  } catch (e) {
    failed++;
    console.log(`FAIL  ${name}: ${(e && e.message) || e}`);
  }
}
function assert(c, msg) { if (!c) throw new Error(msg); }
function sh(cmd, args, cwd) {
  try {
    return execFileSync(cmd, args, { cwd, encoding: 'utf8', stdio: ['ignore', 'pipe', 'pipe'] });
  } catch (e) {
    throw new Error(`${path.basename(cmd)} ${args.join(' ')} failed:\n${e.stdout || ''}${e.stderr || ''}`);
  }
}

function compare(actual, expected, what) {
  assert(Array.isArray(actual) && actual.length === expected.length,
    `${what}: ${actual && actual.length} values, expected ${expected.length}`);
  let worst = 0;
  for (let i = 0; i < expected.length; i++) {
    assert(Number.isFinite(actual[i]), `${what}: value ${i} is ${actual[i]}`);
    worst = Math.max(worst, Math.abs(actual[i] - expected[i]) / Math.max(1, Math.abs(expected[i])));
  }
  assert(worst <= RTOL, `${what}: max relative difference ${worst.toExponential(2)} > ${RTOL}`);
  return `max rel diff ${worst.toExponential(2)} over ${expected.length} values`;
}

// Names a .d.ts declares as values at its top level (export [declare] const/function/class).
function declared(file) {
  const src = fs.readFileSync(file, 'utf8');
  return new Set([...src.matchAll(/^export (?:declare )?(?:const|function|class) (\w+)/gm)].map((m) => m[1]));
}

const app = fs.mkdtempSync(path.join(os.tmpdir(), 'nina-npm-app-'));
const pkgDir = path.join(app, 'node_modules', ...NAME.split('/'));
const dist = path.join(app, 'dist');
const expectedVersion = sh(NINA_BIN, ['--version']).trim().split(/\s+/)[1];
let server, ctx;

try {
  await test('npm install of the tarball into a fresh directory (offline: the package has no dependencies)', () => {
    assert(fs.existsSync(TGZ), `no tarball at ${TGZ} (bash web/pack.sh)`);
    fs.writeFileSync(path.join(app, 'package.json'), JSON.stringify({ name: 'nina-npm-app', private: true, type: 'module' }));
    sh('npm', ['install', '--offline', '--no-audit', '--no-fund', '--silent', TGZ], app);
    const meta = JSON.parse(fs.readFileSync(path.join(pkgDir, 'package.json'), 'utf8'));
    assert(meta.version === expectedVersion, `package.json says ${meta.version}, nina --version ${expectedVersion}`);
    const files = fs.readdirSync(pkgDir).sort();
    for (const f of ['nina.js', 'nina.d.ts', 'workers.js', 'workers.d.ts', 'nina-worker.js', 'nina-helper.js', 'pkg', 'pkg-relaxed']) {
      assert(files.includes(f), `the installed package lacks ${f} (has ${files.join(', ')})`);
    }
    return `${NAME}@${meta.version}: ${files.join(' ')}`;
  });

  await test('every export of the loader, NinaWorkers and the binding has a TypeScript declaration', async () => {
    const out = [];
    for (const [js, dts] of [['nina.js', 'nina.d.ts'], ['workers.js', 'workers.d.ts'], ['pkg/nina_web.js', 'pkg/nina_web.d.ts']]) {
      const mod = await import(pathToFileURL(path.join(pkgDir, js)).href);
      const have = declared(path.join(pkgDir, dts));
      const names = Object.keys(mod).filter((k) => k !== 'default');
      const missing = names.filter((k) => !have.has(k));
      assert(missing.length === 0, `${js} exports ${missing.join(', ')} with no declaration in ${dts}`);
      const extra = [...have].filter((k) => !names.includes(k));
      assert(extra.length === 0, `${dts} declares ${extra.join(', ')}, which ${js} does not export`);
      out.push(`${js} ${names.length}`);
    }
    return out.join(', ');
  });

  await test('tsc --strict type-checks a program against the installed declarations', () => {
    fs.writeFileSync(path.join(app, 'check.ts'), `
import { loadNina, loadNinaThreads, setAssetBase, assetBase, threadsUnavailable, PKG, RELAXED_SIMD, SHARED_MEMORY,
  type NinaModule, type NinaBuild } from '${NAME}';
import { NinaWorkers, type NinaSamples } from '${NAME}/workers';
const base: URL = setAssetBase('/nina/');
const build: NinaBuild = PKG;
const why: string | null = threadsUnavailable();
async function main(bytes: Uint8Array): Promise<number> {
  const nina: NinaModule = RELAXED_SIMD && SHARED_MEMORY && !why ? await loadNinaThreads(1) : await loadNina(build);
  const version: string = nina.version();
  const policy = await nina.NinaPolicy.load(bytes, 'cpu');
  const w: NinaWorkers = await NinaWorkers.load(bytes, 2, 70);
  const s: NinaSamples = await w.sampleWithNoise(new Float32Array(2), 0, new Float32Array(70), false);
  w.free(); policy.free();
  return s.actions.length + version.length + assetBase().href.length + base.href.length;
}
void main;
`);
    fs.writeFileSync(path.join(app, 'tsconfig.json'), JSON.stringify({
      compilerOptions: { strict: true, noEmit: true, target: 'es2022', module: 'nodenext', moduleResolution: 'nodenext',
        lib: ['es2022', 'esnext.disposable', 'dom'], skipLibCheck: false, types: [] },
      files: ['check.ts'],
    }));
    sh(path.join(BIN, 'tsc'), ['-p', 'tsconfig.json'], app);
    return `tsc ${sh(path.join(BIN, 'tsc'), ['--version'], app).trim()}, no errors`;
  });

  await test('esbuild bundles a ten-line page that imports the package', () => {
    fs.writeFileSync(path.join(app, 'main.js'), `import { loadNina, loadNinaThreads, setAssetBase, threadsUnavailable } from '${NAME}';
setAssetBase('./nina/');   // where this app serves node_modules/${NAME}/ (docs/web-api.md, "From npm")
const show = (r) => { document.body.dataset.result = JSON.stringify(r); };
const p = await (await fetch('./parity.json')).json(), bytes = new Uint8Array(await (await fetch('./model.safetensors')).arrayBuffer());
async function run(nina) {
  const policy = await nina.NinaPolicy.load(bytes, 'cpu');
  const r = await policy.sampleWithNoise(Float32Array.from(p.obs), p.task, Float32Array.from(p.z), false);
  return { actions: Array.from(r.actions), path: policy.backendInfo().path, simd: nina.buildInfo().simd, version: nina.version() };
}
show({ one: await run(await loadNina()), threads: threadsUnavailable() ?? await run(await loadNinaThreads(1)).catch((e) => String(e)) });
`);
    fs.mkdirSync(dist);
    sh(path.join(BIN, 'esbuild'), ['main.js', '--bundle', '--format=esm', '--log-level=warning', `--outfile=${path.join(dist, 'app.js')}`], app);
    fs.writeFileSync(path.join(dist, 'index.html'), '<!doctype html><meta charset="utf-8"><title>nina from npm</title><link rel="icon" href="data:,"><script type="module" src="./app.js"></script>\n');
    // The app's own copy of the package's files (what a real app puts in its static folder).
    fs.cpSync(pkgDir, path.join(dist, 'nina'), { recursive: true });
    fs.copyFileSync(path.join(REPO, PARITY.model), path.join(dist, 'model.safetensors'));
    fs.writeFileSync(path.join(dist, 'parity.json'), JSON.stringify(PARITY));
    const bundle = fs.readFileSync(path.join(dist, 'app.js'), 'utf8');
    assert(bundle.includes('setAssetBase') || bundle.includes('relaxed'), 'the bundle does not contain the loader');
    return `dist/app.js ${bundle.length} bytes`;
  });

  // A static server for dist/ with the wasm MIME type and the two headers the threads build needs.
  const types = { '.html': 'text/html', '.js': 'text/javascript', '.wasm': 'application/wasm', '.json': 'application/json' };
  server = http.createServer((req, res) => {
    const rel = decodeURIComponent(new URL(req.url, 'http://x').pathname);
    const f = path.join(dist, rel.endsWith('/') ? `${rel}index.html` : rel);
    if (!f.startsWith(dist) || !fs.existsSync(f) || !fs.statSync(f).isFile()) { res.writeHead(404); res.end(); return; }
    res.writeHead(200, { 'Content-Type': types[path.extname(f)] || 'application/octet-stream',
      'Cross-Origin-Opener-Policy': 'same-origin', 'Cross-Origin-Embedder-Policy': 'require-corp' });
    fs.createReadStream(f).pipe(res);
  });
  await new Promise((ok) => server.listen(0, '127.0.0.1', ok));
  const url = `http://127.0.0.1:${server.address().port}/`;

  let result = null;
  await test('the bundled page runs the policy in headless Chromium (the CPU path in wasm)', async () => {
    ctx = await chromium.launchPersistentContext(fs.mkdtempSync(path.join(os.tmpdir(), 'nina-npm-chromium-')), {
      executablePath: CHROMIUM, headless: true, timeout: 120000,
      args: ['--no-sandbox', '--disable-quic', '--no-first-run', '--disable-background-networking', '--disable-component-update'],
    });
    const page = ctx.pages()[0] || await ctx.newPage();
    const errors = [];
    page.on('pageerror', (e) => errors.push(String(e)));
    page.on('console', (m) => { if (m.type() === 'error') errors.push(m.text()); });
    await page.goto(url);
    await page.waitForFunction(() => document.body && document.body.dataset.result, null, { timeout: 120000 })
      .catch(() => { throw new Error(`the page set no result; errors: ${errors.join(' | ') || 'none'}`); });
    result = JSON.parse(await page.evaluate(() => document.body.dataset.result));
    assert(errors.length === 0, `page errors: ${errors.join(' | ')}`);
    assert(result.one && result.one.path === 'cpu', `ran on ${result.one && result.one.path}, wanted cpu`);
    return `build ${result.one.simd}, path ${result.one.path}`;
  });

  await test('its actions equal `nina sample` on the same noise', () => {
    assert(result, 'no result');
    return `${PARITY.model} task ${PARITY.task}: ${compare(result.one.actions, PARITY.expected, 'actions')}`;
  });

  await test('the package\'s version() is nina --version and package.json\'s', () => {
    assert(result, 'no result');
    assert(result.one.version === expectedVersion, `version() ${result.one.version}, nina --version ${expectedVersion}`);
    return expectedVersion;
  });

  await test('the threads build from the package (cross-origin isolated page, one helper)', () => {
    assert(result, 'no result');
    const hasThreads = fs.existsSync(path.join(pkgDir, 'pkg-threads'));
    if (!hasThreads) { console.log('      (the package has no pkg-threads/: web/build.sh skipped it)'); return 'not in the package'; }
    assert(typeof result.threads === 'object', `loadNinaThreads: ${result.threads}`);
    assert(result.threads.simd === 'relaxed-simd+threads', `ran build ${result.threads.simd}`);
    return compare(result.threads.actions, PARITY.expected, 'threads actions');
  });
} finally {
  if (ctx) await ctx.close().catch(() => {});
  if (server) server.close();
  fs.rmSync(app, { recursive: true, force: true });
}
console.log(`${passed} passed, ${failed} failed`);
process.exit(failed ? 1 : 0);
