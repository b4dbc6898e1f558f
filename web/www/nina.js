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

/** Imports and initialises the package from `dir` (default PKG; pkg/ when the relaxed build is absent). */
export async function loadNina(dir = PKG) {
  const url = (d) => new URL(`./${d}/nina_web.js`, import.meta.url).href;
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
