//! Temporal calibration time: the lag between 20 s of tracker (40 Hz) and video (11.5 Hz)
//! signals with the default two-stage search; the worst case of a 1 ms step over the whole
//! +-0.5 s range (1001 candidate lags x ~19000 grid samples); and the line detection in one
//! 820 x 616 ultrasound frame.
//!
//! `cargo bench -p posebus-math --bench temporal`

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use posebus_math::calibration::temporal::{
    GrayImage, LagOptions, LineParams, Signal, detect_line, estimate_lag,
};

fn motion(t: f64) -> f64 {
    14.0 * (1.95 * t).sin() + 9.0 * (3.33 * t + 1.0).sin() + 5.0 * (5.47 * t + 2.0).sin()
}

/// A deterministic pseudo-random value in `[-0.5, 0.5)` (no RNG needed for timing).
fn wobble(i: usize) -> f64 {
    let x = (i as u64)
        .wrapping_mul(6_364_136_223_846_793_005)
        .rotate_left(29);
    (x >> 11) as f64 / (1u64 << 53) as f64 - 0.5
}

fn signal(rate_hz: f64, lag_s: f64, scale: f64) -> Signal {
    let n = (20.0 * rate_hz) as usize;
    let t_s: Vec<f64> = (0..n).map(|i| i as f64 / rate_hz).collect();
    let value = t_s
        .iter()
        .enumerate()
        .map(|(i, &t)| scale * motion(t) + 0.3 * wobble(i))
        .collect();
    Signal::new(t_s.iter().map(|t| t + lag_s).collect(), value).unwrap()
}

fn frame(width: usize, height: usize) -> Vec<u8> {
    (0..width * height)
        .map(|i| {
            let (x, y) = ((i % width) as f64, (i / width) as f64);
            let d = y - 300.0 - 0.1 * (x - 410.0);
            let line = 180.0 * (-d * d / 12.0).exp();
            (8.0 + line + 16.0 * wobble(i)).clamp(0.0, 255.0) as u8
        })
        .collect()
}

fn temporal(c: &mut Criterion) {
    let mut group = c.benchmark_group("temporal calibration");
    let tracker = signal(40.0, 0.0, 1.0);
    let video = signal(11.5, 0.0374, -2.5);
    group.bench_function("lag, 20 s, 40 Hz vs 11.5 Hz", |b| {
        b.iter(|| black_box(estimate_lag(&tracker, &video, &LagOptions::default()).unwrap()))
    });
    let every_ms = LagOptions {
        coarse_step_s: Some(0.001),
        ..LagOptions::default()
    };
    group.bench_function("lag, 20 s, 1001 candidates at 1 ms", |b| {
        b.iter(|| black_box(estimate_lag(&tracker, &video, &every_ms).unwrap()))
    });
    let pixels = frame(820, 616);
    let image = GrayImage::new(820, 616, 820, &pixels).unwrap();
    let params = LineParams::default();
    group.bench_function("line, 820 x 616 frame", |b| {
        b.iter(|| black_box(detect_line(image, None, &params).unwrap()))
    });
    group.finish();
}

criterion_group!(benches, temporal);
criterion_main!(benches);
