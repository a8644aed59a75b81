//! What the service serves: the region map and the model ensemble, loaded together into one
//! [`Loaded`] value that a reload swaps atomically ([`AppState::reload`]).

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::SystemTime;

use anyd_regions::{LatLon, RegionIndex, RegionMap};
use arc_swap::ArcSwap;
use serde::Serialize;

use super::admission::Admission;
use super::config::{ServeConfig, MAX_PAGE_TRACE_POINTS};
use super::metrics::Metrics;
use super::models::Models;
use super::pixel_budget::PixelBudget;

/// A region map with its lookup index.
#[derive(Debug)]
pub struct MapState {
    pub index: RegionIndex,
    /// Per region index: the parts of a `GET /v1/region` answer that only depend on the region,
    /// already JSON (see [`RegionJson`]).
    region_json: Vec<Option<RegionJson>>,
    /// `,"map_version":"…"}`: the answer's end.
    map_version_json: Box<str>,
    /// Per city (by position): the trace points the map page draws (`ServeConfig::traces`).
    pub traces: Vec<Vec<LatLon>>,
}

/// The JSON of one region's fixed fields, written once per map instead of once per request:
/// `,"city":"…","city_name":"…","region":"…","region_index":N,"distance_m":`.
#[derive(Debug)]
pub struct RegionJson {
    /// Index into `RegionMap::cities` of the city this region belongs to.
    pub city: usize,
    pub json: Box<str>,
}

impl MapState {
    /// Indexes `map` and writes the fixed JSON parts of its point answers.
    ///
    /// ```
    /// let dir = anyd_io::default_data_dir();
    /// let map = anyd_regions::RegionMap::load(&dir.join("regions.json")).unwrap();
    /// let state = anyd::MapState::new(anyd_regions::RegionIndex::new(&map));
    /// let hit = state.index.lookup(25.7617, -80.1918).unwrap();
    /// let part = state.region_json(hit.city, hit.region).unwrap();
    /// assert!(part.starts_with(",\"city\":\"MIA\",\"city_name\":\"Miami\""), "{part}");
    /// ```
    pub fn new(index: RegionIndex) -> Self {
        let map = index.map();
        let mut region_json: Vec<Option<RegionJson>> =
            (0..map.vocabulary.len()).map(|_| None).collect();
        let quoted = |s: &str| serde_json::to_string(s).unwrap_or_else(|_| "\"\"".into());
        for (c, city) in map.cities.iter().enumerate() {
            for region in &city.regions {
                let Some(i) = map.region_index(&region.id) else {
                    continue;
                };
                let json = format!(
                    ",\"city\":{},\"city_name\":{},\"region\":{},\"region_index\":{i},\"distance_m\":",
                    quoted(&city.code),
                    quoted(&city.name),
                    quoted(&map.vocabulary[i]),
                );
                if let Some(slot) = region_json.get_mut(i) {
                    *slot = Some(RegionJson {
                        city: c,
                        json: json.into(),
                    });
                }
            }
        }
        let map_version_json = format!(",\"map_version\":{}}}", quoted(&map.content_hash)).into();
        Self {
            index,
            region_json,
            map_version_json,
            traces: Vec::new(),
        }
    }

    pub fn map(&self) -> &RegionMap {
        self.index.map()
    }

    /// The fixed JSON of region `region` (a vocabulary index) of city `city`, if it is one.
    pub fn region_json(&self, city: usize, region: usize) -> Option<&str> {
        match self.region_json.get(region) {
            Some(Some(part)) if part.city == city => Some(&part.json),
            _ => None,
        }
    }

    /// `,"map_version":"…"}`.
    pub fn map_version_json(&self) -> &str {
        &self.map_version_json
    }
}

/// One consistent generation of map and models. Requests take an `Arc` of it at their start, so a
/// request is answered by one generation even when a reload happens meanwhile.
#[derive(Debug)]
pub struct Loaded {
    /// The map, or why it is not loaded.
    pub map: Result<Arc<MapState>, String>,
    /// The ensemble, or why it is not loaded.
    pub models: Result<Arc<Models>, String>,
    /// Counts reloads; 1 for the first load.
    pub generation: u64,
    pub loaded_at: SystemTime,
}

/// The answer of a reload.
#[derive(Debug, Clone, Serialize)]
pub struct ReloadReport {
    pub generation: u64,
    pub map_version: Option<String>,
    pub models: Option<Vec<String>>,
    pub models_error: Option<String>,
}

/// State shared by every handler.
#[derive(Debug)]
pub struct AppState {
    pub config: ServeConfig,
    pub metrics: Arc<Metrics>,
    loaded: ArcSwap<Loaded>,
    /// The pixels all requests together may be decoding at once (`max_decoding_pixels`).
    pub pixel_budget: PixelBudget,
    /// What a request must be admitted by: concurrent requests, buffered body bytes.
    pub admission: Admission,
    /// Serialises reloads, so two reloads never race to install their generation. Held by the
    /// loading task itself, so a reload whose request has gone still excludes the next one.
    reloading: Arc<tokio::sync::Mutex<()>>,
}

/// Loads the map of `config`, naming the file in the error, with the page's trace points.
pub fn load_map(config: &ServeConfig) -> Result<Arc<MapState>, String> {
    let map = RegionMap::load(&config.map).map_err(|e| e.to_string())?;
    if let Some(warning) = map.city_level_warning() {
        tracing::warn!("{}: {warning}", config.map.display());
    }
    let mut state = MapState::new(RegionIndex::new(&map));
    if let Some(root) = &config.traces {
        state.traces = map
            .cities
            .iter()
            .map(|c| page_traces(root, &c.code))
            .collect();
    }
    Ok(Arc::new(state))
}

/// City `code`'s trace points under `root` for the map page, at most [`MAX_PAGE_TRACE_POINTS`]
/// (an even stride). Traces that cannot be read leave the page without them, said in the log:
/// they are a picture's background, not what the service serves.
fn page_traces(root: &std::path::Path, code: &str) -> Vec<LatLon> {
    match anyd_regions::city_trace_points(root, code) {
        Ok(points) if points.len() > MAX_PAGE_TRACE_POINTS => (0..MAX_PAGE_TRACE_POINTS)
            .map(|i| points[i * points.len() / MAX_PAGE_TRACE_POINTS])
            .collect(),
        Ok(points) => points,
        Err(e) => {
            tracing::warn!(city = code, error = %e, "map page: traces not read");
            Vec::new()
        }
    }
}

impl AppState {
    /// Loads map and models. A missing map or missing models do not stop the service: the
    /// routes that need them answer 503 naming the cause, and `/readyz` reports it.
    pub fn load(config: ServeConfig, metrics: Arc<Metrics>) -> Self {
        let map = load_map(&config);
        let models = match &map {
            Ok(m) => Models::load(&config, m.map(), metrics.clone()).map(Arc::new),
            Err(_) => {
                Err("no region map is loaded, so the models cannot be checked against it".into())
            }
        };
        if let Err(e) = &map {
            tracing::warn!(error = %e, "region map not loaded");
        }
        if let Err(e) = &models {
            tracing::warn!(error = %e, "models not loaded: /v1/waypoints answers 503");
        }
        Self::with_loaded(config, metrics, map, models)
    }

    /// A state from already loaded parts (tests, `anyd demo`).
    pub fn with_loaded(
        config: ServeConfig,
        metrics: Arc<Metrics>,
        map: Result<Arc<MapState>, String>,
        models: Result<Arc<Models>, String>,
    ) -> Self {
        Self {
            pixel_budget: PixelBudget::new(config.max_decoding_pixels),
            admission: Admission::new(&config),
            config,
            metrics,
            loaded: ArcSwap::from_pointee(Loaded {
                map,
                models,
                generation: 1,
                loaded_at: SystemTime::now(),
            }),
            reloading: Arc::new(tokio::sync::Mutex::new(())),
        }
    }

    /// The current generation.
    pub fn loaded(&self) -> Arc<Loaded> {
        self.loaded.load_full()
    }

    /// The current generation, borrowed: cheaper than [`AppState::loaded`] (no reference count
    /// touched, which two cores serving the hot route would fight over), for a handler that uses
    /// it without awaiting.
    pub fn current(&self) -> arc_swap::Guard<Arc<Loaded>> {
        self.loaded.load()
    }

    /// Loads the configured map and models again and swaps them in, all or nothing. A map that
    /// does not load, or models that do not load or do not match the new map, are refused and
    /// the old generation keeps serving. (Models that were missing before may stay missing.)
    pub async fn reload(self: &Arc<Self>) -> Result<ReloadReport, String> {
        let one_at_a_time = self.reloading.clone().lock_owned().await;
        let state = self.clone();
        // Loading reads files and builds ONNX sessions: keep it off the async workers. The task
        // holds the lock and counts the outcome: when the request that asked for the reload
        // times out, loading goes on to its end, and the next reload waits for it.
        tokio::task::spawn_blocking(move || {
            let result = state.load_next();
            drop(one_at_a_time);
            match &result {
                Ok(report) => {
                    state.metrics.reloads_ok.fetch_add(1, Relaxed);
                    tracing::info!(generation = report.generation, map_version = ?report.map_version, "reloaded");
                }
                Err(e) => {
                    state.metrics.reloads_failed.fetch_add(1, Relaxed);
                    tracing::warn!(error = %e, "reload refused; the old map and models keep serving");
                }
            }
            result
        })
        .await
        .map_err(|e| format!("the reload task failed: {e}"))?
    }

    fn load_next(&self) -> Result<ReloadReport, String> {
        let old = self.loaded();
        let map = load_map(&self.config).map_err(|e| format!("new region map refused: {e}"))?;
        let models = match Models::load(&self.config, map.map(), self.metrics.clone()) {
            Ok(m) => Ok(Arc::new(m)),
            Err(e) if old.models.is_ok() => return Err(format!("new models refused: {e}")),
            Err(e) => Err(e),
        };
        let next = Loaded {
            map: Ok(map),
            models,
            generation: old.generation + 1,
            loaded_at: SystemTime::now(),
        };
        let report = ReloadReport {
            generation: next.generation,
            map_version: next.map.as_ref().ok().map(|m| m.map().content_hash.clone()),
            models: next.models.as_ref().ok().map(|m| m.member_hashes()),
            models_error: next.models.as_ref().err().cloned(),
        };
        self.loaded.store(Arc::new(next));
        Ok(report)
    }
}
