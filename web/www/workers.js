// NinaWorkers: the CPU path in wasm on several cores. N Web Workers (nina-worker.js), each with its own
// instance of the package and the same model, split one batched call by its samples: worker i takes a
// contiguous share of the rows of z, and the shares come back in order. No shared memory, so it needs no
// cross-origin isolation; a call of fewer samples than workers uses fewer workers. Each sample's chunk
// is computed from its own row of noise and the observation alone, so the joined result is the
// one-thread call's (to the last bits of the GEMM tiling: within 1e-6 here, docs/web-api.md).
//
//   const w = await NinaWorkers.preset('nina-transformer', 0, 2);   // or NinaWorkers.load(bytes, 2)
//   const { actions, logProb } = await w.sampleWithNoise(h, 0, z, false);
//   w.free();

import { assetBase } from './nina.js';

function call(worker, msg, transfer = []) {
  return new Promise((resolve, reject) => {
    worker.onmessage = (ev) => (ev.data && ev.data.error ? reject(new Error(ev.data.error)) : resolve(ev.data));
    worker.onerror = (ev) => reject(new Error(`nina worker: ${ev.message || 'failed to start'}`));
    worker.postMessage(msg, transfer);
  });
}

export class NinaWorkers {
  constructor(workers, chunk) {
    this.workers = workers;
    this.chunk = chunk; // T * D values per sample
    this.busy = false;
  }

  static async spawn(n, msg, chunk) {
    if (!(Number.isInteger(n) && n >= 1 && n <= 64)) throw new Error(`workers: must be 1 to 64, got ${n}`);
    const ws = Array.from({ length: n }, () => new Worker(new URL('./nina-worker.js', assetBase()), { type: 'module' }));
    try {
      await Promise.all(ws.map((w) => call(w, msg)));
    } catch (e) {
      ws.forEach((w) => w.terminate());
      throw e;
    }
    return new NinaWorkers(ws, chunk);
  }

  /** A model file's bytes on `n` workers; `chunk` = T * D of its config. */
  static load(bytes, n, chunk) {
    return NinaWorkers.spawn(n, { op: 'load', bytes }, chunk);
  }

  /** A preset (seeded random weights, as NinaPolicy.preset) on `n` workers. */
  static preset(name, seed, n, chunk) {
    return NinaWorkers.spawn(n, { op: 'preset', name, seed }, chunk);
  }

  get size() {
    return this.workers.length;
  }

  /** NinaPolicy.sampleWithNoise over the workers: z holds n * T * D values. */
  async sampleWithNoise(obs, task, z, clamp) {
    if (this.busy) throw new Error('these workers are busy with another call: await it before the next');
    const n = z.length / this.chunk;
    if (!Number.isInteger(n) || n < 1) throw new Error(`input \`z\`: expected a whole number of chunks of ${this.chunk} values, got ${z.length}`);
    this.busy = true;
    try {
      const k = Math.min(this.workers.length, n);
      const shares = [];
      for (let i = 0, start = 0; i < k; i++) {
        const rows = Math.floor(n / k) + (i < n % k ? 1 : 0);
        shares.push([start, rows]);
        start += rows;
      }
      const parts = await Promise.all(shares.map(([start, rows], i) => {
        const zi = z.slice(start * this.chunk, (start + rows) * this.chunk);
        return call(this.workers[i], { op: 'sampleWithNoise', obs, task, z: zi, clamp }, [zi.buffer]);
      }));
      const actions = new Float32Array(z.length), logProb = new Float32Array(n);
      parts.forEach((p, i) => {
        const [start] = shares[i];
        actions.set(p.actions, start * this.chunk);
        logProb.set(p.logProb, start);
      });
      return { actions, logProb };
    } finally {
      this.busy = false;
    }
  }

  free() {
    this.workers.forEach((w) => w.terminate());
    this.workers = [];
  }
}
