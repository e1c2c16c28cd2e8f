//! Runs one filter step (predict + update with 3 markers) many times, for profilers:
//! `valgrind --tool=callgrind target/release/examples/filter_step`.

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use posebus_engine::state::ToolState;
use posebus_engine::ukf::{GATE_MARKER_P999, ProcessNoise, Ukf};
use posebus_engine::{MAX_MARKERS, Matrix12};

fn main() {
    let geometry = [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(0.0, 50.0, 0.0),
        Vector3::new(25.0, 100.0, 0.0),
    ];
    let pose = Isometry3::new(
        Vector3::new(10.0, 20.0, -1500.0),
        Vector3::new(0.1, 0.2, 0.3),
    );
    let mut measured = [Vector3::zeros(); MAX_MARKERS];
    for (slot, m) in measured.iter_mut().zip(&geometry) {
        *slot = (pose * Point3::from(*m)).coords;
    }
    let noise = ProcessNoise {
        accel_mm_s2: 300.0,
        angular_accel_rad_s2: 3.0,
    };
    let start = Ukf::new(
        ToolState::at_rest(pose.translation.vector, UnitQuaternion::from(pose.rotation)),
        Matrix12::identity() * 0.01,
        0,
    );
    let steps: u64 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(10_000);
    let mut used = 0;
    for _ in 0..steps {
        let mut ukf = start;
        ukf.predict(16_666_667, &noise);
        used += ukf
            .update_markers(&geometry, &measured, 0b111, 0.3, GATE_MARKER_P999)
            .used;
    }
    std::hint::black_box(used);
}
