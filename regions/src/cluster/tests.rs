//! The cluster module's behaviour: the default against plain linfa, determinism, weights,
//! degenerate inputs, silhouette.

use rand::SeedableRng;
use rand_xoshiro::Xoshiro256Plus;

use super::*;
use rand::Rng;
use rand_distr_free::normal;

/// Box–Muller without an extra crate.
mod rand_distr_free {
    use rand::Rng;
    pub fn normal(rng: &mut impl Rng) -> f64 {
        let u: f64 = rng.gen_range(f64::EPSILON..1.0);
        let v: f64 = rng.gen();
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

/// A city-like mixture: `blobs` Gaussian hot spots (σ 300–2000 m) in a 40 km square.
fn mixture(n: usize, blobs: usize, seed: u64) -> WeightedPoints {
    let mut rng = Xoshiro256Plus::seed_from_u64(seed);
    let centres: Vec<(f64, f64, f64)> = (0..blobs)
        .map(|_| {
            (
                rng.gen_range(-20_000.0..20_000.0),
                rng.gen_range(-20_000.0..20_000.0),
                rng.gen_range(300.0..2000.0),
            )
        })
        .collect();
    let mut xy = Vec::with_capacity(2 * n);
    for _ in 0..n {
        let (cx, cy, s) = centres[rng.gen_range(0..blobs)];
        xy.push(cx + s * normal(&mut rng));
        xy.push(cy + s * normal(&mut rng));
    }
    WeightedPoints::new(2, xy).unwrap()
}

/// The default with smaller thresholds, so that tests exercise every stage on few points
/// (unoptimised test builds are slow).
fn small() -> GridKMeans {
    GridKMeans {
        sample: 4_000,
        coreset_min: 10_000,
        grid: 256,
        ..GridKMeans::default()
    }
}

#[test]
fn grid_kmeans_matches_plain_linfa_inertia() {
    let points = mixture(40_000, 14, 7);
    let ours = small().fit(&points, 10, 0).unwrap();
    assert!(
        ours.coreset_len < points.len() / 2,
        "coreset used: {}",
        ours.coreset_len
    );
    let reference = LinfaKMeans::default().fit(&points, 10, 0).unwrap();
    let rel = (ours.inertia - reference.inertia) / reference.inertia;
    assert!(
        rel < 0.005,
        "ours {} vs linfa {} ({rel})",
        ours.inertia,
        reference.inertia
    );
    assert_eq!(ours.sizes.iter().sum::<f64>(), 40_000.0);
    // The linfa-seeded variant runs the same stages to a valid clustering.
    let linfa_seeded = GridKMeans {
        seeding: Seeding::LinfaSample,
        ..small()
    }
    .fit(&points, 10, 0)
    .unwrap();
    assert_eq!(linfa_seeded.sizes.iter().sum::<f64>(), 40_000.0);
    assert!(linfa_seeded.inertia >= reference.inertia * 0.99);
    assert_eq!(ours.labels.len(), 40_000);
}

#[test]
fn same_result_with_one_thread_and_many() {
    let points = mixture(40_000, 8, 3);
    let many = small().fit(&points, 5, 11).unwrap();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| small().fit(&points, 5, 11).unwrap());
    assert_eq!(many, one);
    let other_seed = small().fit(&points, 5, 12).unwrap();
    assert_eq!(other_seed.labels.len(), many.labels.len());
}

#[test]
fn weights_are_honoured() {
    // Two points; weight 3 on the first pulls the single centroid to 1/4 of the way.
    let points = WeightedPoints::new(1, vec![0.0, 4.0])
        .unwrap()
        .with_weights(vec![3.0, 1.0])
        .unwrap();
    let c = GridKMeans::default().fit(&points, 1, 0).unwrap();
    assert!((c.centroids[0] - 1.0).abs() < 1e-12, "{:?}", c.centroids);
    assert!((c.inertia - (3.0 * 1.0 + 9.0)).abs() < 1e-9);
}

#[test]
fn fewer_distinct_points_than_k_still_terminates() {
    // Five copies of two places, K = 3: one cluster must stay empty or duplicate.
    let xy = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0, 5.0, 5.0, 5.0].to_vec();
    let points = WeightedPoints::new(2, xy).unwrap();
    let c = GridKMeans::default().fit(&points, 3, 0).unwrap();
    assert_eq!(c.inertia, 0.0);
    assert_eq!(c.sizes.iter().sum::<f64>(), 5.0);
}

#[test]
fn bad_k_and_bad_points() {
    let points = WeightedPoints::new(2, vec![0.0, 0.0, 1.0, 1.0]).unwrap();
    assert!(matches!(
        GridKMeans::default().fit(&points, 0, 0),
        Err(ClusterError::ZeroK)
    ));
    let err = GridKMeans::default().fit(&points, 3, 0).unwrap_err();
    assert_eq!(err.to_string(), "2 points are fewer than K = 3");
    assert!(WeightedPoints::new(2, vec![0.0, f64::INFINITY]).is_err());
    assert!(WeightedPoints::new(2, vec![0.0]).is_err());
    assert!(points.clone().with_weights(vec![1.0]).is_err());
    assert!(points.with_weights(vec![1.0, -1.0]).is_err());
}

#[test]
fn silhouette_is_higher_for_the_right_k() {
    let points = mixture(5_000, 3, 5);
    let s = |k| {
        let c = small().fit(&points, k, 0).unwrap();
        silhouette_sampled(&points, &c.labels, 500, 0).unwrap()
    };
    let (s3, s8) = (s(3), s(8));
    assert!(s3 > s8, "silhouette k=3 {s3} <= k=8 {s8}");
    let one = vec![0u32; points.len()];
    assert_eq!(silhouette_sampled(&points, &one, 1000, 0), None);
}
