// Drives the map page of a running `anyd serve` in headless Chromium (Debian's /usr/bin/chromium,
// through playwright-core from api/web/node_modules). Run by api/tests/page.rs:
//   node api/tests/page/page.test.mjs <base-url> <city> <screenshot.png>
// Checks: no console errors or failed requests, nothing fetched from another host, one polygon per
// region of the city, and a click on each region's centroid shows that region's id.
import { createRequire } from 'node:module';
import { mkdtempSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join } from 'node:path';

const require = createRequire(new URL('../../web/package.json', import.meta.url));
const { chromium } = require('playwright-core');

const [base, cityCode, screenshot] = process.argv.slice(2);
if (!base || !cityCode || !screenshot) {
  console.error('usage: page.test.mjs <base-url> <city> <screenshot.png>');
  process.exit(2);
}
const origin = new URL(base).origin;
const problems = [];
const fail = (msg) => problems.push(msg);

const profile = mkdtempSync(join(tmpdir(), 'anyd-page-'));
const context = await chromium.launchPersistentContext(profile, {
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  viewport: { width: 1100, height: 760 },
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync',
    // A container's /dev/shm can be too small for Chromium's shared memory.
    '--disable-dev-shm-usage'],
});
const summary = {};
try {
  const page = context.pages()[0] || await context.newPage();
  page.on('console', (m) => { if (m.type() === 'error') fail(`console error: ${m.text()}`); });
  page.on('pageerror', (e) => fail(`page error: ${e.message}`));
  page.on('requestfailed', (r) => fail(`request failed: ${r.url()} ${r.failure()?.errorText}`));
  page.on('request', (r) => {
    const u = r.url();
    if (!u.startsWith(origin) && !u.startsWith('data:')) fail(`request to another host: ${u}`);
  });
  page.on('response', (r) => { if (r.status() >= 400) fail(`HTTP ${r.status()} for ${r.url()}`); });

  const regions = await (await fetch(`${base}/v1/regions`)).json();
  const city = regions.cities.find((c) => c.code === cityCode);
  if (!city) throw new Error(`city ${cityCode} not in /v1/regions`);

  await page.goto(`${base}/#${cityCode}`, { waitUntil: 'load' });
  await page.waitForFunction((c) => document.body.dataset.city === c, cityCode, { timeout: 15000 });
  const cells = await page.locator('path.anyd-cell').count();
  summary.cells = cells;
  const topLevel = city.regions.filter((r) => !city.regions.some((x) => x.parent === r.id));
  if (cells !== topLevel.length) fail(`${cells} polygons drawn for ${topLevel.length} regions of ${cityCode}`);
  const centroids = await page.locator('path.anyd-centroid').count();
  if (centroids !== city.regions.length) fail(`${centroids} centroids drawn for ${city.regions.length} regions`);

  const box = await page.locator('#map').boundingBox();
  summary.clicks = [];
  for (const r of topLevel) {
    const p = await page.evaluate(([lat, lon]) => {
      const pt = window.anydMap.latLngToContainerPoint([lat, lon]);
      return { x: pt.x, y: pt.y };
    }, [r.centroid.lat, r.centroid.lon]);
    await page.evaluate(() => { document.getElementById('panel').dataset.state = ''; });
    await page.mouse.click(box.x + p.x, box.y + p.y);
    await page.waitForFunction(() => ['found', 'problem'].includes(document.getElementById('panel').dataset.state), null, { timeout: 10000 });
    const shown = (await page.locator('#region-id').textContent()).trim();
    summary.clicks.push({ expected: r.id, shown });
    if (shown !== r.id) fail(`click on ${r.id}'s centroid showed ${JSON.stringify(shown)}`);
  }
  await page.screenshot({ path: screenshot });
  summary.screenshot = screenshot;
} catch (e) {
  fail(`test error: ${e.stack || e}`);
} finally {
  await context.close();
  rmSync(profile, { recursive: true, force: true });
}
console.log(JSON.stringify(summary));
if (problems.length) {
  for (const p of problems) console.error(p);
  process.exit(1);
}
