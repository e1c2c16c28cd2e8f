//! The simulated phantom (`[scene.phantom]`): a CT-like volume of a block of soft tissue
//! with inclusions and eight landmark beads on its surface, held by a reference tool, and
//! what a navigation system needs to show a tool in it: the landmarks as model points and
//! a landmark registration of the volume to the reference.
//!
//! The model frame is the volume's physical frame (LPS, mm), centred on the block. The
//! registration is made as a user would make it: each landmark touched (its true place on
//! the reference, plus `registration_fle_mm` of Gaussian noise per axis) and the
//! paired-point registration solved, so its FRE is a real one.

use std::path::Path;

use anyhow::Context as _;
use nalgebra::{Isometry3, Vector3};
use posebus_config::registration_file::{FilePose, RegistrationFile};
use posebus_math::calibration::landmarks::{self, Matching};
use posebus_seqfile::volume::Volume;
use rand::SeedableRng as _;
use rand_distr::{Distribution as _, Normal};

/// Half the volume's extent along each axis, mm (the volume is 260 x 120 x 200 mm).
pub const HALF_EXTENT_MM: [f64; 3] = [130.0, 60.0, 100.0];
/// Half the block's extent, mm; its edges are rounded with [`EDGE_RADIUS_MM`].
pub const BLOCK_HALF_MM: [f64; 3] = [120.0, 50.0, 90.0];
/// The radius of the block's rounded edges, mm.
pub const EDGE_RADIUS_MM: f64 = 10.0;
/// The radius of a landmark bead, mm.
pub const BEAD_RADIUS_MM: f64 = 2.5;

/// Grey levels (Hounsfield-like units).
pub mod hu {
    /// Around the block.
    pub const AIR: f32 = -1000.0;
    /// The block.
    pub const TISSUE: f32 = 40.0;
    /// The spherical target.
    pub const TARGET: f32 = 250.0;
    /// The rod.
    pub const ROD: f32 = 700.0;
    /// The fatty sphere.
    pub const FAT: f32 = -100.0;
    /// A landmark bead.
    pub const BEAD: f32 = 2000.0;
}

/// The centre of the spherical target, model frame, mm (a display's `target_mm`).
pub const TARGET_MM: [f64; 3] = [40.0, 0.0, -30.0];
/// The target's radius, mm.
pub const TARGET_RADIUS_MM: f64 = 18.0;

/// The landmarks, model frame, mm: five on the anterior face (`y = -50`), one on each side
/// face, one on the superior face; each a bead centred on the surface.
pub const LANDMARKS: [(&str, [f64; 3]); 8] = [
    ("anterior right inferior", [-100.0, -50.0, -70.0]),
    ("anterior left inferior", [100.0, -50.0, -70.0]),
    ("anterior left superior", [100.0, -50.0, 70.0]),
    ("anterior right superior", [-100.0, -50.0, 70.0]),
    ("anterior centre", [0.0, -50.0, 0.0]),
    ("right side", [-120.0, 0.0, -40.0]),
    ("left side", [120.0, 10.0, 40.0]),
    ("superior", [0.0, 0.0, 90.0]),
];

/// The grey level at a point of the model frame.
pub fn grey_level(p: Vector3<f64>) -> f32 {
    if LANDMARKS
        .iter()
        .any(|(_, l)| (p - Vector3::from(*l)).norm() <= BEAD_RADIUS_MM)
    {
        return hu::BEAD;
    }
    // A box with rounded edges: the distance to the shrunk box within the radius.
    let outside =
        Vector3::from_fn(|r, _| (p[r].abs() - (BLOCK_HALF_MM[r] - EDGE_RADIUS_MM)).max(0.0));
    if outside.norm() > EDGE_RADIUS_MM {
        return hu::AIR;
    }
    if (p - Vector3::from(TARGET_MM)).norm() <= TARGET_RADIUS_MM {
        return hu::TARGET;
    }
    // A rod along z, and a fatty sphere.
    if (p.x + 60.0).hypot(p.y - 10.0) <= 8.0 && p.z.abs() <= 70.0 {
        return hu::ROD;
    }
    if (p - Vector3::new(-20.0, -20.0, 50.0)).norm() <= 12.0 {
        return hu::FAT;
    }
    hu::TISSUE
}

/// The phantom's volume with voxels of `spacing_mm`, centred on the model frame's origin.
pub fn volume(spacing_mm: f64) -> Volume {
    let size = HALF_EXTENT_MM.map(|h| (2.0 * h / spacing_mm).floor() as usize + 1);
    let origin = [0, 1, 2].map(|r| -((size[r] - 1) as f64) * spacing_mm / 2.0);
    let mut voxels = Vec::with_capacity(size.iter().product());
    for k in 0..size[2] {
        for j in 0..size[1] {
            for i in 0..size[0] {
                let p = Vector3::new(
                    origin[0] + i as f64 * spacing_mm,
                    origin[1] + j as f64 * spacing_mm,
                    origin[2] + k as f64 * spacing_mm,
                );
                voxels.push(grey_level(p));
            }
        }
    }
    Volume::new(size, [spacing_mm; 3], origin, voxels).expect("the phantom's geometry is valid")
}

/// The landmark registration a user would make: every landmark touched at its true place
/// on the reference with `fle_mm` of noise per axis (seeded), solved in order.
pub fn simulated_registration(
    reference: &str,
    reference_from_model: &Isometry3<f64>,
    fle_mm: f64,
    seed: u64,
) -> anyhow::Result<RegistrationFile> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let noise = Normal::new(0.0, fle_mm).context("the touch noise")?;
    let model: Vec<Vector3<f64>> = LANDMARKS.iter().map(|(_, p)| Vector3::from(*p)).collect();
    let touched: Vec<Vector3<f64>> = model
        .iter()
        .map(|p| {
            let at = reference_from_model * nalgebra::Point3::from(*p);
            at.coords + Vector3::from_fn(|_, _| noise.sample(&mut rng))
        })
        .collect();
    let r = landmarks::register(&model, &touched, Matching::InOrder, 5.0 + 10.0 * fle_mm)
        .context("registering the phantom's landmarks")?;
    let (q, t) = (
        r.reference_from_model.rotation,
        r.reference_from_model.translation.vector,
    );
    Ok(RegistrationFile {
        reference: reference.to_string(),
        fre_mm: r.fre_mm,
        landmarks: model.len(),
        reference_from_model: FilePose {
            position_mm: [t.x, t.y, t.z],
            orientation_wxyz: [q.w, q.i, q.j, q.k],
        },
    })
}

/// The landmarks as `posebus register landmarks --model-points` reads them.
pub fn model_points_json() -> String {
    let points: Vec<_> = LANDMARKS
        .iter()
        .map(|(name, p)| serde_json::json!({"name": name, "position_mm": p}))
        .collect();
    serde_json::to_string_pretty(&serde_json::json!({ "points": points }))
        .expect("names and numbers serialize")
}

/// Writes the phantom's three files where `[scene.phantom]` says, each whole (written
/// beside and renamed), creating their folders (private to the user, as the run-time
/// directory is).
///
/// # Errors
/// When a file cannot be written.
pub fn write(phantom: &posebus_config::Phantom, seed: u64) -> anyhow::Result<()> {
    let p = &phantom.reference_from_model;
    let reference_from_model =
        posebus_math::geometry::isometry_from_parts(&p.position_mm, &p.orientation_wxyz);
    let registration = simulated_registration(
        &phantom.reference,
        &reference_from_model,
        phantom.registration_fle_mm,
        seed,
    )?;
    let write = |path: &Path, bytes: &[u8]| -> anyhow::Result<()> {
        if let Some(folder) = path.parent().filter(|f| !f.as_os_str().is_empty()) {
            posebus_rt::files::create_private_dir(folder)
                .with_context(|| format!("creating {}", folder.display()))?;
        }
        posebus_rt::files::write_atomically(path, bytes)
            .with_context(|| format!("writing {}", path.display()))
    };
    write(&phantom.model_points, model_points_json().as_bytes())?;
    write(&phantom.registration, registration.to_toml().as_bytes())?;
    write(&phantom.volume, &volume(phantom.spacing_mm).to_metaio())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_volume_shows_the_block_the_target_and_every_landmark() {
        let v = volume(1.5);
        assert_eq!(v.size(), [174, 81, 134]);
        let at = |p: [f64; 3]| v.value_at(p).unwrap();
        assert_eq!(at([0.0, 0.0, 0.0]), hu::TISSUE);
        assert_eq!(at([0.0, 58.0, 0.0]), hu::AIR);
        assert_eq!(at(TARGET_MM), hu::TARGET);
        for (name, l) in LANDMARKS {
            assert!(at(l) > 1000.0, "{name}: {}", at(l));
            // On the surface: tissue on one side, air on the other, within 5 mm.
            let c = Vector3::from(l);
            let nearby = |d: f64| {
                [0, 1, 2].map(|axis| {
                    let mut p = c;
                    p[axis] += d;
                    v.value_at(p.into()).unwrap_or(hu::AIR)
                })
            };
            let seen: Vec<f32> = nearby(5.0).into_iter().chain(nearby(-5.0)).collect();
            assert!(seen.contains(&hu::AIR), "{name}: {seen:?}");
        }
    }

    #[test]
    fn the_simulated_registration_is_near_the_truth_with_a_plausible_fre() {
        let truth = posebus_math::geometry::isometry_from_parts(
            &[-90.0, -170.0, 40.0],
            &[
                std::f64::consts::FRAC_1_SQRT_2,
                std::f64::consts::FRAC_1_SQRT_2,
                0.0,
                0.0,
            ],
        );
        let r = simulated_registration("patient", &truth, 0.35, 1).unwrap();
        r.check().unwrap();
        let found = posebus_math::geometry::isometry_from_parts(
            &r.reference_from_model.position_mm,
            &r.reference_from_model.orientation_wxyz,
        );
        let moved = (found.inverse() * truth).translation.vector.norm();
        assert!(moved < 0.5, "{moved} mm from the truth");
        // FRE of n points with FLE e (per axis): about sqrt(3 (n - 2) / n) e = 0.52 mm.
        assert!((0.2..0.9).contains(&r.fre_mm), "FRE {}", r.fre_mm);
        let points: serde_json::Value = serde_json::from_str(&model_points_json()).unwrap();
        assert_eq!(points["points"].as_array().unwrap().len(), 8);
        assert_eq!(points["points"][4]["position_mm"][1], -50.0);
    }
}
