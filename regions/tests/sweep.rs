//! `sweep` on the embedded data: one row per city and K, consistent sizes, falling inertia.

use anyd_io::default_data_dir;
use anyd_regions::{format_sweep_table, sweep, BuildError, CityTable, SweepOptions};

fn table() -> CityTable {
    CityTable::load(&default_data_dir().join("cities.toml")).unwrap()
}

#[test]
fn sweep_rows_per_city_and_k() {
    let opts = SweepOptions {
        ks: vec![1, 3, 10],
        cities: Some(vec!["NRU".into(), "DEN".into()]),
        silhouette_sample: 500,
        ..SweepOptions::default()
    };
    let rows = sweep(&table(), &default_data_dir().join("traces"), &opts).unwrap();
    // Table order (NRU before DEN in cities.toml), then K in the given order.
    let keys: Vec<(&str, usize)> = rows.iter().map(|r| (r.city.as_str(), r.k)).collect();
    let nru_first = table().position("NRU") < table().position("DEN");
    let (a, b) = if nru_first {
        ("NRU", "DEN")
    } else {
        ("DEN", "NRU")
    };
    assert_eq!(keys, [(a, 1), (a, 3), (a, 10), (b, 1), (b, 3), (b, 10)]);
    for city in rows.chunks(3) {
        assert!(city[0].inertia > city[1].inertia && city[1].inertia > city[2].inertia);
        assert_eq!(city[0].silhouette, None);
        for r in city {
            assert_eq!(r.sizes.len(), r.k);
            assert_eq!(r.sizes.iter().sum::<u64>() as usize, r.points);
            assert!(r.sizes.windows(2).all(|w| w[0] >= w[1]), "largest first");
            if let Some(s) = r.silhouette {
                assert!((-1.0..=1.0).contains(&s));
            }
        }
    }
    let text = format_sweep_table(&rows);
    assert_eq!(text.lines().count(), 7);
    // Deterministic.
    assert_eq!(
        sweep(&table(), &default_data_dir().join("traces"), &opts).unwrap(),
        rows
    );
    // Machine output is JSON with the same rows.
    let json = serde_json::to_value(&rows).unwrap();
    assert_eq!(json[1]["k"], 3);
}

#[test]
fn sweep_rejects_zero_k_and_too_large_k() {
    let traces = default_data_dir().join("traces");
    let zero = SweepOptions {
        ks: vec![0, 3],
        ..SweepOptions::default()
    };
    assert!(matches!(
        sweep(&table(), &traces, &zero),
        Err(BuildError::ZeroK)
    ));
    let huge = SweepOptions {
        ks: vec![3, 100_000],
        cities: Some(vec!["DEN".into()]),
        ..SweepOptions::default()
    };
    let err = sweep(&table(), &traces, &huge).unwrap_err().to_string();
    assert!(
        err.contains("city DEN") && err.contains("3318") && err.contains("K = 100000"),
        "{err}"
    );
}
