// The closed-loop LASA rollout the demo page draws, as a module of its own: the page (app.js), the
// preset search (web/tools/find-presets.mjs) and the browser test (web/e2e/run.mjs) all run this one.
//
// A rollout starts K samples at one state: one sample() call with n = K gives every sample its first
// chunk of T velocities; after that each sample re-plans on its own (n = 1) from the state it reached,
// until it is within NEAR of the origin, leaves |s| > FAR, turns non-finite, or has used maxChunks.

export const NEAR = 0.02;   // "near the origin": the goal ring, state units
export const FAR = 3;       // a sample that wanders this far out is stopped
export const MAX_CHUNKS = 30;

/** Seed of sample `sample`'s chunk `chunk` (chunk >= 1), from the rollout's seed (0 to 2^53 - 1). */
export function mixSeed(seed, chunk, sample) {
  const lo = seed % 4294967296, hi = Math.floor(seed / 4294967296);
  let h = (lo >>> 0) ^ Math.imul(hi >>> 0, 0x27d4eb2f) ^ Math.imul(chunk + 1, 0x9e3779b1) ^ Math.imul(sample + 1, 0x85ebca77);
  h = Math.imul(h ^ (h >>> 16), 0x7feb352d);
  h = Math.imul(h ^ (h >>> 15), 0x846ca68b);
  return (h ^ (h >>> 16)) >>> 0;
}

/** A fresh rollout record (the page animates it while it fills). */
export function newRollout({ start, task, k, temperature, seed, maxChunks = MAX_CHUNKS, a2s }) {
  return {
    start: start.slice(), task, k, temperature, seed, maxChunks, a2s,
    samples: Array.from({ length: k }, () => ({ states: [start.slice()], replans: [0], logps: [], status: 'running' })),
    calls: [],              // { n, ms } per sample() call
    finished: false, cancelled: false, error: null,
  };
}

function applyChunk(ro, s, actions, offset, logp, T, D) {
  let [x, y] = s.states[s.states.length - 1];
  for (let t = 0; t < T; t++) {
    x += ro.a2s * actions[offset + t * D];
    y += ro.a2s * actions[offset + t * D + 1];
    s.states.push([x, y]);
  }
  s.logps.push(logp);
  s.replans.push(s.states.length - 1);
  const r = Math.hypot(x, y);
  if (!Number.isFinite(r) || !Number.isFinite(logp)) s.status = 'non-finite';
  else if (r < NEAR) s.status = 'reached';
  else if (r > FAR) s.status = 'diverged';
  else if (s.logps.length >= ro.maxChunks) s.status = 'budget';
}

/**
 * Runs `ro` to the end. `call(obs, task, n, temperature, seed)` must resolve to the binding's
 * { actions, logProb, ms } (or null to stop: the caller cancelled); `onChunk()` runs after every chunk.
 */
export async function runRollout(ro, call, { T, D, onChunk = () => {} }) {
  const obs = new Float32Array(2);
  const TD = T * D;
  try {
    obs.set(ro.start);
    const r = await call(obs, ro.task, ro.k, ro.temperature, ro.seed);
    if (!r) return ro;
    ro.calls.push({ n: ro.k, ms: r.ms });
    ro.samples.forEach((s, i) => applyChunk(ro, s, r.actions, i * TD, r.logProb[i], T, D));
    onChunk();
    for (let c = 1; c < ro.maxChunks; c++) {
      const active = ro.samples.map((s, i) => [s, i]).filter(([s]) => s.status === 'running');
      if (!active.length) break;
      for (const [s, i] of active) {
        obs.set(s.states[s.states.length - 1]);
        const rc = await call(obs, ro.task, 1, ro.temperature, mixSeed(ro.seed, c, i));
        if (!rc) return ro;
        ro.calls.push({ n: 1, ms: rc.ms });
        applyChunk(ro, s, rc.actions, 0, rc.logProb[0], T, D);
        onChunk();
      }
    }
  } catch (e) {
    ro.error = e;
  } finally {
    ro.finished = true;
  }
  return ro;
}

/**
 * How clearly the samples split into two groups of paths (the preset search's measure, web/README.md):
 * d(i, j) is the symmetric mean closest-point distance between paths i and j (how far apart their
 * routes are, whatever their speeds); over every split of the samples into two groups of at least two,
 * the best `between - within` (mean d across the groups minus mean d inside them), in state units.
 * About 0.02 for one bundle of paths (the README's example); 0.04 and more is two bundles a reader sees
 * on the canvas (the page's presets score 0.043 to 0.187).
 */
export function splitScore(samples) {
  const k = samples.length;
  if (k < 4) return { score: 0, groups: [] };
  const near = (p, path) => {
    let best = Infinity;
    for (const q of path) best = Math.min(best, Math.hypot(p[0] - q[0], p[1] - q[1]));
    return best;
  };
  const oneWay = (a, b) => a.reduce((sum, p) => sum + near(p, b), 0) / a.length;
  const d = Array.from({ length: k }, () => new Float64Array(k));
  for (let i = 0; i < k; i++) {
    for (let j = i + 1; j < k; j++) {
      const a = samples[i].states, b = samples[j].states;
      d[i][j] = d[j][i] = (oneWay(a, b) + oneWay(b, a)) / 2;
    }
  }
  let best = { score: -Infinity, groups: [] };
  for (let mask = 1; mask < (1 << (k - 1)); mask++) { // sample k-1 always in group 0: each split once
    const a = [], b = [];
    for (let i = 0; i < k; i++) ((mask >> i) & 1 ? b : a).push(i);
    if (a.length < 2 || b.length < 2) continue;
    let cross = 0, nc = 0, inside = 0, ni = 0;
    for (let i = 0; i < k; i++) {
      for (let j = i + 1; j < k; j++) {
        const same = ((mask >> i) & 1) === ((mask >> j) & 1);
        if (same) { inside += d[i][j]; ni++; } else { cross += d[i][j]; nc++; }
      }
    }
    const score = cross / nc - inside / ni;
    if (score > best.score) best = { score, groups: [a, b] };
  }
  return best;
}
