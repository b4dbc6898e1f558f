// One worker of NinaWorkers (workers.js): its own instance of the nina wasm package (the build nina.js
// picks, as the page's) and its own policy
// on the CPU path, answering the pool's messages one at a time.
//   {op: 'load', bytes} | {op: 'preset', name, seed}  ->  {ok: true} | {error}
//   {op: 'sampleWithNoise', obs, task, z, clamp}      ->  {actions, logProb} | {error}
import { loadNina } from './nina.js';

let policy = null;
const ready = loadNina();

self.onmessage = async (ev) => {
  const m = ev.data;
  try {
    const { NinaPolicy } = await ready;
    if (m.op === 'load' || m.op === 'preset') {
      if (policy) policy.free();
      policy = m.op === 'load' ? await NinaPolicy.load(m.bytes, 'cpu') : await NinaPolicy.preset(m.name, m.seed, 'cpu');
      self.postMessage({ ok: true });
    } else if (m.op === 'sampleWithNoise') {
      const r = await policy.sampleWithNoise(m.obs, m.task, m.z, m.clamp);
      self.postMessage({ actions: r.actions, logProb: r.logProb }, [r.actions.buffer, r.logProb.buffer]);
    } else {
      throw new Error(`unknown op ${m.op}`);
    }
  } catch (e) {
    self.postMessage({ error: String(e && e.message ? e.message : e) });
  }
};
