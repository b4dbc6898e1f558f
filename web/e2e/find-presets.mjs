// Finds the demo page's presets: start states where the 8 samples of the page's rollout visibly split
// between modes, for each of LASA's 4 multimodal shapes. It runs the page's own rollout (www/rollout.js)
// on the real wasm package (CPU path) in headless Chromium, over a grid of start states and a few seeds,
// and ranks the starts by rollout.js's splitScore (web/README.md, "Presets").
//
//     (cd web/e2e && npm ci) && bash web/build.sh
//     node web/e2e/find-presets.mjs [--model models/lasa-mlp.safetensors] [--step 0.125] [--seeds 0,1,2]
//
// It serves web/www itself (python3 web/serve.py on a free port) and writes
// web/e2e/artifacts/presets.json (every start's scores) and prints the best starts per shape.

import { chromium } from 'playwright-core';
import { spawn } from 'node:child_process';
import fs from 'node:fs';
import net from 'node:net';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const HERE = path.dirname(fileURLToPath(import.meta.url));
const WEB = path.join(HERE, '..');
const arg = (k, d) => { const i = process.argv.indexOf(k); return i > 0 ? process.argv[i + 1] : d; };
const MODEL = arg('--model', 'models/lasa-mlp.safetensors');
const STEP = Number(arg('--step', '0.125'));
const SEEDS = arg('--seeds', '0,1,2').split(',').map(Number);
const TASKS = arg('--tasks', '12,13,14,15').split(',').map(Number);
const CHROMIUM = process.env.CHROMIUM || '/usr/bin/chromium';

const port = await new Promise((r) => { const s = net.createServer(); s.listen(0, '127.0.0.1', () => { const p = s.address().port; s.close(() => r(p)); }); });
const srv = spawn('python3', [path.join(WEB, 'serve.py'), String(port)], { stdio: 'ignore' });
const BASE = `http://127.0.0.1:${port}/`;
for (let i = 0; i < 50; i++) { try { if ((await fetch(BASE + 'rollout.js')).ok) break; } catch { /* not yet */ } await new Promise((r) => setTimeout(r, 100)); }

const dir = fs.mkdtempSync(path.join(os.tmpdir(), 'nina-presets-'));
const ctx = await chromium.launchPersistentContext(dir, { executablePath: CHROMIUM, headless: true, args: ['--no-sandbox'] });
try {
  const page = ctx.pages()[0] ?? await ctx.newPage();
  await page.goto(BASE + 'rollout.js');
  const t0 = Date.now();
  const out = await page.evaluate(async ({ model, step, seeds, tasks }) => {
    const nina = await import('./pkg/nina_web.js');
    await nina.default();
    const R = await import('./rollout.js');
    const demos = await (await fetch('lasa_demos.json')).json();
    const bytes = new Uint8Array(await (await fetch(model)).arrayBuffer());
    const pol = await nina.NinaPolicy.load(bytes, 'cpu');
    const cfg = pol.config(), card = pol.modelCard();
    const a2s = card && card.data && Number(card.data.action_to_state) > 0 ? Number(card.data.action_to_state) : demos.action_to_state;
    const call = (obs, task, n, temp, seed) => pol.sample(obs, task, n, temp, seed);
    async function score(task, start) {
      const per = [];
      for (const seed of seeds) {
        const ro = R.newRollout({ start, task, k: 8, temperature: 1, seed, a2s });
        await R.runRollout(ro, call, { T: cfg.act_window_size, D: cfg.action_dim });
        if (ro.error) throw ro.error;
        const sp = R.splitScore(ro.samples);
        per.push({ seed, score: sp.score, groups: sp.groups, reached: ro.samples.filter((s) => s.status === 'reached').length });
      }
      const mean = per.reduce((a, p) => a + p.score, 0) / per.length;
      const reached = per.reduce((a, p) => a + p.reached, 0) / (8 * per.length);
      return { task, start, mean, reached, per };
    }
    const res = [];
    for (const task of tasks) {
      for (let x = -1 + step; x < 1 - 1e-9; x += step) {
        for (let y = -1 + step; y < 1 - 1e-9; y += step) {
          res.push(await score(task, [Math.round(x * 1000) / 1000, Math.round(y * 1000) / 1000]));
        }
      }
      res.push({ ...(await score(task, demos.shapes[task].demo[0])), demoStart: true });
    }
    const readme = await score(13, [0.5, -0.3]);
    return { model, step, seeds, a2s, res, readme };
  }, { model: MODEL, step: STEP, seeds: SEEDS, tasks: TASKS });
  out.seconds = (Date.now() - t0) / 1000;
  fs.mkdirSync(path.join(HERE, 'artifacts'), { recursive: true });
  const file = path.join(HERE, 'artifacts', 'presets.json');
  fs.writeFileSync(file, JSON.stringify(out));
  const best = (r) => r.per.reduce((a, b) => (b.score > a.score ? b : a));
  const fmt = (r) => `(${r.start.map((v) => v.toFixed(3)).join(', ')}): mean split ${r.mean.toFixed(3)} over seeds ${SEEDS.join(',')}; ` +
    `best seed ${best(r).seed}: ${best(r).score.toFixed(3)} (groups ${best(r).groups.map((g) => g.length).join('+')}); ${(100 * r.reached).toFixed(0)}% reach the goal`;
  console.log(`${MODEL}: ${out.res.length + 1} starts x ${SEEDS.length} seeds in ${out.seconds.toFixed(0)} s (action_to_state ${out.a2s})`);
  for (const task of TASKS) {
    const mine = out.res.filter((r) => r.task === task && !r.demoStart);
    const good = mine.filter((r) => r.reached >= 0.75 && best(r).score >= 0.04).sort((a, b) => b.mean - a.mean);
    console.log(`\nshape ${task}: ${good.length} of ${mine.length} starts split (a seed's split >= 0.04, >= 75% reach the goal); best:`);
    for (const r of good.slice(0, 5)) console.log(`  ${fmt(r)}`);
    const d = out.res.find((r) => r.task === task && r.demoStart);
    console.log(`  the demo's start ${fmt(d)}`);
  }
  console.log(`\nthe README's example, shape 13 ${fmt(out.readme)}`);
  console.log(`\nwrote ${file}`);
} finally {
  await ctx.close();
  srv.kill();
  fs.rmSync(dir, { recursive: true, force: true });
}
