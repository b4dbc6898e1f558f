// Writes a parity JSON (the format web/e2e/run.mjs reads from NINA_PARITY_JSON) computed by the MOCK
// package, to exercise the parity checks before the native CLI can write the real one:
//     node web/e2e/mock-parity.mjs web/www/pkg/mock-lasa.safetensors pkg/mock-lasa.safetensors /tmp/parity.json
// (model file on disk, the same model as a URL path under web/www, output path)
import fs from 'node:fs';
import { NinaPolicy } from '../www/pkg-mock/nina_web.js';

const [file, url, out] = process.argv.slice(2);
if (!out) { console.error('usage: node mock-parity.mjs MODEL_FILE MODEL_URL_UNDER_WWW OUT.json'); process.exit(2); }
const policy = await NinaPolicy.load(new Uint8Array(fs.readFileSync(file)), 'cpu');
const { act_window_size: T, action_dim: D } = policy.config();
const n = 3, obs = [0.41, -0.27], task = 12;
const z = Array.from({ length: n * T * D }, (_, i) => 1.7 * Math.sin(1.3 * i + 0.5));
const r = await policy.sampleWithNoise(Float32Array.from(obs), task, Float32Array.from(z), false);
fs.writeFileSync(out, JSON.stringify({ model: url, obs, task, z, expected: Array.from(r.actions),
  expected_log_prob: Array.from(r.logProb), note: 'written by web/e2e/mock-parity.mjs from the MOCK package' }));
console.log(`wrote ${out}: ${r.actions.length} values`);
