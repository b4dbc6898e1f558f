import { chromium } from 'playwright-core';
const url = process.argv[2];
const ctx = await chromium.launchPersistentContext('/tmp/bt/profile-' + Date.now(), { executablePath: '/usr/bin/chromium', headless: true,
  args: ['--no-sandbox', '--disable-quic', '--no-first-run', '--disable-background-networking', '--enable-unsafe-webgpu'] });
const page = ctx.pages()[0] || await ctx.newPage();
page.on('console', (m) => { if (m.type() === 'error' || m.type() === 'warning') console.log('[console]', m.type(), m.text().slice(0, 300)); });
page.on('pageerror', (e) => console.log('[pageerror]', String(e).slice(0, 300)));
await page.goto(url, { waitUntil: 'load' });
await page.waitForFunction(() => ['1', 'error'].includes(document.body.dataset.benchDone), null, { timeout: 900000, polling: 500 });
const st = await page.evaluate(() => ({ done: document.body.dataset.benchDone, err: document.getElementById('bench-error').textContent, json: document.getElementById('bench-json').textContent, dl: document.getElementById('env-downloads').textContent }));
console.log('done', st.done, st.err, '\n', st.dl);
if (st.json) {
  const f = JSON.parse(st.json);
  for (const r of f.results) console.log([r.model, r.path, r.adapter, r.batch, r.median_ms.toFixed(3), r.max_abs_diff.toExponential(1), r.status.slice(0, 160)].join(' | '));
  (await import('fs')).writeFileSync('/tmp/bt/out.json', st.json);
}
await ctx.close();
