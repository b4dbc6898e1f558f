// Types of workers.js (@nina-rs/nina/workers): the CPU path in wasm on several Web Workers, one
// batched call split by its samples (no shared memory, so no cross-origin isolation needed).

/** What a call returns: n * T * D actions and one log-likelihood per sample. */
export interface NinaSamples {
  actions: Float32Array;
  logProb: Float32Array;
}

export declare class NinaWorkers {
  /** A model file's bytes on `n` workers (1 to 64); `chunk` = T * D of its config. */
  static load(bytes: Uint8Array, n: number, chunk: number): Promise<NinaWorkers>;
  /** A preset (seeded random weights, as NinaPolicy.preset) on `n` workers; `chunk` = T * D. */
  static preset(name: string, seed: number, n: number, chunk: number): Promise<NinaWorkers>;
  /** How many workers serve this pool. */
  readonly size: number;
  /** NinaPolicy.sampleWithNoise over the workers: `z` holds n * T * D values; one call at a time. */
  sampleWithNoise(obs: Float32Array, task: number, z: Float32Array, clamp: boolean): Promise<NinaSamples>;
  /** Terminates the workers. */
  free(): void;
}
