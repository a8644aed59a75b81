//! The region map (`regions.json`, schema `anyd.regions/1`): the contract every other crate reads.
//!
//! The order of [`RegionMap::vocabulary`] is the region index `g` a model is conditioned on, so it
//! only ever grows: rebuilding with `--previous` keeps existing ids at their index.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The schema tag written to and required from every region map.
pub const MAP_SCHEMA: &str = "anyd.regions/1";

/// A WGS84 position in degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LatLon {
    pub lat: f64,
    pub lon: f64,
}

/// A lat/lon rectangle in degrees (`west <= east`; cities never straddle the antimeridian).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Extent {
    pub west: f64,
    pub south: f64,
    pub east: f64,
    pub north: f64,
}

/// What the clustering saw for each point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Features {
    /// Projected position (x, y metres) only.
    #[default]
    Position,
    /// Position plus speed and heading derived from timestamped tracks, scaled.
    Traffic,
}

/// One region (a K-means cluster, possibly a refinement of a parent region).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Region {
    /// Stable id, e.g. `MIA-0`, or `MIA-1.0` for a refinement of `MIA-1`.
    pub id: String,
    /// Id of the region this one refines, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parent: Option<String>,
    /// Centroid position.
    pub centroid: LatLon,
    /// Number of trace points assigned to this region by the build.
    pub points: u64,
    /// Further centroids of a region that is not one convex cell (the `speed-classes`,
    /// `area-classes` and `speed-likelihood` builders' regions: every area of a city where people
    /// drive alike). The region is the union of the Voronoi cells of `centroid` and of each site
    /// among the city's top-level centroids and sites. Only a top-level region without
    /// refinements has them; maps of one centroid per region leave the field out, so their files
    /// and content hashes are those of earlier versions.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sites: Vec<LatLon>,
}

/// Point counts of a city's build.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct PointCounts {
    /// Points read from the inputs for this city.
    pub read: u64,
    /// Points clustered.
    pub used: u64,
    /// Valid points outside the city's extent.
    pub outside: u64,
    /// NaN, infinite or out-of-range coordinates.
    pub invalid: u64,
}

/// One city of the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct City {
    /// Short code, e.g. `MIA`.
    pub code: String,
    pub name: String,
    pub extent: Extent,
    /// Origin of the local metric projection (the city centre).
    pub origin: LatLon,
    /// Number of top-level clusters.
    pub k: usize,
    pub features: Features,
    pub points: PointCounts,
    /// Sum of squared distances (m²) of points to their centroid, in the projected plane.
    pub inertia: f64,
    /// Regions of the city: top-level ones first, refinements after their parent.
    pub regions: Vec<Region>,
    /// Ids this city had in a previous map but no longer has a cluster for (K shrank).
    ///
    /// They keep their place in [`RegionMap::vocabulary`] because trained models index by it,
    /// but they have no [`Region`] entry, so lookups can never return them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub retired: Vec<String>,
}

/// One input file of the build.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputFile {
    /// File name as given (relative paths stay relative, so maps are byte-identical across checkouts).
    pub file: String,
    pub points: u64,
    /// `sha256:` of the file's bytes.
    pub sha256: String,
}

/// Build settings recorded in the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BuildConfig {
    pub seed: u64,
    pub n_runs: usize,
    pub features: Features,
    /// CSV columns named with `--columns` (field → column); absent when none were, so maps built
    /// without it are byte-identical to those of earlier versions.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub columns: BTreeMap<String, String>,
}

/// A versioned region map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegionMap {
    /// Always [`MAP_SCHEMA`].
    pub schema: String,
    /// The tool that wrote it, e.g. `anyd 0.1.0`.
    pub generator: String,
    pub config: BuildConfig,
    pub inputs: Vec<InputFile>,
    pub cities: Vec<City>,
    /// All region ids in index order: the index is the model's one-hot region `g`.
    ///
    /// Besides the regions (and retired ids) of each city, the vocabulary holds each city's
    /// *city-level* id, the city's code itself (`MIA`): the parent of its neighbourhoods, which
    /// models are trained on for part of their frames (region dropout) and which is used for a
    /// frame whose city is known but whose position is not (no GPS, or GPS outside the map).
    /// Maps written before anyd 0.2 have no city-level ids; they stay valid, and lookups then
    /// fall back to the region nearest the city's origin ([`RegionIndex::city_region`]).
    ///
    /// [`RegionIndex::city_region`]: crate::lookup::RegionIndex::city_region
    pub vocabulary: Vec<String>,
    /// `sha256:` over the canonical JSON of everything above; also the map's version.
    pub content_hash: String,
}

/// Decimal places kept for degrees: 1e-7° is about 1 cm, far below GPS error, and rounding makes
/// the written file independent of the last bits of floating-point arithmetic.
const DEGREE_DECIMALS: i32 = 7;
/// Decimal places kept for inertia (m²).
const INERTIA_DECIMALS: i32 = 3;

/// Why a region map could not be read, checked or written.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error("reading region map {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("writing region map {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The text was read but is not a valid `anyd.regions/1` map; `origin` is the file (or `<json>`).
    #[error("region map {origin}: {problem}")]
    Invalid { origin: String, problem: MapProblem },
}

/// What is wrong with an invalid region map.
#[derive(Debug, thiserror::Error)]
pub enum MapProblem {
    #[error("not valid JSON for schema {MAP_SCHEMA}: {0}")]
    Json(#[from] serde_json::Error),
    #[error("unknown schema {found:?} (this build reads {MAP_SCHEMA:?})")]
    Schema { found: String },
    #[error("inconsistent vocabulary: {0}")]
    Vocabulary(String),
    #[error("content hash mismatch: the file records {recorded} but its content hashes to {computed} (edited by hand?)")]
    ContentHash { recorded: String, computed: String },
}

fn round_to(value: f64, decimals: i32) -> f64 {
    let scale = 10f64.powi(decimals);
    let rounded = (value * scale).round() / scale;
    // `-0.0` and `0.0` print differently; keep the file byte-stable.
    if rounded == 0.0 {
        0.0
    } else {
        rounded
    }
}

impl LatLon {
    /// Both coordinates are finite numbers (a map file may hold others; lookups skip them).
    ///
    /// ```
    /// use anyd_regions::LatLon;
    /// assert!(LatLon { lat: 25.8, lon: -80.2 }.is_finite());
    /// assert!(!LatLon { lat: f64::NAN, lon: -80.2 }.is_finite());
    /// ```
    pub fn is_finite(self) -> bool {
        self.lat.is_finite() && self.lon.is_finite()
    }

    fn rounded(self) -> Self {
        Self {
            lat: round_to(self.lat, DEGREE_DECIMALS),
            lon: round_to(self.lon, DEGREE_DECIMALS),
        }
    }
}

impl Extent {
    /// True when `lat`/`lon` lies inside the rectangle (edges included).
    ///
    /// ```
    /// use anyd_regions::Extent;
    /// let e = Extent { west: -80.5, south: 25.5, east: -80.0, north: 26.0 };
    /// assert!(e.contains(25.77, -80.19));
    /// assert!(!e.contains(40.0, -80.19));
    /// ```
    pub fn contains(&self, lat: f64, lon: f64) -> bool {
        lat >= self.south && lat <= self.north && lon >= self.west && lon <= self.east
    }

    fn rounded(self) -> Self {
        Self {
            west: round_to(self.west, DEGREE_DECIMALS),
            south: round_to(self.south, DEGREE_DECIMALS),
            east: round_to(self.east, DEGREE_DECIMALS),
            north: round_to(self.north, DEGREE_DECIMALS),
        }
    }
}

impl RegionMap {
    /// Reads and checks a region map file: schema tag, vocabulary consistency and content hash.
    /// Every error names the file.
    ///
    /// ```
    /// # use anyd_regions::RegionMap;
    /// # let dir = tempfile::tempdir().unwrap();
    /// # let path = dir.path().join("regions.json");
    /// # RegionMap::example().save(&path).unwrap();
    /// let map = RegionMap::load(&path).unwrap();
    /// assert_eq!(map.vocabulary, ["MIA-0", "MIA-1"]);
    /// assert_eq!(map.region_index("MIA-1"), Some(1));
    /// ```
    pub fn load(path: &Path) -> Result<RegionMap, MapError> {
        let text = std::fs::read_to_string(path).map_err(|source| MapError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text).map_err(|problem| MapError::Invalid {
            origin: path.display().to_string(),
            problem,
        })
    }

    /// Parses and checks a region map from JSON text (as [`RegionMap::load`], without a file).
    ///
    /// ```
    /// # use anyd_regions::RegionMap;
    /// let json = RegionMap::example().to_json();
    /// assert_eq!(RegionMap::from_json(&json).unwrap().cities[0].code, "MIA");
    /// let err = RegionMap::from_json(&json.replace("anyd.regions/1", "anyd.regions/9")).unwrap_err();
    /// assert!(err.to_string().contains("unknown schema \"anyd.regions/9\""));
    /// ```
    pub fn from_json(text: &str) -> Result<RegionMap, MapError> {
        Self::parse(text).map_err(|problem| MapError::Invalid {
            origin: "<json>".to_string(),
            problem,
        })
    }

    /// Parses a region map like [`RegionMap::from_json`] (schema tag, shape, vocabulary) but
    /// ignores its `content_hash`: for a writer that makes a map by hand (a test fixture, a
    /// derived map) and then [`seal`](Self::seal)s it, or writes it with
    /// [`to_json`](Self::to_json). Readers of map files use [`RegionMap::load`].
    ///
    /// ```
    /// # use anyd_regions::RegionMap;
    /// let edited = RegionMap::example().to_json().replace("\"Miami\"", "\"Miami-Dade\"");
    /// assert!(RegionMap::from_json(&edited).is_err()); // the recorded hash no longer matches
    /// let resealed = RegionMap::from_json_unsealed(&edited).unwrap().to_json();
    /// assert_eq!(RegionMap::from_json(&resealed).unwrap().cities[0].name, "Miami-Dade");
    /// ```
    pub fn from_json_unsealed(text: &str) -> Result<RegionMap, MapError> {
        Self::parse_unsealed(text).map_err(|problem| MapError::Invalid {
            origin: "<json>".to_string(),
            problem,
        })
    }

    fn parse_unsealed(text: &str) -> Result<RegionMap, MapProblem> {
        // Check the schema tag before the shape, so a future version gets a version error rather
        // than a confusing "missing field".
        let value: serde_json::Value = serde_json::from_str(text)?;
        let found = value.get("schema").and_then(|s| s.as_str()).unwrap_or("");
        if found != MAP_SCHEMA {
            return Err(MapProblem::Schema {
                found: found.to_string(),
            });
        }
        let map: RegionMap = serde_json::from_value(value)?;
        map.check_vocabulary().map_err(MapProblem::Vocabulary)?;
        Ok(map)
    }

    fn parse(text: &str) -> Result<RegionMap, MapProblem> {
        let map = Self::parse_unsealed(text)?;
        let computed = map.compute_content_hash();
        if computed != map.content_hash {
            return Err(MapProblem::ContentHash {
                recorded: map.content_hash.clone(),
                computed,
            });
        }
        Ok(map)
    }

    /// Checks that every region id is in the vocabulary exactly once, that every vocabulary id
    /// is a region, a retired id or the city-level id (the code) of some city, and that ids
    /// carry their city's code.
    pub fn check_vocabulary(&self) -> Result<(), String> {
        let mut index = HashMap::new();
        for (i, id) in self.vocabulary.iter().enumerate() {
            if index.insert(id.as_str(), i).is_some() {
                return Err(format!("id {id:?} appears twice in the vocabulary"));
            }
        }
        let mut seen = HashSet::new();
        let mut cities = HashSet::new();
        for city in &self.cities {
            if !cities.insert(city.code.as_str()) {
                return Err(format!("city {:?} appears twice", city.code));
            }
            // The city-level id is optional (maps from before anyd 0.2 lack it).
            seen.insert(city.code.as_str());
            let ids = city.regions.iter().map(|r| r.id.as_str());
            for id in ids.chain(city.retired.iter().map(String::as_str)) {
                if !id.starts_with(&format!("{}-", city.code)) {
                    return Err(format!(
                        "id {id:?} of city {} does not start with \"{}-\"",
                        city.code, city.code
                    ));
                }
                if !index.contains_key(id) {
                    return Err(format!(
                        "id {id:?} of city {} is not in the vocabulary",
                        city.code
                    ));
                }
                if !seen.insert(id) {
                    return Err(format!("id {id:?} is listed twice in the cities"));
                }
            }
            for region in &city.regions {
                if !region.sites.is_empty() {
                    if region.parent.is_some() {
                        return Err(format!(
                            "region {:?} refines {:?} and has sites: only top-level regions have them",
                            region.id,
                            region.parent.as_deref().unwrap_or_default()
                        ));
                    }
                    if let Some(child) = city
                        .regions
                        .iter()
                        .find(|r| r.parent.as_ref() == Some(&region.id))
                    {
                        return Err(format!(
                            "region {:?} has sites and a refinement {:?}: a region of several \
                             centroids cannot be refined",
                            region.id, child.id
                        ));
                    }
                }
                if let Some(parent) = &region.parent {
                    if !city.regions.iter().any(|r| &r.id == parent) {
                        return Err(format!(
                            "region {:?} refines {parent:?}, which is not a region of {}",
                            region.id, city.code
                        ));
                    }
                }
            }
        }
        if let Some(orphan) = self
            .vocabulary
            .iter()
            .find(|id| !seen.contains(id.as_str()))
        {
            return Err(format!(
                "vocabulary id {orphan:?} belongs to no city (neither a region, nor retired, nor a city code)"
            ));
        }
        Ok(())
    }

    /// The vocabulary index (the model's `g`) of a region id.
    pub fn region_index(&self, id: &str) -> Option<usize> {
        self.vocabulary.iter().position(|v| v == id)
    }

    /// The cities whose city-level id (the code) is missing from the vocabulary, in map order:
    /// empty for a map built by anyd 0.2 or later.
    ///
    /// ```
    /// # use anyd_regions::RegionMap;
    /// let map = RegionMap::from_json(include_str!("../../data/regions.json")).unwrap();
    /// assert!(map.cities_without_city_level_id().is_empty());
    /// ```
    pub fn cities_without_city_level_id(&self) -> Vec<&str> {
        self.cities
            .iter()
            .map(|c| c.code.as_str())
            .filter(|code| !self.vocabulary.iter().any(|v| v == code))
            .collect()
    }

    /// The warning `anyd pseudolabel` and `anyd serve` log for a map without city-level ids
    /// (`None` when every city has one).
    pub fn city_level_warning(&self) -> Option<String> {
        let missing = self.cities_without_city_level_id();
        (!missing.is_empty()).then(|| {
            format!(
                "region map {} has no city-level ids for {} (built before anyd 0.2): a frame \
                 without GPS, or with GPS outside the map, gets the region nearest its city's \
                 origin (source city_origin); rebuild the map with `anyd regions build` and retrain",
                self.content_hash,
                missing.join(", ")
            )
        })
    }

    /// The city with this code.
    pub fn city(&self, code: &str) -> Option<&City> {
        self.cities.iter().find(|c| c.code == code)
    }

    /// `sha256:` over the canonical JSON (compact, fields in declaration order) of the map with
    /// `content_hash` empty. Computed on the map as it is; [`RegionMap::seal`] rounds first.
    pub fn compute_content_hash(&self) -> String {
        let mut unhashed = self.clone();
        unhashed.content_hash = String::new();
        let canonical = serde_json::to_vec(&unhashed).expect("region maps always serialize");
        format!("sha256:{}", hex::encode(Sha256::digest(&canonical)))
    }

    /// Rounds floats to the fixed precision of the file format and sets `content_hash`.
    /// Idempotent; [`RegionMap::save`] and [`RegionMap::to_json`] write a sealed copy.
    pub fn seal(&mut self) {
        for city in &mut self.cities {
            city.extent = city.extent.rounded();
            city.origin = city.origin.rounded();
            city.inertia = round_to(city.inertia, INERTIA_DECIMALS);
            for region in &mut city.regions {
                region.centroid = region.centroid.rounded();
                for site in &mut region.sites {
                    *site = site.rounded();
                }
            }
        }
        self.content_hash = self.compute_content_hash();
    }

    /// The sealed map as pretty JSON with a trailing newline: the exact bytes of `regions.json`.
    pub fn to_json(&self) -> String {
        let mut sealed = self.clone();
        sealed.seal();
        let mut text = serde_json::to_string_pretty(&sealed).expect("region maps always serialize");
        text.push('\n');
        text
    }

    /// Writes the sealed map atomically ([`anyd_io::write_atomic`]), so a reader never
    /// sees half a map. Returns the content hash written.
    ///
    /// ```
    /// # use anyd_regions::RegionMap;
    /// let dir = tempfile::tempdir().unwrap();
    /// let path = dir.path().join("regions.json");
    /// let hash = RegionMap::example().save(&path).unwrap();
    /// assert_eq!(RegionMap::load(&path).unwrap().content_hash, hash);
    /// assert!(std::fs::read_to_string(&path).unwrap().ends_with("}\n"));
    /// ```
    pub fn save(&self, path: &Path) -> Result<String, MapError> {
        let text = self.to_json();
        anyd_io::write_atomic(path, text.as_bytes()).map_err(|source| MapError::Write {
            path: path.to_path_buf(),
            source,
        })?;
        let sealed: RegionMap = serde_json::from_str(&text).expect("just written");
        Ok(sealed.content_hash)
    }

    /// A small two-region map of Miami, for examples and tests of code that reads maps.
    pub fn example() -> RegionMap {
        let region = |id: &str, lat, lon, points| Region {
            id: id.to_string(),
            parent: None,
            centroid: LatLon { lat, lon },
            points,
            sites: Vec::new(),
        };
        let mut map = RegionMap {
            schema: MAP_SCHEMA.to_string(),
            generator: format!("anyd {}", env!("CARGO_PKG_VERSION")),
            config: BuildConfig {
                seed: 0,
                n_runs: 4,
                features: Features::Position,
                columns: BTreeMap::new(),
            },
            inputs: vec![InputFile {
                file: "MIA/example.csv".to_string(),
                points: 4,
                sha256: format!("sha256:{}", hex::encode(Sha256::digest(b"example"))),
            }],
            cities: vec![City {
                code: "MIA".to_string(),
                name: "Miami".to_string(),
                extent: Extent {
                    west: -80.5,
                    south: 25.5,
                    east: -80.0,
                    north: 26.0,
                },
                origin: LatLon {
                    lat: 25.7617,
                    lon: -80.1918,
                },
                k: 2,
                features: Features::Position,
                points: PointCounts {
                    read: 4,
                    used: 4,
                    outside: 0,
                    invalid: 0,
                },
                inertia: 2.0e6,
                regions: vec![
                    region("MIA-0", 25.85, -80.2, 2),
                    region("MIA-1", 25.7, -80.25, 2),
                ],
                retired: Vec::new(),
            }],
            vocabulary: vec!["MIA-0".to_string(), "MIA-1".to_string()],
            content_hash: String::new(),
        };
        map.seal();
        map
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn save_load_round_trip_is_byte_stable() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.json");
        let b = dir.path().join("b.json");
        let mut map = RegionMap::example();
        map.cities[0].regions[0].centroid.lat = 25.850_000_012_345;
        map.save(&a).unwrap();
        RegionMap::load(&a).unwrap().save(&b).unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        let loaded = RegionMap::load(&a).unwrap();
        assert_eq!(loaded.cities[0].regions[0].centroid.lat, 25.85);
        assert!(loaded.content_hash.starts_with("sha256:"));
        assert_eq!(loaded.content_hash.len(), "sha256:".len() + 64);
    }

    #[test]
    fn load_rejects_unknown_schema_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("old.json");
        let text = RegionMap::example()
            .to_json()
            .replace(MAP_SCHEMA, "anyd.regions/0");
        std::fs::write(&path, text).unwrap();
        let err = RegionMap::load(&path).unwrap_err().to_string();
        assert!(err.contains("old.json"), "{err}");
        assert!(err.contains("unknown schema \"anyd.regions/0\""), "{err}");
    }

    #[test]
    fn load_rejects_edited_content() {
        let text = RegionMap::example()
            .to_json()
            .replace("\"Miami\"", "\"Miama\"");
        let err = RegionMap::from_json(&text).unwrap_err();
        assert!(matches!(
            err,
            MapError::Invalid {
                problem: MapProblem::ContentHash { .. },
                ..
            }
        ));
    }

    #[test]
    fn load_rejects_inconsistent_vocabulary() {
        let mut map = RegionMap::example();
        map.vocabulary.push("MIA-0".into());
        map.seal();
        let err = RegionMap::from_json(&serde_json::to_string(&map).unwrap()).unwrap_err();
        assert!(err.to_string().contains("\"MIA-0\" appears twice"), "{err}");

        let mut map = RegionMap::example();
        map.vocabulary.pop();
        map.seal();
        let err = RegionMap::from_json(&serde_json::to_string(&map).unwrap()).unwrap_err();
        assert!(
            err.to_string()
                .contains("\"MIA-1\" of city MIA is not in the vocabulary"),
            "{err}"
        );

        let mut map = RegionMap::example();
        map.vocabulary.push("LON-0".into());
        map.seal();
        let err = RegionMap::from_json(&serde_json::to_string(&map).unwrap()).unwrap_err();
        assert!(
            err.to_string().contains("\"LON-0\" belongs to no city"),
            "{err}"
        );
    }

    #[test]
    fn retired_ids_stay_in_vocabulary() {
        let mut map = RegionMap::example();
        let gone = map.cities[0].regions.pop().unwrap();
        map.cities[0].retired.push(gone.id);
        map.seal();
        let back = RegionMap::from_json(&map.to_json()).unwrap();
        assert_eq!(back.region_index("MIA-1"), Some(1));
        assert_eq!(back.cities[0].retired, ["MIA-1"]);
    }

    #[test]
    fn malformed_json_is_an_error() {
        let err = RegionMap::from_json("{\"schema\": \"anyd.regions/1\"").unwrap_err();
        assert!(err.to_string().contains("not valid JSON"), "{err}");
    }
}
