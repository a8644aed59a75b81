// Checks that the vendored Leaflet files (served by `anyd serve`, embedded in the binary) are
// byte-identical to the npm package pinned in package.json. Run after `npm ci`: `npm run check-vendor`.
import { readFileSync } from 'node:fs';
import { createHash } from 'node:crypto';

const pinned = JSON.parse(readFileSync(new URL('./package.json', import.meta.url))).dependencies.leaflet;
const installed = JSON.parse(readFileSync(new URL('./node_modules/leaflet/package.json', import.meta.url))).version;
if (installed !== pinned) {
  console.error(`node_modules has leaflet ${installed}, package.json pins ${pinned}: run npm ci`);
  process.exit(1);
}
const pairs = [
  ['node_modules/leaflet/dist/leaflet.js', 'vendor/leaflet.js'],
  ['node_modules/leaflet/dist/leaflet.css', 'vendor/leaflet.css'],
  ['node_modules/leaflet/LICENSE', 'vendor/LEAFLET-LICENSE'],
];
const sha = (p) => createHash('sha256').update(readFileSync(new URL(p, import.meta.url))).digest('hex');
let bad = 0;
for (const [npm, vendored] of pairs) {
  if (sha(npm) !== sha(vendored)) {
    console.error(`${vendored} differs from ${npm}: copy it again`);
    bad++;
  }
}
if (bad) process.exit(1);
console.log(`vendor/ matches leaflet ${pinned}`);
