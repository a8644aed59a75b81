//! The whole build: city table + traces → [`RegionMap`], with stable ids and refinements.
//!
//! Per city: `ingest` (counted drops) → `project` → `features` → `cluster` → regions. Cities are
//! built in parallel; each is deterministic, so the map is byte-identical for the same inputs.
//!
//! **Ids.** Without a previous map, a city's clusters are numbered `<CODE>-0 …` north to
//! south by centroid latitude (west to east on ties). With a previous map, new clusters are
//! matched to the old regions by minimum total centroid distance (Hungarian method); matched
//! clusters keep their id, extra clusters get the next unused number, and old regions left
//! without a cluster are *retired*: they stay in the vocabulary (trained models index by it)
//! and are listed in [`City::retired`], with no region. Cities of the previous map that are not
//! rebuilt are carried over unchanged.
//!
//! **Refinements.** `MIA-1` refined with K = 3 gives `MIA-1.0 … MIA-1.2` (parent `MIA-1`),
//! clustered from the points of `MIA-1` only. Refinements of the previous map are redone with
//! their previous K (so their ids survive a rebuild) unless given again.
//!
//! **Vocabulary.** Without a previous map: cities in table order, then each city's top-level ids
//! in number order; then all refinements; then the city-level ids (each city's code, the parent
//! of its neighbourhoods) in map order. With one: the old vocabulary in its order, then the new
//! ids in the same order, then the city-level ids the old vocabulary lacks.

use std::collections::{BTreeMap, HashSet};
use std::path::Path;

use rayon::prelude::*;

use crate::builder::{
    choose_k, speed_cell_regions, speed_class_regions, Builder, ChosenK, KScores,
};
use crate::city::{CityEntry, CityError, CityTable};
use crate::cluster::{ClusterError, Clusterer, GridKMeans, WeightedPoints};
use crate::features::{feature_points, projected_positions, speeds_and_headings};
use crate::hungarian::min_cost_assignment;
use crate::ingest::{city_dirs, read_city_with, CityTraces, IngestError};
use crate::map::{BuildConfig, City, Features, LatLon, Region, RegionMap, MAP_SCHEMA};
use crate::project::{haversine_m, LocalProjection};
use anyd_io::ColumnMap;

/// Build settings: the `anyd regions build` flags, minus file paths.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildOptions {
    /// Top-level clusters per city.
    pub k: usize,
    pub seed: u64,
    /// K-means runs (k-means++ seeds); the lowest inertia wins.
    pub n_runs: usize,
    pub features: Features,
    /// Cities to build (codes); `None` = every city with a trace directory.
    pub cities: Option<Vec<String>>,
    /// Regions to split again, with their K.
    pub refine: Vec<Refine>,
    /// CSV columns named explicitly (`--columns`); other fields by alias. Recorded in the map's
    /// config when not empty.
    pub columns: ColumnMap,
    /// Build from a city whose `fetch.json` says the fetch is unfinished (with a warning) instead
    /// of refusing it ([`check_fetch_complete`]).
    pub allow_incomplete: bool,
    /// How the top-level regions are made ([`Builder`]; `k` is the K of [`Builder::KMeans`]).
    /// Refinements are K-means on the features whatever the builder.
    pub builder: Builder,
}

impl Default for BuildOptions {
    fn default() -> Self {
        Self {
            k: 3,
            seed: 0,
            n_runs: 4,
            features: Features::Position,
            cities: None,
            refine: Vec::new(),
            columns: ColumnMap::default(),
            allow_incomplete: false,
            builder: Builder::KMeans,
        }
    }
}

/// Split region `id` into `k` children `id.0 …`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refine {
    pub id: String,
    pub k: usize,
}

/// How one id changed against the previous map.
#[derive(Debug, Clone, PartialEq)]
pub enum IdChange {
    /// Kept its id; the centroid moved this far (metres).
    Moved { id: String, metres: f64 },
    /// A cluster with no old counterpart; appended to the vocabulary.
    New { id: String },
    /// An old region with no new cluster; kept in the vocabulary, no region.
    Retired { id: String },
}

/// The map and what happened while building it.
#[derive(Debug, Clone)]
pub struct BuildOutput {
    /// The map, sealed (content hash set).
    pub map: RegionMap,
    /// Changes against the previous map (empty without one), in vocabulary order.
    pub changes: Vec<IdChange>,
    /// Codes of the cities clustered by this build (others were carried over).
    pub built: Vec<String>,
    /// `--builder kmeans-sweep`: per city built, the K chosen and every candidate K's silhouette.
    pub chosen_k: Vec<ChosenK>,
}

/// Why a build failed.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error(transparent)]
    City(#[from] CityError),
    #[error(transparent)]
    Ingest(#[from] IngestError),
    #[error("K must be at least 1, got 0")]
    ZeroK,
    #[error("city {city}: {points} usable points are fewer than K = {k} (read {read}, outside the extent {outside}, invalid {invalid})")]
    TooFewPoints {
        city: String,
        points: usize,
        k: usize,
        read: u64,
        outside: u64,
        invalid: u64,
    },
    #[error("city {city}: {source}")]
    Cluster { city: String, source: ClusterError },
    #[error("traces directory {dir}: no city subdirectories with traces")]
    NoCities { dir: String },
    /// A bug: the map built does not pass its own checks.
    #[error("internal error, the built map is inconsistent: {0}")]
    Inconsistent(String),
    #[error("cannot refine {id}: {problem}")]
    Refine { id: String, problem: String },
    #[error("{}: the fetch of {city} is unfinished ({done} of {tiles} tiles complete); run the same `anyd regions fetch` again to finish it, or pass --allow-incomplete to build from the traces there", path.display())]
    IncompleteFetch {
        path: std::path::PathBuf,
        city: String,
        done: usize,
        tiles: usize,
    },
    #[error(transparent)]
    FetchManifest(#[from] crate::fetch::FetchError),
}

/// Refuses (or, with `allow_incomplete`, warns about) a city whose traces come from a fetch that
/// did not finish: its `fetch.json` says `"complete": false`, so whole tiles of the city may be
/// missing and the regions would be fitted to part of it. A directory without `fetch.json` (traces
/// from elsewhere) passes.
pub fn check_fetch_complete(
    traces_dir: &Path,
    code: &str,
    allow_incomplete: bool,
) -> Result<(), BuildError> {
    let path = traces_dir
        .join(code)
        .join(crate::fetch::FETCH_MANIFEST_FILE);
    if !path.is_file() {
        return Ok(());
    }
    let manifest = crate::fetch::FetchManifest::read(&path)?;
    if manifest.complete {
        return Ok(());
    }
    let err = BuildError::IncompleteFetch {
        path,
        city: code.to_string(),
        done: manifest.tiles.iter().filter(|t| t.complete).count(),
        tiles: manifest.tiles.len(),
    };
    if !allow_incomplete {
        return Err(err);
    }
    tracing::warn!("{err} (building anyway: --allow-incomplete)");
    Ok(())
}

/// One city's clustering, before ids are assigned: clusters in canonical (north→south) order.
struct CityClusters {
    city: City,
    /// Point indices of each cluster.
    members: Vec<Vec<u32>>,
    centroids: Vec<LatLon>,
    /// Each cluster's further centroids (`Region::sites`; empty but for the builders that join areas by class).
    sites: Vec<Vec<LatLon>>,
    positions: WeightedPoints,
    features: WeightedPoints,
    inputs: Vec<crate::map::InputFile>,
    /// Members of each refined region, by id.
    refined: Vec<(String, Vec<u32>)>,
    /// `kmeans-sweep`: the K chosen and every candidate's silhouette.
    sweep: Option<(usize, KScores)>,
}

/// Members per cluster, centroids, position inertia (m²).
type Subclusters = (Vec<Vec<u32>>, Vec<LatLon>, f64);

/// Clusters `members` (indices into the points) into `k` clusters; returns clusters in
/// canonical order with their members and mean-position centroids.
#[allow(clippy::too_many_arguments)]
fn cluster_subset(
    code: &str,
    positions: &WeightedPoints,
    features: &WeightedPoints,
    members: Option<&[u32]>,
    k: usize,
    opts: &BuildOptions,
    projection: &LocalProjection,
    seed: u64,
) -> Result<Subclusters, BuildError> {
    let subset = match members {
        None => features.clone(),
        Some(m) => {
            let mut coords = Vec::with_capacity(m.len() * features.dim());
            for &i in m {
                coords.extend_from_slice(features.point(i as usize));
            }
            WeightedPoints::new(features.dim(), coords).map_err(|source| BuildError::Cluster {
                city: code.to_string(),
                source,
            })?
        }
    };
    // K-means cannot split identical points: K clusters over fewer distinct locations would give
    // empty regions sharing a centroid. Build the regions the data supports, and say so.
    let distinct = distinct_points(&subset, k);
    if distinct < k {
        tracing::warn!(
            "city {code}: {what} {} points at only {distinct} distinct location{}, fewer than K = \
             {k}: building {distinct} region{} instead of {k}",
            subset.len(),
            if distinct == 1 { "" } else { "s" },
            if distinct == 1 { "" } else { "s" },
            what = match members {
                None => "its traces hold",
                Some(_) => "the refined region holds",
            },
        );
    }
    let k = distinct.min(k);
    let clusterer = GridKMeans {
        n_runs: opts.n_runs,
        ..GridKMeans::default()
    };
    let fit = clusterer
        .fit(&subset, k, seed)
        .map_err(|source| BuildError::Cluster {
            city: code.to_string(),
            source,
        })?;
    let mut groups: Vec<Vec<u32>> = vec![Vec::new(); k];
    for (row, &label) in fit.labels.iter().enumerate() {
        let index = members.map_or(row as u32, |m| m[row]);
        groups[label as usize].push(index);
    }
    // Centroids as mean positions (also for traffic features, whose centroids are not places).
    let out: Vec<(Vec<u32>, (f64, f64))> = groups
        .into_iter()
        .map(|g| {
            let (mut sx, mut sy) = (0.0, 0.0);
            for &i in &g {
                let p = positions.point(i as usize);
                sx += p[0];
                sy += p[1];
            }
            let n = g.len().max(1) as f64;
            (g, (sx / n, sy / n))
        })
        .collect();
    Ok(canonical(out, positions, projection))
}

/// Clusters (members, centroid x/y in metres) in canonical order, with lat/lon centroids and the
/// position inertia about them.
fn canonical(
    mut out: Vec<(Vec<u32>, (f64, f64))>,
    positions: &WeightedPoints,
    projection: &LocalProjection,
) -> Subclusters {
    // Canonical order: north to south, then west to east (then size, for exact ties).
    out.sort_by(|a, b| {
        b.1 .1
            .total_cmp(&a.1 .1)
            .then(a.1 .0.total_cmp(&b.1 .0))
            .then(b.0.len().cmp(&a.0.len()))
    });
    let mut inertia = 0.0;
    for (g, (cx, cy)) in &out {
        for &i in g {
            let p = positions.point(i as usize);
            inertia += (p[0] - cx).powi(2) + (p[1] - cy).powi(2);
        }
    }
    let centroids = out
        .iter()
        .map(|(_, (x, y))| projection.to_latlon(*x, *y))
        .collect();
    (
        out.into_iter().map(|(g, _)| g).collect(),
        centroids,
        inertia,
    )
}

/// Regions of several centroids (the first holding the most points) in canonical order, by
/// their first centroid; returns them as [`canonical`] does, with each region's further centroids.
/// The inertia is to each point's nearest centroid of its region.
fn canonical_with_sites(
    mut out: crate::builder::ClassRegions,
    positions: &WeightedPoints,
    projection: &LocalProjection,
) -> (Subclusters, Vec<Vec<LatLon>>) {
    out.sort_by(|a, b| {
        let (pa, pb) = (a.1[0], b.1[0]);
        pb.1.total_cmp(&pa.1)
            .then(pa.0.total_cmp(&pb.0))
            .then(b.0.len().cmp(&a.0.len()))
    });
    let mut inertia = 0.0;
    for (g, sites) in &out {
        for &i in g {
            let p = positions.point(i as usize);
            inertia += sites
                .iter()
                .map(|(cx, cy)| (p[0] - cx).powi(2) + (p[1] - cy).powi(2))
                .fold(f64::INFINITY, f64::min);
        }
    }
    let to_latlon = |&(x, y): &(f64, f64)| projection.to_latlon(x, y);
    let centroids = out.iter().map(|(_, s)| to_latlon(&s[0])).collect();
    let sites = out
        .iter()
        .map(|(_, s)| s[1..].iter().map(to_latlon).collect())
        .collect();
    let members = out.into_iter().map(|(g, _)| g).collect();
    ((members, centroids, inertia), sites)
}

/// The number of distinct points (by their exact coordinates), counted up to `at_most`: enough to
/// tell whether K clusters can be told apart, without hashing every point of a large city.
fn distinct_points(points: &WeightedPoints, at_most: usize) -> usize {
    let mut seen = std::collections::HashSet::with_capacity(at_most.min(points.len()));
    for i in 0..points.len() {
        let key: Vec<u64> = points.point(i).iter().map(|v| v.to_bits()).collect();
        seen.insert(key);
        if seen.len() >= at_most {
            break;
        }
    }
    seen.len()
}

/// A city's table entry and traces, as `build`, `sweep` and `compare_maps` read them: the city
/// must be in the table, its fetch complete ([`check_fetch_complete`]) and its traces readable.
pub(crate) fn read_city_traces<'t>(
    table: &'t CityTable,
    traces_dir: &Path,
    code: &str,
    columns: &ColumnMap,
    allow_incomplete: bool,
) -> Result<(&'t CityEntry, CityTraces), BuildError> {
    let entry = table.require(code, "given")?;
    check_fetch_complete(traces_dir, code, allow_incomplete)?;
    Ok((entry, read_city_with(traces_dir, entry, columns)?))
}

/// Refuses a city with fewer trace points than `k`, saying what reading it kept and dropped.
pub(crate) fn require_points(code: &str, traces: &CityTraces, k: usize) -> Result<(), BuildError> {
    if traces.len() >= k {
        return Ok(());
    }
    let c = traces.counts;
    Err(BuildError::TooFewPoints {
        city: code.to_string(),
        points: traces.len(),
        k,
        read: c.read,
        outside: c.outside,
        invalid: c.invalid,
    })
}

fn build_city(
    table: &CityTable,
    traces_dir: &Path,
    code: &str,
    opts: &BuildOptions,
) -> Result<CityClusters, BuildError> {
    let (entry, traces) = read_city_traces(
        table,
        traces_dir,
        code,
        &opts.columns,
        opts.allow_incomplete,
    )?;
    // The fewest points the builder can make regions from.
    let need = match &opts.builder {
        Builder::KMeans => opts.k,
        Builder::KMeansSweep { ks, .. } => ks.iter().copied().min().unwrap_or(1),
        Builder::SpeedCells(_)
        | Builder::SpeedClasses(_)
        | Builder::AreaClasses(_)
        | Builder::SpeedLikelihood(_) => 1,
    };
    require_points(code, &traces, need)?;
    let projection = LocalProjection::new(entry.center);
    let cluster_err = |source| BuildError::Cluster {
        city: code.to_string(),
        source,
    };
    let xy = projected_positions(&traces, &projection).map_err(cluster_err)?;
    let features = feature_points(&traces, &xy, opts.features).map_err(cluster_err)?;
    let clusterer = GridKMeans {
        n_runs: opts.n_runs,
        ..GridKMeans::default()
    };
    let mut sweep = None;
    let mut sites = None;
    let (members, centroids, inertia) = match &opts.builder {
        Builder::KMeans => cluster_subset(
            code,
            &xy,
            &features,
            None,
            opts.k,
            opts,
            &projection,
            opts.seed,
        )?,
        Builder::KMeansSweep {
            ks,
            silhouette_sample,
        } => {
            let (k, scores) = choose_k(&features, ks, &clusterer, opts.seed, *silhouette_sample)
                .map_err(cluster_err)?;
            sweep = Some((k, scores));
            cluster_subset(code, &xy, &features, None, k, opts, &projection, opts.seed)?
        }
        Builder::SpeedCells(sc) => {
            let (speeds, _) = speeds_and_headings(&traces, &xy);
            let regions =
                speed_cell_regions(&xy, &speeds, sc, &clusterer, opts.seed).map_err(cluster_err)?;
            canonical(regions, &xy, &projection)
        }
        Builder::SpeedClasses(sc) | Builder::AreaClasses(sc) | Builder::SpeedLikelihood(sc) => {
            let (speeds, _) = speeds_and_headings(&traces, &xy);
            let by = opts.builder.class_by().unwrap_or_default();
            let regions = speed_class_regions(&xy, &speeds, sc, &clusterer, opts.seed, by)
                .map_err(cluster_err)?;
            let (clusters, further) = canonical_with_sites(regions, &xy, &projection);
            sites = Some(further);
            clusters
        }
    };
    let sites = sites.unwrap_or_else(|| vec![Vec::new(); centroids.len()]);
    let city = City {
        code: code.to_string(),
        name: entry.name.clone(),
        extent: entry.extent,
        origin: entry.center,
        // Fewer than asked when the traces hold fewer distinct locations (`cluster_subset`).
        k: members.len(),
        // speed-cells regions come from the tracks' speeds: the map says traffic patterns.
        features: match opts.builder {
            Builder::SpeedCells(_)
            | Builder::SpeedClasses(_)
            | Builder::AreaClasses(_)
            | Builder::SpeedLikelihood(_) => Features::Traffic,
            _ => opts.features,
        },
        points: traces.counts,
        inertia,
        regions: Vec::new(),
        retired: Vec::new(),
    };
    Ok(CityClusters {
        city,
        members,
        centroids,
        sites,
        positions: xy,
        features,
        inputs: traces.inputs,
        refined: Vec::new(),
        sweep,
    })
}

/// Gives ids to `centroids` (canonical order) of a group whose previous regions are `old`
/// (id, centroid). New ids are `<prefix><n>` with n after every number in `taken`.
/// Returns the ids (in cluster order) and the changes.
fn assign_ids(
    centroids: &[LatLon],
    old: &[(String, LatLon)],
    prefix: &str,
    taken: &[String],
) -> (Vec<String>, Vec<IdChange>) {
    let cost: Vec<Vec<f64>> = centroids
        .iter()
        .map(|c| old.iter().map(|(_, o)| haversine_m(*c, *o)).collect())
        .collect();
    let matched = if old.is_empty() {
        vec![None; centroids.len()]
    } else {
        min_cost_assignment(&cost)
    };
    let mut next = taken
        .iter()
        .filter_map(|id| id.strip_prefix(prefix)?.parse::<usize>().ok())
        .map(|n| n + 1)
        .max()
        .unwrap_or(0);
    let mut ids = Vec::with_capacity(centroids.len());
    let mut changes = Vec::new();
    for (i, m) in matched.iter().enumerate() {
        match m {
            Some(j) => {
                ids.push(old[*j].0.clone());
                changes.push(IdChange::Moved {
                    id: old[*j].0.clone(),
                    metres: cost[i][*j],
                });
            }
            None => {
                let id = format!("{prefix}{next}");
                next += 1;
                changes.push(IdChange::New { id: id.clone() });
                ids.push(id);
            }
        }
    }
    let used: HashSet<usize> = matched.iter().flatten().copied().collect();
    for (j, (id, _)) in old.iter().enumerate() {
        if !used.contains(&j) {
            changes.push(IdChange::Retired { id: id.clone() });
        }
    }
    (ids, changes)
}

/// Builds the region map.
///
/// ```
/// use anyd_io::default_data_dir;
/// use anyd_regions::{build, BuildOptions, CityTable};
/// let data = default_data_dir();
/// let table = CityTable::load(&data.join("cities.toml")).unwrap();
/// let opts = BuildOptions { cities: Some(vec!["DEN".into()]), ..Default::default() };
/// let out = build(&table, &data.join("traces"), &opts, None).unwrap();
/// assert_eq!(out.map.vocabulary, ["DEN-0", "DEN-1", "DEN-2", "DEN"]);
/// ```
pub fn build(
    table: &CityTable,
    traces_dir: &Path,
    opts: &BuildOptions,
    previous: Option<&RegionMap>,
) -> Result<BuildOutput, BuildError> {
    if opts.k == 0 {
        return Err(BuildError::ZeroK);
    }
    if let Some(r) = opts.refine.iter().find(|r| r.k == 0) {
        return Err(BuildError::Refine {
            id: r.id.clone(),
            problem: "K must be at least 1, got 0".into(),
        });
    }
    let codes = select_cities(table, traces_dir, opts.cities.as_deref())?;
    for r in &opts.refine {
        let code = r.id.split('-').next().unwrap_or("");
        if !codes.iter().any(|c| c == code) {
            return Err(BuildError::Refine {
                id: r.id.clone(),
                problem: format!("its city {code:?} is not among the cities built"),
            });
        }
    }
    if codes.is_empty() {
        return Err(BuildError::NoCities {
            dir: traces_dir.display().to_string(),
        });
    }
    let mut built: Vec<CityClusters> = codes
        .par_iter()
        .map(|code| build_city(table, traces_dir, code, opts))
        .collect::<Result<_, _>>()?;

    let chosen_k = built
        .iter_mut()
        .filter_map(|cc| {
            cc.sweep.take().map(|(k, scores)| ChosenK {
                city: cc.city.code.clone(),
                k,
                scores,
            })
        })
        .collect();
    let mut changes = Vec::new();
    let mut new_ids: Vec<String> = Vec::new();
    let mut refined_ids: Vec<String> = Vec::new();
    for cc in &mut built {
        let code = cc.city.code.clone();
        let old_city = previous.and_then(|p| p.city(&code));
        let old_top: Vec<(String, LatLon)> = old_city
            .map(|c| {
                c.regions
                    .iter()
                    .filter(|r| r.parent.is_none())
                    .map(|r| (r.id.clone(), r.centroid))
                    .collect()
            })
            .unwrap_or_default();
        let mut taken: Vec<String> = old_city
            .map(|c| {
                c.regions
                    .iter()
                    .map(|r| r.id.clone())
                    .chain(c.retired.iter().cloned())
                    .collect()
            })
            .unwrap_or_default();
        let (ids, city_changes) = assign_ids(&cc.centroids, &old_top, &format!("{code}-"), &taken);
        let mut order: Vec<usize> = (0..ids.len()).collect();
        // Regions listed by id number, whatever the canonical order was.
        order.sort_by_key(|&i| id_number(&ids[i]));
        for &i in &order {
            cc.city.regions.push(Region {
                id: ids[i].clone(),
                parent: None,
                centroid: cc.centroids[i],
                points: cc.members[i].len() as u64,
                sites: cc.sites[i].clone(),
            });
        }
        record_changes(&city_changes, &mut cc.city.retired, &mut new_ids);
        changes.extend(city_changes);

        // Refinements: the requested ones, plus the previous map's, with their old K.
        let mut refine: BTreeMap<String, usize> = BTreeMap::new();
        if let Some(old) = old_city {
            for r in old.regions.iter().filter_map(|r| r.parent.as_ref()) {
                *refine.entry(r.clone()).or_insert(0) += 1;
            }
        }
        for r in opts
            .refine
            .iter()
            .filter(|r| r.id.starts_with(&format!("{code}-")))
        {
            refine.insert(r.id.clone(), r.k);
        }
        // Parents before children (a shorter id sorts first among its descendants).
        let mut queue: Vec<(String, usize)> = refine.into_iter().collect();
        queue.sort_by(|a, b| a.0.len().cmp(&b.0.len()).then(a.0.cmp(&b.0)));
        let projection = LocalProjection::new(cc.city.origin);
        for (parent, k) in queue {
            let Some(members) = members_of(cc, &ids, &parent) else {
                let requested = opts.refine.iter().any(|r| r.id == parent);
                if !requested {
                    // The parent was retired: its old children are retired with it.
                    let gone: Vec<IdChange> = old_city
                        .into_iter()
                        .flat_map(|c| &c.regions)
                        .filter(|r| r.parent.as_deref() == Some(parent.as_str()))
                        .map(|r| IdChange::Retired { id: r.id.clone() })
                        .collect();
                    record_changes(&gone, &mut cc.city.retired, &mut refined_ids);
                    changes.extend(gone);
                    continue;
                }
                return Err(BuildError::Refine {
                    id: parent,
                    problem: format!("no such region in city {code}"),
                });
            };
            if cc
                .city
                .regions
                .iter()
                .any(|r| r.id == parent && !r.sites.is_empty())
            {
                return Err(BuildError::Refine {
                    id: parent,
                    problem: "it is drawn with several centroids (a region of speed-classes, area-classes or speed-likelihood), and \
                              only a region of one centroid can be refined"
                        .to_string(),
                });
            }
            let seed = opts.seed ^ id_seed(&parent);
            let (groups, centroids, _) = cluster_subset(
                &code,
                &cc.positions,
                &cc.features,
                Some(&members),
                k,
                opts,
                &projection,
                seed,
            )
            .map_err(|e| BuildError::Refine {
                id: parent.clone(),
                problem: e.to_string(),
            })?;
            let old_children: Vec<(String, LatLon)> = old_city
                .into_iter()
                .flat_map(|c| &c.regions)
                .filter(|r| r.parent.as_deref() == Some(parent.as_str()))
                .map(|r| (r.id.clone(), r.centroid))
                .collect();
            let (child_ids, child_changes) =
                assign_ids(&centroids, &old_children, &format!("{parent}."), &taken);
            let mut order: Vec<usize> = (0..child_ids.len()).collect();
            order.sort_by_key(|&i| id_number(&child_ids[i]));
            for &i in &order {
                cc.city.regions.push(Region {
                    id: child_ids[i].clone(),
                    parent: Some(parent.clone()),
                    centroid: centroids[i],
                    points: groups[i].len() as u64,
                    sites: Vec::new(),
                });
                cc.refined.push((child_ids[i].clone(), groups[i].clone()));
            }
            taken.extend(child_ids);
            record_changes(&child_changes, &mut cc.city.retired, &mut refined_ids);
            changes.extend(child_changes);
        }
        // Children right after their parent, so a city reads top-down.
        let regions = std::mem::take(&mut cc.city.regions);
        cc.city.regions = tree_order(regions);
        // Ids retired before this build stay retired.
        if let Some(old) = old_city {
            for id in &old.retired {
                if !cc.city.retired.contains(id) {
                    cc.city.retired.push(id.clone());
                }
            }
        }
        cc.city.retired.sort_by_key(|a| id_key(a));
    }

    let mut vocabulary: Vec<String> = previous.map(|p| p.vocabulary.clone()).unwrap_or_default();
    vocabulary.extend(new_ids);
    vocabulary.extend(refined_ids);

    let built_codes: Vec<String> = built.iter().map(|c| c.city.code.clone()).collect();
    let mut cities: Vec<City> = Vec::new();
    let mut inputs = Vec::new();
    let mut carried: Vec<City> = previous
        .map(|p| {
            p.cities
                .iter()
                .filter(|c| !built_codes.contains(&c.code))
                .cloned()
                .collect()
        })
        .unwrap_or_default();
    for cc in built {
        inputs.extend(cc.inputs);
        cities.push(cc.city);
    }
    if let Some(p) = previous {
        for city in &carried {
            let prefix = format!("{}/", city.code);
            inputs.extend(
                p.inputs
                    .iter()
                    .filter(|i| i.file.starts_with(&prefix))
                    .cloned(),
            );
        }
    }
    cities.append(&mut carried);
    // Map order: table order, unknown (carried) codes last by code.
    cities.sort_by_key(|c| {
        (
            table.position(&c.code).unwrap_or(usize::MAX),
            c.code.clone(),
        )
    });
    inputs.sort_by_key(|i| {
        let code = i.file.split('/').next().unwrap_or("").to_string();
        (table.position(&code).unwrap_or(usize::MAX), i.file.clone())
    });
    for city in &cities {
        if !vocabulary.contains(&city.code) {
            vocabulary.push(city.code.clone());
        }
    }
    let mut map = RegionMap {
        schema: MAP_SCHEMA.to_string(),
        generator: format!("anyd {}", env!("CARGO_PKG_VERSION")),
        config: BuildConfig {
            seed: opts.seed,
            n_runs: opts.n_runs,
            features: opts.features,
            columns: opts.columns.to_map(),
        },
        inputs,
        cities,
        vocabulary,
        content_hash: String::new(),
    };
    map.check_vocabulary().map_err(BuildError::Inconsistent)?;
    map.seal();
    Ok(BuildOutput {
        map,
        changes,
        built: built_codes,
        chosen_k,
    })
}

/// Seed offset for refining a region, so sibling refinements use different streams.
fn id_seed(id: &str) -> u64 {
    // FNV-1a: stable across platforms and Rust versions (unlike `DefaultHasher`).
    id.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// The trailing number of an id (`MIA-12` → 12, `MIA-1.3` → 3).
fn id_number(id: &str) -> usize {
    id.rsplit(['-', '.'])
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or(usize::MAX)
}

/// Sort key of an id: its numbers, so `MIA-2 < MIA-10` and `MIA-1 < MIA-1.0 < MIA-2`.
fn id_key(id: &str) -> Vec<usize> {
    id.split_once('-')
        .map(|(_, rest)| {
            rest.split('.')
                .map(|n| n.parse().unwrap_or(usize::MAX))
                .collect()
        })
        .unwrap_or_default()
}

/// Regions depth-first: each parent followed by its children, siblings by id number.
fn tree_order(regions: Vec<Region>) -> Vec<Region> {
    let mut sorted = regions;
    sorted.sort_by_key(|r| id_key(&r.id));
    sorted
}

fn record_changes(changes: &[IdChange], retired: &mut Vec<String>, new_ids: &mut Vec<String>) {
    for c in changes {
        match c {
            IdChange::New { id } => new_ids.push(id.clone()),
            IdChange::Retired { id } => retired.push(id.clone()),
            IdChange::Moved { .. } => {}
        }
    }
}

impl CityClusters {
    fn top_members(&self, ids: &[String], id: &str) -> Option<Vec<u32>> {
        ids.iter()
            .position(|i| i == id)
            .map(|i| self.members[i].clone())
    }
}

fn members_of(cc: &CityClusters, ids: &[String], id: &str) -> Option<Vec<u32>> {
    cc.top_members(ids, id).or_else(|| {
        cc.refined
            .iter()
            .find(|(i, _)| i == id)
            .map(|(_, m)| m.clone())
    })
}

/// The cities a build or sweep covers, in city-table order: the `given` codes (each must be in
/// the table), else every city with a trace directory under `traces_dir`.
pub(crate) fn select_cities(
    table: &CityTable,
    traces_dir: &Path,
    given: Option<&[String]>,
) -> Result<Vec<String>, BuildError> {
    let known: Vec<&str> = table.cities.iter().map(|c| c.code.as_str()).collect();
    let mut codes: Vec<String> = match given {
        Some(list) => {
            for code in list {
                table.require(code, "given")?;
            }
            list.to_vec()
        }
        None => city_dirs(traces_dir, &known)?,
    };
    codes.sort_by_key(|c| table.position(c));
    codes.dedup();
    Ok(codes)
}
