// Drives the map page of a running `anyd serve` in headless Chromium (Debian's /usr/bin/chromium,
// through playwright-core from api/web/node_modules). Run by api/tests/page.rs:
//   node api/tests/page/page.test.mjs <base-url> <city> <screenshot.png> [<tile-origin> <attribution>]
// Checks: no console errors or failed requests, nothing fetched from another host (but the tile
// server, when one is given), one polygon per region of the city, a click on each region's
// centroid shows that region's id, hovering a cell shows its id and point count, the traces
// layer has points and its checkbox turns it off and on, and with a tile server, tiles are
// loaded from it and its attribution is shown.
import { createRequire } from 'node:module';
import { mkdtempSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join } from 'node:path';

const require = createRequire(new URL('../../web/package.json', import.meta.url));
const { chromium } = require('playwright-core');

const [base, cityCode, screenshot, tileOrigin, attribution] = process.argv.slice(2);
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
    const allowed = u.startsWith(origin) || u.startsWith('data:') || (tileOrigin && u.startsWith(tileOrigin));
    if (!allowed) fail(`request to another host: ${u}`);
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
  // Hover: the first cell's tooltip names it and its trace points.
  const first = topLevel[0];
  const at = await page.evaluate(([lat, lon]) => {
    const pt = window.anydMap.latLngToContainerPoint([lat, lon]);
    return { x: pt.x, y: pt.y };
  }, [first.centroid.lat, first.centroid.lon]);
  await page.mouse.move(box.x + at.x + 12, box.y + at.y + 12);
  const shownTip = () => [...document.querySelectorAll('.anyd-tooltip')]
    .map((t) => t.textContent).filter((t) => t.trim())[0] || '';
  // Leaflet shows the tooltip of the cell under the pointer (the one of an earlier cell closes).
  await page.waitForFunction((id) => [...document.querySelectorAll('.anyd-tooltip')]
    .some((t) => t.textContent.includes(id)), first.id, { timeout: 5000 }).catch(() => {});
  const tip = (await page.evaluate((id) => [...document.querySelectorAll('.anyd-tooltip')]
    .map((t) => t.textContent).find((t) => t.includes(id)) || '', first.id)).trim()
    || (await page.evaluate(shownTip)).trim();
  summary.tooltip = tip;
  if (!tip.includes(first.id) || !tip.includes('trace points') || !tip.includes('centroid')) {
    fail(`hover on ${first.id} showed ${JSON.stringify(tip)}`);
  }
  // The traces layer: points drawn, and the checkbox takes it off the map and back.
  const traced = await page.evaluate(() => {
    const t = window.anydTraces;
    if (!t) return { points: 0 };
    let points = 0;
    t.eachLayer((g) => { points += g.getLayers ? g.getLayers().length : 1; });
    const on = window.anydMap.hasLayer(t);
    document.getElementById('traces').click();
    const off = window.anydMap.hasLayer(t);
    document.getElementById('traces').click();
    return { points, on, off, again: window.anydMap.hasLayer(t) };
  });
  summary.traces = traced;
  if (!(traced.points > 0 && traced.on && !traced.off && traced.again)) fail(`traces layer: ${JSON.stringify(traced)}`);
  if (tileOrigin) {
    await page.waitForFunction(() => document.querySelectorAll('img.leaflet-tile-loaded').length > 0, null, { timeout: 10000 });
    summary.tiles = await page.locator('img.leaflet-tile-loaded').count();
    const credit = (await page.locator('.leaflet-control-attribution').textContent()) || '';
    summary.attribution = credit;
    if (!credit.includes(attribution)) fail(`attribution ${JSON.stringify(credit)} lacks ${JSON.stringify(attribution)}`);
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
