// The map page of `anyd serve`: draws a city's region cells and centroids from the API, the trace
// points they were built from as a layer that can be turned off, a region's id, point count and
// centroid on hover, and looks up the region of any clicked point. Plain JS over Leaflet;
// everything comes from this server, except the tiles of a configured tile layer.
'use strict';

(async function main() {
  const $ = (id) => document.getElementById(id);
  const getJson = async (url) => {
    const r = await fetch(url);
    const body = await r.json();
    if (!r.ok) throw Object.assign(new Error(body.title || r.statusText), { problem: body });
    return body;
  };

  const config = await getJson('/assets/config.json');
  const map = L.map('map', { zoomSnap: 0.25, preferCanvas: false });
  window.anydMap = map; // for the browser test and for poking at the page from devtools
  if (config.tile_url) {
    window.anydTiles = L.tileLayer(config.tile_url, { maxZoom: 19, attribution: config.tile_attribution || '' }).addTo(map);
  }
  // Trace points by thousands draw on a canvas, not as one SVG element each.
  const traceRenderer = L.canvas({ padding: 0.2 });
  const tracesBox = $('traces');
  tracesBox.disabled = !config.traces;
  if (!config.traces) tracesBox.parentElement.title = 'No traces are configured (anyd serve --traces DIR)';

  // Distinct hues by vocabulary index: neighbouring indices get far-apart colours.
  const colour = (index) => `hsl(${(index * 137.508) % 360}, 65%, 55%)`;

  const regions = await getJson('/v1/regions');
  $('version').textContent = `map ${regions.version.slice(0, 19)}…`;
  const select = $('city');
  for (const c of regions.cities) select.add(new Option(`${c.code} — ${c.name}`, c.code));

  let layer = null;
  let traces = null;
  const showTraces = () => {
    if (!traces) return;
    if (tracesBox.checked) traces.addTo(map); else traces.remove();
  };
  tracesBox.addEventListener('change', showTraces);

  async function showCity(code) {
    const city = regions.cities.find((c) => c.code === code) || regions.cities[0];
    if (!city) return;
    select.value = city.code;
    document.body.dataset.city = '';
    const query = config.traces ? '?traces=true' : '';
    const all = await getJson(`/v1/regions/${encodeURIComponent(city.code)}.geojson${query}`);
    const kind = (k) => all.features.filter((f) => (f.properties || {}).kind === k);
    if (layer) layer.remove();
    if (traces) traces.remove();
    const centroid = new Map(kind('centroid').map((f) => [f.properties.region, f.geometry.coordinates]));
    const points = new Map(city.regions.map((r) => [r.id, r.points]));
    layer = L.geoJSON({ type: 'FeatureCollection', features: [...kind('cell'), ...kind('centroid')] }, {
      // GeoJSON applies `style` to every vector layer, centroid markers included.
      style: (f) => {
        const p = f.properties || {};
        if (p.kind === 'centroid') {
          return { className: `anyd-centroid anyd-region-${p.region}`, radius: 5, color: '#1d2733',
                   weight: 1.5, fillColor: '#fff', fillOpacity: 1 };
        }
        return { className: `anyd-cell anyd-region-${p.region}`, color: '#1d2733', weight: 1,
                 fillColor: p.colour || colour(p.index ?? 0), fillOpacity: 0.45 };
      },
      pointToLayer: (f, latlng) => L.circleMarker(latlng, { radius: 5, interactive: false }),
      // Hover on a cell: its id, points and centroid. Clicks still reach the map (Leaflet's
      // bubblingMouseEvents), so that every click is a lookup.
      onEachFeature: (f, l) => {
        const p = f.properties || {};
        if (p.kind !== 'cell') return;
        const [lon, lat] = centroid.get(p.region) || [NaN, NaN];
        const n = points.get(p.region) ?? p.points;
        l.bindTooltip(`<b>${p.region}</b> · ${Number(n).toLocaleString('en')} trace points<br>centroid ${lat.toFixed(4)}, ${lon.toFixed(4)}`,
          { sticky: true, className: 'anyd-tooltip' });
      },
    }).addTo(map);
    // The traces layer, under the centroids: one small dot per (sampled) trace point.
    const tracePoints = kind('traces');
    traces = tracePoints.length ? L.geoJSON({ type: 'FeatureCollection', features: tracePoints }, {
      pointToLayer: (f, latlng) => L.circleMarker(latlng, {
        renderer: traceRenderer, radius: 1.5, stroke: false, fillColor: '#1d2733', fillOpacity: 0.35,
        interactive: false,
      }),
    }) : null;
    window.anydTraces = traces;
    showTraces();
    layer.bringToFront();
    const e = city.extent;
    map.fitBounds([[e.south, e.west], [e.north, e.east]]);
    const legend = $('legend');
    const cellColour = new Map(kind('cell').map((f) => [f.properties.region, f.properties.colour]));
    legend.replaceChildren(...city.regions.map((r) => {
      const li = document.createElement('li');
      const sw = document.createElement('span');
      sw.className = 'swatch';
      sw.style.background = cellColour.get(r.id) || colour(r.index);
      li.append(sw, `${r.id} (${r.points} points)`);
      return li;
    }));
    history.replaceState(null, '', `#${city.code}`);
    document.body.dataset.city = city.code; // "drawn" marker for the browser test
  }

  select.addEventListener('change', () => showCity(select.value));

  let marker = null;
  map.on('click', async (ev) => {
    const { lat, lng } = ev.latlng.wrap();
    if (marker) marker.remove();
    marker = L.circleMarker([lat, lng], { radius: 4, color: '#a3262a', interactive: false }).addTo(map);
    const problem = $('problem');
    const answer = $('answer');
    $('panel').dataset.state = 'loading';
    try {
      const r = await getJson(`/v1/region?lat=${lat.toFixed(7)}&lon=${lng.toFixed(7)}`);
      $('region-id').textContent = r.region;
      $('region-index').textContent = r.region_index;
      $('region-city').textContent = `${r.city} (${r.city_name})`;
      $('region-distance').textContent = `${Math.round(r.distance_m)} m`;
      $('region-point').textContent = `${lat.toFixed(5)}, ${lng.toFixed(5)}`;
      answer.hidden = false;
      problem.hidden = true;
      $('panel').dataset.state = 'found';
    } catch (err) {
      answer.hidden = true;
      problem.hidden = false;
      problem.textContent = err.problem ? `${err.problem.title}: ${err.problem.detail}` : String(err);
      $('panel').dataset.state = 'problem';
    }
  });

  await showCity(decodeURIComponent(location.hash.slice(1)));
})().catch((err) => {
  // A failure is shown on the page, and logged (the browser test fails on console errors).
  console.error('anyd map page:', err);
  const p = document.getElementById('problem');
  if (p) { p.hidden = false; p.textContent = String(err.message || err); }
});
