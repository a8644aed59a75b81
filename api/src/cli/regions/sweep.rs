//! `anyd regions sweep`: compare K values per city, or (`--maps`) region maps by the speed
//! information of their regions.

use std::process::ExitCode;

use anyd_io::flags::integer;
use std::path::PathBuf;

use anyd_regions::{
    best_k, best_map, compare_maps, format_compare_table, format_sweep_table, mean_bits, sweep,
    CompareOptions, MapScore, RegionMap, SweepOptions, SweepRow,
};
use clap::Args;

use super::build::{FeaturesArg, TraceInputArgs, MAX_K, MAX_RUNS};

/// Cluster each city for several K and print inertia, silhouette (on a fixed-seed sample) and
/// cluster sizes, to choose K (the paper compared K = 1, 3, 10); or, with --maps, score region
/// maps already built (by any builder) by how much their regions tell about the speeds driven
/// in the traces, to choose a map (README, "Which region map").
#[derive(Debug, Args)]
pub struct SweepArgs {
    #[command(flatten)]
    pub input: TraceInputArgs,
    /// K values to compare (comma-separated) [range: 1 to 1000 each].
    #[arg(long, value_delimiter = ',', default_value = "1,3,5,10", value_parser = integer::<usize>(1, MAX_K))]
    pub k: Vec<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// K-means runs per K; the lowest inertia wins [range: 1 to 1000].
    #[arg(long, default_value_t = 4, value_parser = integer::<usize>(1, MAX_RUNS))]
    pub runs: usize,
    #[arg(long, value_enum, default_value_t = FeaturesArg::Position)]
    pub features: FeaturesArg,
    /// Points sampled for the silhouette (its cost grows with the square; 0: no silhouette)
    /// [range: 0 to 100000].
    #[arg(long, default_value_t = 2000, value_parser = integer::<usize>(0, 100_000))]
    pub silhouette_sample: usize,
    /// Compare these region maps instead of K values (comma-separated files): per city, the
    /// held-out bits per timed trace point that knowing a point's region saves in coding its
    /// speed; the map of the most is the one whose regions drive most differently. Needs timed
    /// traces; the K-means options do not apply. With --json: {"rows": [...], "mean_bits": {map:
    /// bits}, "most": map, "most_per_city": {city: map}}; a tie goes to the map given first.
    #[arg(long, value_name = "FILES", value_delimiter = ',', conflicts_with_all = ["k", "seed", "runs", "features", "silhouette_sample"])]
    pub maps: Option<Vec<PathBuf>>,
    /// Print JSON (an array of rows) instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: SweepArgs) -> anyhow::Result<ExitCode> {
    let (table, traces) = args.input.load()?;
    if let Some(files) = &args.maps {
        let maps = files
            .iter()
            .map(|f| Ok((f.display().to_string(), RegionMap::load(f)?)))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let opts = CompareOptions {
            cities: args.input.city,
            columns: args.input.columns.unwrap_or_default(),
            allow_incomplete: args.input.allow_incomplete,
        };
        let rows = compare_maps(&table, &traces, &maps, &opts)?;
        if args.json {
            let (per_city, overall) = best_map(&rows);
            let per_city: serde_json::Map<String, serde_json::Value> = per_city
                .into_iter()
                .map(|(city, map)| (city, map.into()))
                .collect();
            let mean: serde_json::Map<String, serde_json::Value> = mean_bits(&rows)
                .into_iter()
                .map(|(map, bits)| (map, bits.into()))
                .collect();
            let out = serde_json::json!({"rows": rows, "mean_bits": mean, "most": overall,
                "most_per_city": per_city});
            println!("{}", serde_json::to_string_pretty(&out)?);
        } else {
            print!("{}", format_compare_table(&rows));
            println!("{}", most_information_line(&rows));
        }
        return Ok(ExitCode::SUCCESS);
    }
    let opts = SweepOptions {
        ks: args.k,
        seed: args.seed,
        n_runs: args.runs,
        features: args.features.into(),
        cities: args.input.city,
        silhouette_sample: args.silhouette_sample,
        columns: args.input.columns.unwrap_or_default(),
        allow_incomplete: args.input.allow_incomplete,
    };
    let rows = sweep(&table, &traces, &opts)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        print!("{}", format_sweep_table(&rows));
        println!("{}", chosen_line(&rows));
    }
    Ok(ExitCode::SUCCESS)
}

/// The K `anyd regions build --builder kmeans-sweep --sweep-k …` (with these K) builds per city:
/// the highest silhouette, ties to the smaller K (`anyd_regions::best_k`).
fn chosen_line(rows: &[SweepRow]) -> String {
    let mut cities: Vec<&str> = Vec::new();
    for r in rows {
        if !cities.contains(&r.city.as_str()) {
            cities.push(&r.city);
        }
    }
    let chosen: Vec<String> = cities
        .iter()
        .map(|city| {
            let scores: Vec<_> = rows
                .iter()
                .filter(|r| r.city == *city)
                .map(|r| (r.k, r.silhouette))
                .collect();
            best_k(&scores).map_or_else(|| format!("{city} -"), |k| format!("{city} {k}"))
        })
        .collect();
    format!(
        "highest silhouette (--builder kmeans-sweep --sweep-k with these K): {}",
        chosen.join(", ")
    )
}

/// The map of the most speed information per city and over all cities.
fn most_information_line(rows: &[MapScore]) -> String {
    let (cities, overall) = best_map(rows);
    let overall = overall.as_deref().unwrap_or("-");
    let per_city = if cities.iter().all(|(_, m)| m == overall) {
        "the same in every city".to_string()
    } else {
        let cities: Vec<String> = cities.iter().map(|(c, m)| format!("{c} {m}")).collect();
        format!("per city: {}", cities.join(", "))
    };
    format!("most speed information: {overall} over all cities; {per_city}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(city: &str, k: usize, silhouette: Option<f64>) -> SweepRow {
        SweepRow {
            city: city.into(),
            k,
            points: 10,
            inertia: 1.0,
            silhouette,
            sizes: vec![],
        }
    }

    #[test]
    fn the_information_line_names_the_best_map_overall_and_where_cities_differ() {
        let row = |map: &str, city: &str, bits| MapScore {
            map: map.into(),
            city: city.into(),
            regions: 3,
            points: 100,
            bits: Some(bits),
        };
        // b leads in MIA; in PIT a trails (one pick everywhere) or leads by enough to lead overall.
        for (pit_a, want) in [
            (0.0, "b over all cities; the same in every city"),
            (0.9, "a over all cities; per city: MIA b, PIT a"),
        ] {
            let rows = [
                row("a", "MIA", 0.1),
                row("b", "MIA", 0.3),
                row("a", "PIT", pit_a),
                row("b", "PIT", 0.2),
            ];
            assert_eq!(
                most_information_line(&rows),
                format!("most speed information: {want}")
            );
        }
    }

    #[test]
    fn the_chosen_line_names_each_citys_highest_silhouette() {
        let rows = [
            row("MIA", 1, None),
            row("MIA", 3, Some(0.4)),
            row("MIA", 5, Some(0.6)),
            row("PIT", 1, None),
        ];
        assert!(
            chosen_line(&rows).ends_with(": MIA 5, PIT -"),
            "{}",
            chosen_line(&rows)
        );
    }
}
