//! Calibration time: `A X = Y B` with 20 and 200 noisy stations (robust start, refinement,
//! statistics and leave-one-out included), and pivot calibration with 50 poses.
//!
//! `cargo bench -p posebus-math --bench calibration`

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use posebus_math::calibration::{ax_yb, pivot};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};

fn stations(n: usize) -> Vec<ax_yb::Station> {
    let x = Isometry3::new(Vector3::new(5.0, 30.0, -8.0), Vector3::new(0.1, -0.2, 0.3));
    let y = Isometry3::new(
        Vector3::new(20.0, -10.0, -1200.0),
        Vector3::new(0.05, 0.1, -0.4),
    );
    let mut rng = StdRng::seed_from_u64(1);
    let noise = Normal::new(0.0, 1.0).unwrap();
    let mut v = |s: f64| {
        Vector3::new(
            noise.sample(&mut rng),
            noise.sample(&mut rng),
            noise.sample(&mut rng),
        ) * s
    };
    (0..n)
        .map(|i| {
            let k = i as f64;
            let a = Isometry3::new(
                Vector3::new(60.0 * (0.7 * k).sin(), 50.0 * (1.3 * k).cos(), -1500.0),
                Vector3::new(
                    0.6 * (0.9 * k).sin(),
                    0.5 * (1.7 * k + 1.0).cos(),
                    0.7 * (0.5 * k + 2.0).sin(),
                ),
            );
            let b = y.inverse() * a * x;
            let b = Isometry3::from_parts(
                Translation3::from(b.translation.vector + v(0.35)),
                b.rotation * UnitQuaternion::from_scaled_axis(v(0.003)),
            );
            ax_yb::Station {
                a: Isometry3::from_parts(
                    Translation3::from(a.translation.vector + v(0.15)),
                    a.rotation,
                ),
                b,
            }
        })
        .collect()
}

fn calibration(c: &mut Criterion) {
    let mut group = c.benchmark_group("calibrate");
    for n in [20usize, 200] {
        let s = stations(n);
        group.bench_with_input(BenchmarkId::new("A X = Y B", n), &s, |b, s| {
            b.iter(|| black_box(ax_yb::calibrate(s, 1).unwrap()))
        });
    }
    let tip = Vector3::new(0.0, -100.0, 0.0);
    let poses: Vec<Isometry3<f64>> = (0..50)
        .map(|i| {
            let k = i as f64;
            let r = UnitQuaternion::from_scaled_axis(Vector3::new(
                0.5 * (0.8 * k).sin(),
                0.5 * (0.8 * k).cos(),
                0.1,
            ));
            Isometry3::from_parts((Vector3::new(0.0, 0.0, -1500.0) - r * tip).into(), r)
        })
        .collect();
    group.bench_function("pivot RANSAC, 50 poses", |b| {
        b.iter(|| black_box(pivot::calibrate_ransac(&poses, 1.0, 1).unwrap()))
    });
    group.finish();
}

criterion_group!(benches, calibration);
criterion_main!(benches);
