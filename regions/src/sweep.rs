//! Compare K values per city (`anyd regions sweep --k 1,3,5,10`): inertia, sampled silhouette
//! and cluster sizes, so that K can be chosen from the data (the paper compared K = 1, 3, 10).

use std::path::Path;

use rayon::prelude::*;
use serde::Serialize;

use crate::build::{read_city_traces, require_points, select_cities, BuildError};
use crate::city::CityTable;
use crate::cluster::{silhouette_sampled, Clusterer, GridKMeans};
use crate::features::{feature_points, projected_positions};
use crate::map::Features;
use crate::project::LocalProjection;
use anyd_io::ColumnMap;

/// Sweep settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepOptions {
    /// K values, each ≥ 1.
    pub ks: Vec<usize>,
    pub seed: u64,
    pub n_runs: usize,
    pub features: Features,
    /// Cities (codes); `None` = every city with a trace directory.
    pub cities: Option<Vec<String>>,
    /// Points sampled (fixed seed) for the silhouette, which costs O(sample²).
    pub silhouette_sample: usize,
    /// CSV columns named explicitly (`--columns`); other fields by alias.
    pub columns: ColumnMap,
    /// As [`BuildOptions::allow_incomplete`](crate::BuildOptions::allow_incomplete).
    pub allow_incomplete: bool,
}

impl Default for SweepOptions {
    fn default() -> Self {
        Self {
            ks: vec![1, 3, 5, 10],
            seed: 0,
            n_runs: 4,
            features: Features::Position,
            cities: None,
            silhouette_sample: 2000,
            columns: ColumnMap::default(),
            allow_incomplete: false,
        }
    }
}

/// One city at one K.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SweepRow {
    pub city: String,
    pub k: usize,
    /// Points clustered.
    pub points: usize,
    /// Sum of squared distances to the centroids in the clustering's feature space
    /// (m² for position features).
    pub inertia: f64,
    /// Mean silhouette on the sample, in [-1, 1]; `None` for K = 1.
    pub silhouette: Option<f64>,
    /// Points per cluster, largest first.
    pub sizes: Vec<u64>,
}

/// Runs the sweep: one row per city (table order) and K (given order).
///
/// ```
/// use anyd_io::default_data_dir;
/// use anyd_regions::{sweep, CityTable, SweepOptions};
/// let data = default_data_dir();
/// let table = CityTable::load(&data.join("cities.toml")).unwrap();
/// let opts = SweepOptions { ks: vec![1, 3], cities: Some(vec!["DEN".into()]), ..Default::default() };
/// let rows = sweep(&table, &data.join("traces"), &opts).unwrap();
/// assert_eq!(rows.len(), 2);
/// assert!(rows[1].inertia < rows[0].inertia);
/// assert_eq!(rows[1].sizes.iter().sum::<u64>() as usize, rows[1].points);
/// ```
pub fn sweep(
    table: &CityTable,
    traces_dir: &Path,
    opts: &SweepOptions,
) -> Result<Vec<SweepRow>, BuildError> {
    if opts.ks.contains(&0) {
        return Err(BuildError::ZeroK);
    }
    let codes = select_cities(table, traces_dir, opts.cities.as_deref())?;
    let per_city: Vec<Vec<SweepRow>> = codes
        .par_iter()
        .map(|code| -> Result<Vec<SweepRow>, BuildError> {
            let (entry, traces) = read_city_traces(
                table,
                traces_dir,
                code,
                &opts.columns,
                opts.allow_incomplete,
            )?;
            require_points(code, &traces, opts.ks.iter().copied().max().unwrap_or(1))?;
            let err = |source| BuildError::Cluster {
                city: code.clone(),
                source,
            };
            let xy =
                projected_positions(&traces, &LocalProjection::new(entry.center)).map_err(err)?;
            let features = feature_points(&traces, &xy, opts.features).map_err(err)?;
            let clusterer = GridKMeans {
                n_runs: opts.n_runs,
                ..GridKMeans::default()
            };
            opts.ks
                .iter()
                .map(|&k| {
                    let fit = clusterer.fit(&features, k, opts.seed).map_err(err)?;
                    let mut sizes: Vec<u64> = fit.sizes.iter().map(|&s| s as u64).collect();
                    sizes.sort_unstable_by(|a, b| b.cmp(a));
                    Ok(SweepRow {
                        city: code.clone(),
                        k,
                        points: features.len(),
                        inertia: fit.inertia,
                        silhouette: silhouette_sampled(
                            &features,
                            &fit.labels,
                            opts.silhouette_sample,
                            opts.seed,
                        ),
                        sizes,
                    })
                })
                .collect()
        })
        .collect::<Result<_, _>>()?;
    Ok(per_city.into_iter().flatten().collect())
}

/// The rows as an aligned text table.
///
/// ```
/// use anyd_regions::{format_sweep_table, SweepRow};
/// let row = SweepRow { city: "DEN".into(), k: 2, points: 3, inertia: 1.5e6,
///     silhouette: Some(0.5), sizes: vec![2, 1] };
/// let text = format_sweep_table(&[row]);
/// assert!(text.contains("DEN") && text.contains("0.500") && text.contains("2 1"));
/// ```
pub fn format_sweep_table(rows: &[SweepRow]) -> String {
    let mut out = format!(
        "{:<6} {:>4} {:>9} {:>16} {:>10}  sizes (largest first)\n",
        "city", "k", "points", "inertia", "silhouette"
    );
    for r in rows {
        let sil = r
            .silhouette
            .map_or_else(|| "-".to_string(), |s| format!("{s:.3}"));
        let sizes: Vec<String> = r.sizes.iter().map(u64::to_string).collect();
        out.push_str(&format!(
            "{:<6} {:>4} {:>9} {:>16.4e} {:>10}  {}\n",
            r.city,
            r.k,
            r.points,
            r.inertia,
            sil,
            sizes.join(" ")
        ));
    }
    out
}
