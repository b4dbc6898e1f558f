// Types of nina.js, the loader of @nina-rs/nina (web/www/nina.js). The binding's own types (NinaPolicy
// and the functions a loaded module exports) are wasm-bindgen's, in pkg/nina_web.d.ts.
import type * as Binding from './pkg/nina_web.js';

/** A loaded and initialised build of the package: NinaPolicy, buildInfo(), version() and the rest. */
export type NinaModule = typeof Binding;
export type { NinaPolicy } from './pkg/nina_web.js';

/** The folders of the three builds: simd128, relaxed-SIMD, and relaxed-SIMD with shared memory. */
export type NinaBuild = 'pkg' | 'pkg-relaxed' | 'pkg-threads';

/** Whether this browser's WebAssembly validates relaxed SIMD (f32x4.relaxed_madd). */
export declare const RELAXED_SIMD: boolean;

/** The build loadNina() picks here: 'pkg-relaxed' where RELAXED_SIMD, else 'pkg'. */
export declare const PKG: 'pkg' | 'pkg-relaxed';

/**
 * Sets the folder the builds and the workers are fetched from (default: the folder of nina.js itself),
 * absolute or relative to the page: a bundled app serves the package's folder, e.g. at /nina/, and
 * calls setAssetBase('/nina/') before loading. Returns the resolved URL.
 */
export declare function setAssetBase(url: string | URL): URL;

/** The folder the builds and workers are fetched from. */
export declare function assetBase(): URL;

/**
 * Imports and initialises one build (default PKG; pkg/ when the relaxed build cannot be imported).
 * Rejects, saying which file, when none can be imported.
 */
export declare function loadNina(dir?: NinaBuild): Promise<NinaModule>;

/** Whether this page can share memory with workers (SharedArrayBuffer and cross-origin isolated). */
export declare const SHARED_MEMORY: boolean;

/** Why loadNinaThreads cannot run on this page, or null when it can. */
export declare function threadsUnavailable(): string | null;

/**
 * Imports pkg-threads/ and starts `helpers` Web Workers (nina-helper.js) on its module and shared
 * memory, so the CPU path's large products run on two or more cores. Needs a cross-origin isolated
 * page (COOP same-origin, COEP require-corp). Later calls return the same module.
 */
export declare function loadNinaThreads(helpers?: number): Promise<NinaModule>;
