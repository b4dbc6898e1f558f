// MOCK of the nina-web wasm package (docs/web-api.md), in plain JavaScript, for developing the page and
// its browser test before the real build exists. Copy it to web/www/pkg/ (gitignored); the real
// `wasm-bindgen --target web` output overwrites it there.
//
// What is real: the API shape, the safetensors header parsing (config, encoder, model card come from
// the model file's metadata), the backend choice (WebGPU only when navigator.gpu gives an adapter and a
// device; 'auto' falls back to the CPU path with the same fallback_reason strings as the real package),
// errors as rejected promises, and determinism (same obs/task/z -> same actions on both paths).
// What is fake: the "flow". Actions point towards the origin with a swirl whose sign comes from the
// first noise value (so the samples show two modes), plus noise; logProb is a Gaussian log-density of z.
// On the WebGPU path every call also waits for one queue submission so that the timing is not zero.

const MOCK_NOTE = ' [MOCK nina-web, not the real runtime]';
const LOG_2PI_HALF = 0.9189385332046727;

export default async function init(_moduleOrPath) {
  // The real init() fetches and instantiates nina_web_bg.wasm; the mock has nothing to load.
  return {};
}

function parseSafetensorsMeta(bytes) {
  if (!(bytes instanceof Uint8Array)) throw new Error('model bytes must be a Uint8Array');
  if (bytes.length < 8) throw new Error(`not a safetensors file: ${bytes.length} bytes`);
  const dv = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const n = Number(dv.getBigUint64(0, true));
  if (n <= 0 || 8 + n > bytes.length) throw new Error(`not a safetensors file: header length ${n}`);
  let header;
  try {
    header = JSON.parse(new TextDecoder().decode(bytes.subarray(8, 8 + n)));
  } catch (e) {
    throw new Error(`not a safetensors file: bad header JSON (${e.message})`);
  }
  const meta = header.__metadata__ || {};
  const j = (k) => (meta[k] ? JSON.parse(meta[k]) : null);
  const config = j('nina.config');
  if (!config) throw new Error('model has no nina.config metadata (a reference state_dict needs a config.json)');
  for (const k of ['act_window_size', 'action_dim', 'vlm_dim']) {
    if (!(config[k] > 0)) throw new Error(`config.${k} must be positive`);
  }
  return { config, encoder: j('nina.encoder'), card: j('nina.model_card') };
}

// Deterministic PRNG (mulberry32) + Box-Muller. The real package uses ChaCha8(seed) like native nina.
function normals(seed, count) {
  let a = Number(BigInt.asUintN(32, BigInt(seed))) >>> 0;
  const rnd = () => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
  const out = new Float32Array(count);
  for (let i = 0; i < count; i += 2) {
    const u = Math.max(rnd(), 1e-12), v = rnd();
    const r = Math.sqrt(-2 * Math.log(u));
    out[i] = r * Math.cos(2 * Math.PI * v);
    if (i + 1 < count) out[i + 1] = r * Math.sin(2 * Math.PI * v);
  }
  return out;
}

async function chooseBackend(backend) {
  if (backend !== 'auto' && backend !== 'webgpu' && backend !== 'cpu') {
    throw new Error(`unknown backend '${backend}' (expected 'auto', 'webgpu' or 'cpu')`);
  }
  if (backend === 'cpu') return { device: null, info: cpuInfo(null) };
  let reason = null, device = null, adapter = null;
  if (typeof navigator === 'undefined' || !navigator.gpu) {
    reason = 'navigator.gpu is not available';
  } else {
    adapter = await navigator.gpu.requestAdapter();
    if (!adapter) reason = 'no WebGPU adapter';
    else {
      try {
        device = await adapter.requestDevice();
      } catch (e) {
        reason = `device request failed: ${e && e.message ? e.message : e}`;
      }
    }
  }
  if (reason) {
    if (backend === 'webgpu') throw new Error(`WebGPU backend unavailable: ${reason}`);
    return { device: null, info: cpuInfo(reason) };
  }
  const ai = adapter.info || {};
  const name = [ai.vendor, ai.architecture, ai.device, ai.description].filter(Boolean).join(' ') || 'unknown adapter';
  const device_type = adapter.isFallbackAdapter || ai.isFallbackAdapter ? 'Cpu' : 'Other';
  return {
    device,
    info: {
      path: 'wgsl',
      adapter: { name, backend: 'BrowserWebGpu', device_type, driver: ai.driver || '' },
      fallback_reason: null,
      description: `WebGPU: fused WGSL kernels on ${name} (${device_type === 'Cpu' ? 'software adapter' : 'GPU'})` + MOCK_NOTE,
    },
  };
}

function cpuInfo(reason) {
  return {
    path: 'cpu',
    adapter: null,
    fallback_reason: reason,
    description: 'CPU: f32 fast path in WebAssembly, one thread' + (reason ? ` (WebGPU not used: ${reason})` : '') + MOCK_NOTE,
  };
}

export class NinaPolicy {
  constructor(parsed, chosen, loadMs) {
    this._cfg = parsed.config;
    this._enc = parsed.encoder;
    this._card = parsed.card;
    this._device = chosen.device;
    this._info = chosen.info;
    this._loadMs = loadMs;
    this._freed = false;
    const d = this._card && typeof this._card.data === 'object' ? this._card.data : null;
    this._a2s = d && d.action_to_state > 0 ? d.action_to_state : 0.06253157980863847;
  }

  static async load(bytes, backend = 'auto') {
    const t0 = performance.now();
    const parsed = parseSafetensorsMeta(bytes);
    const chosen = await chooseBackend(backend);
    if (chosen.device) {
      // "compile the kernels": one empty submission, like the real warm-up dispatch.
      chosen.device.queue.submit([]);
      await chosen.device.queue.onSubmittedWorkDone();
    }
    await new Promise((r) => setTimeout(r, 150)); // let the page show "compiling kernels"
    return new NinaPolicy(parsed, chosen, performance.now() - t0);
  }

  _check() {
    if (this._freed) throw new Error('policy was freed');
  }
  backendInfo() { this._check(); return JSON.parse(JSON.stringify(this._info)); }
  config() { this._check(); return { ...this._cfg }; }
  modelCard() { this._check(); return this._card ? JSON.parse(JSON.stringify(this._card)) : null; }
  encoder() { this._check(); return this._enc ? JSON.parse(JSON.stringify(this._enc)) : null; }
  loadMs() { this._check(); return this._loadMs; }
  free() {
    this._freed = true;
    if (this._device) this._device.destroy();
    this._device = null;
  }

  _obsState(obs) {
    if (!(obs instanceof Float32Array)) throw new Error('obs must be a Float32Array');
    const want = this._enc ? this._enc.state_dim : this._cfg.vlm_dim;
    if (obs.length !== want) {
      throw new Error(`obs has length ${obs.length}, expected ${this._enc ? 'state_dim' : 'vlm_dim'} = ${want}`);
    }
    for (const v of obs) if (!Number.isFinite(v)) throw new Error('obs contains NaN or infinity');
    return [obs[0] || 0, obs[1] || 0];
  }

  _task(task) {
    const nt = this._enc ? this._enc.num_tasks : 0;
    if (nt > 0 && !(task >= 0 && task < nt)) throw new Error(`task ${task} out of range (num_tasks = ${nt})`);
    return nt > 0 ? task : 0;
  }

  // The fake flow: one chunk per sample, rolled forward inside so that later actions fit.
  _inverse(s0, task, z, n, clamp) {
    const T = this._cfg.act_window_size, D = this._cfg.action_dim;
    const out = new Float32Array(n * T * D), lp = new Float32Array(n);
    const swirl = 0.03 + 0.003 * (task % 7);
    for (let i = 0; i < n; i++) {
      const zi = z.subarray(i * T * D, (i + 1) * T * D);
      const mode = zi[0] >= 0 ? 1 : -1;
      let x = s0[0], y = s0[1], l = 0;
      for (let t = 0; t < T; t++) {
        let ax = (-0.05 * x - mode * swirl * y) / this._a2s + 0.06 * zi[t * D];
        let ay = (-0.05 * y + mode * swirl * x) / this._a2s + 0.06 * (D > 1 ? zi[t * D + 1] : 0);
        const cx = Math.max(-1, Math.min(1, ax)), cy = Math.max(-1, Math.min(1, ay));
        if (clamp) { ax = cx; ay = cy; }
        out[(i * T + t) * D] = ax;
        if (D > 1) out[(i * T + t) * D + 1] = ay;
        x += this._a2s * cx; y += this._a2s * cy;
      }
      for (const v of zi) l -= 0.5 * v * v + LOG_2PI_HALF;
      lp[i] = l;
    }
    return { actions: out, logProb: lp };
  }

  async _gpuTick() {
    if (this._device) {
      this._device.queue.submit([]);
      await this._device.queue.onSubmittedWorkDone();
    }
  }

  async sample(obs, task, n, temperature, seed) {
    this._check();
    const t0 = performance.now();
    const s0 = this._obsState(obs), tk = this._task(task);
    if (!(n >= 1)) throw new Error(`n must be at least 1, got ${n}`);
    if (!(temperature >= 0) || !Number.isFinite(temperature)) throw new Error(`temperature must be finite and >= 0, got ${temperature}`);
    const T = this._cfg.act_window_size, D = this._cfg.action_dim;
    const z = normals(seed, n * T * D).map((v) => v * temperature);
    const r = this._inverse(s0, tk, z, n, true);
    await this._gpuTick();
    return { actions: r.actions, logProb: r.logProb, ms: performance.now() - t0 };
  }

  /** The mock has no GPU device: like the CPU path of the real package, it resolves to null. */
  async bareRoundTripMs(_iters) { this._check(); return null; }

  async sampleWithNoise(obs, task, z, clamp) {
    this._check();
    const t0 = performance.now();
    const s0 = this._obsState(obs), tk = this._task(task);
    const TD = this._cfg.act_window_size * this._cfg.action_dim;
    if (!(z instanceof Float32Array)) throw new Error('z must be a Float32Array');
    if (z.length === 0 || z.length % TD !== 0) throw new Error(`z has length ${z.length}, expected a multiple of T*D = ${TD}`);
    const r = this._inverse(s0, tk, z, z.length / TD, !!clamp);
    await this._gpuTick();
    return { actions: r.actions, logProb: r.logProb, ms: performance.now() - t0 };
  }

  async logProb(obs, task, actions) {
    this._check();
    this._obsState(obs); this._task(task);
    const TD = this._cfg.act_window_size * this._cfg.action_dim;
    if (!(actions instanceof Float32Array) || actions.length % TD !== 0) throw new Error(`actions must be a Float32Array of n*T*D (T*D = ${TD})`);
    const n = actions.length / TD, lp = new Float32Array(n);
    for (let i = 0; i < n; i++) {
      let l = 0;
      for (let k = 0; k < TD; k++) { const v = actions[i * TD + k]; l -= 0.5 * v * v + LOG_2PI_HALF; }
      lp[i] = l;
    }
    await this._gpuTick();
    return lp;
  }
}
