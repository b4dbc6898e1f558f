// Which build of the nina-web package this browser runs (web/build.sh makes both): pkg-relaxed/, whose
// CPU path's GEMM tiles use relaxed-SIMD fused multiply-adds, where WebAssembly validates
// f32x4.relaxed_madd (Chromium 114+, Firefox 120+), else pkg/ (simd128 only, every current browser).
// buildInfo().simd says which one is running. The two agree to rounding (the e2e compares them).

// A module of one function that returns f32x4.relaxed_madd of three zero vectors.
function relaxedProbe() {
  const zero = new Array(16).fill(0);
  const body = [0x00, ...[0, 1, 2].flatMap(() => [0xfd, 0x0c, ...zero]), 0xfd, 0x85, 0x02, 0x0b];
  return new Uint8Array([0x00, 0x61, 0x73, 0x6d, 0x01, 0x00, 0x00, 0x00, // magic, version
    0x01, 0x05, 0x01, 0x60, 0x00, 0x01, 0x7b, // type: () -> v128
    0x03, 0x02, 0x01, 0x00, // one function of that type
    0x0a, body.length + 2, 0x01, body.length, ...body]);
}

export const RELAXED_SIMD = (() => {
  try { return WebAssembly.validate(relaxedProbe()); } catch { return false; }
})();

/** The package's folder this browser runs. */
export const PKG = RELAXED_SIMD ? 'pkg-relaxed' : 'pkg';

// Where the builds (pkg/, pkg-relaxed/, pkg-threads/) and the workers (nina-worker.js,
// nina-helper.js) are served from: this file's own folder unless setAssetBase says otherwise. A page
// whose bundler has inlined this file into its own bundle serves the npm package's folder somewhere
// (docs/web-api.md, "From npm") and names it here before loading.
let base = new URL('./', import.meta.url);

/**
 * Sets the URL of the folder that holds the package's builds and workers (absolute, or relative to the
 * page), for a bundled app: `setAssetBase('/nina/')`. Returns the resolved URL. Call it before
 * loadNina, loadNinaThreads or NinaWorkers.
 */
export function setAssetBase(url) {
  const u = new URL(String(url), globalThis.location ? globalThis.location.href : import.meta.url);
  base = new URL(u.href.endsWith('/') ? u.href : `${u.href}/`);
  return base;
}

/** The folder the builds and workers are loaded from (see setAssetBase). */
export function assetBase() {
  return base;
}

/** Imports and initialises the package from `dir` (default PKG; pkg/ when the relaxed build is absent). */
export async function loadNina(dir = PKG) {
  const url = (d) => new URL(`./${d}/nina_web.js`, base).href;
  let mod;
  try {
    mod = await import(url(dir));
  } catch (e) {
    if (dir === 'pkg') throw new Error(`could not import ./pkg/nina_web.js (build the package: bash web/build.sh): ${e && e.message ? e.message : e}`);
    mod = await import(url('pkg')).catch(() => { throw new Error(`could not import ./${dir}/nina_web.js or ./pkg/nina_web.js (bash web/build.sh)`); });
  }
  await mod.default();
  return mod;
}

// The threads build (pkg-threads/: relaxed SIMD and shared memory, web/build.sh), where the page may
// share memory with Web Workers: cross-origin isolated (COOP same-origin + COEP require-corp, as
// web/serve.py serves) and with SharedArrayBuffer.
export const SHARED_MEMORY = typeof SharedArrayBuffer === 'function' && globalThis.crossOriginIsolated === true;

/** Why loadNinaThreads cannot run on this page, or null when it can. */
export function threadsUnavailable() {
  if (!SHARED_MEMORY) return 'the page is not cross-origin isolated (it needs Cross-Origin-Opener-Policy: same-origin and Cross-Origin-Embedder-Policy: require-corp, as web/serve.py sends), so it cannot share memory with workers';
  if (!RELAXED_SIMD) return 'this browser has no relaxed SIMD, which the threads build uses';
  return null;
}

let threadsPackage = null;

/**
 * Imports and initialises pkg-threads/ and starts `helpers` Web Workers on the same module and memory,
 * each serving as the CPU path's helper thread (it takes half of every large product of a call, so
 * even one sample runs on two cores). Resolves once they are all serving. Later calls return the same
 * package (its helpers already running); a failed load terminates the workers it started and may be
 * retried.
 */
export function loadNinaThreads(helpers = 1) {
  if (!threadsPackage) {
    threadsPackage = startThreads(helpers);
    threadsPackage.catch(() => { threadsPackage = null; });
  }
  return threadsPackage;
}

async function startThreads(helpers) {
  const why = threadsUnavailable();
  if (why) throw new Error(`the threads build cannot run here: ${why}`);
  const glue = new URL('./pkg-threads/nina_web.js', base).href;
  let mod;
  try {
    mod = await import(glue);
  } catch (e) {
    throw new Error(`could not import ./pkg-threads/nina_web.js (build it: bash web/build.sh): ${e && e.message ? e.message : e}`);
  }
  const wasmUrl = new URL('./pkg-threads/nina_web_bg.wasm', base);
  const resp = await fetch(wasmUrl);
  if (!resp.ok) throw new Error(`could not fetch ./pkg-threads/nina_web_bg.wasm: HTTP ${resp.status}`);
  const module = await WebAssembly.compile(await resp.arrayBuffer());
  const wasm = await mod.default({ module_or_path: module });
  if (!mod.sharedMemory()) throw new Error('pkg-threads/ was built without shared memory (web/build.sh)');
  const started = [];
  try {
    for (let i = 0; i < helpers; i++) {
      const w = new Worker(new URL('./nina-helper.js', base), { type: 'module' });
      started.push(w);
      await new Promise((ok, fail) => {
        w.onmessage = ({ data }) => (data.error ? fail(new Error(`nina helper ${i}: ${data.error}`)) : ok());
        w.onerror = (e) => fail(new Error(`nina helper ${i} failed to start: ${e.message || e}`));
        w.postMessage({ glue, module, memory: wasm.memory });
      });
    }
    // Each helper joins the pool as it enters serveAsHelper, just after its message.
    const t0 = performance.now();
    while (mod.freeHelpers() < helpers) {
      if (performance.now() - t0 > 10000) throw new Error(`only ${mod.freeHelpers()} of ${helpers} helpers joined within 10 s`);
      await new Promise((r) => setTimeout(r, 1));
    }
  } catch (e) {
    for (const w of started) w.terminate();
    throw e;
  }
  return mod;
}
