//! Tuning the eigensolver for the heat kernel signature: for a planned field's mesh,
//! times the 65 lowest eigenpairs for each factorization kind, block size and tolerance,
//! then the geometry features with the eigenpairs from coarser meshes (the two-grid
//! path of `SpectrumOptions`), and reports how far the HKS channels and the
//! eigenvalues move from the exact pairs of the mesh itself.
//!
//! Run: `cargo run -p groundstation-core --example lanczos_probe -- logs/case1.field`
//! (fastest of three runs per setting; the machine is shared, so compare within a run).

use std::time::Instant;

use groundstation_core::eigen::{lowest_eigenpairs_on, EigenOptions};
use groundstation_core::factor::{FactorKind, MeshSystem};
use groundstation_core::features::{FeatureOptions, GeometryFeatures, SpectrumOptions};
use groundstation_core::fem::Operators;
use groundstation_core::field::Field;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args()
        .nth(1)
        .ok_or("usage: lanczos_probe FIELD")?;
    let field = Field::load(std::path::Path::new(&path))?;
    let mesh = field.mesh();
    let defaults = FeatureOptions::default().with_exact_spectrum();
    let reference = GeometryFeatures::compute(mesh, &defaults)?;
    let moved = |g: &GeometryFeatures| {
        let hks = g
            .hks()
            .iter()
            .zip(reference.hks())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        let lambda = g
            .eigenvalues()
            .iter()
            .zip(reference.eigenvalues())
            .skip(1)
            .map(|(a, b)| ((a - b) / b).abs())
            .fold(0.0, f64::max);
        format!("max |ΔHKS| {hks:.1e}, max relative Δλ {lambda:.1e}")
    };
    println!(
        "{} nodes; against the defaults {:?}",
        mesh.node_count(),
        defaults.eigen
    );
    for kind in [FactorKind::Simplicial, FactorKind::Supernodal] {
        let system = MeshSystem::from_operators(Operators::assemble(mesh), kind)?;
        for block_size in [4, 8] {
            for tolerance_rel in [1e-9, 1e-6] {
                let eigen = EigenOptions {
                    block_size,
                    tolerance_rel,
                    ..defaults.eigen
                };
                let mut best_ms = f64::INFINITY;
                for _ in 0..3 {
                    let t = Instant::now();
                    lowest_eigenpairs_on(&system, defaults.eigenpairs + 1, &eigen)?;
                    best_ms = best_ms.min(t.elapsed().as_secs_f64() * 1e3);
                }
                let opts = FeatureOptions { eigen, ..defaults };
                let g = GeometryFeatures::on_system(mesh, &system, &opts)?;
                println!(
                    "{kind:?} block {block_size} tolerance {tolerance_rel:e}: {best_ms:.1} ms, {}",
                    moved(&g)
                );
            }
        }
    }
    let system = MeshSystem::new(mesh)?;
    let time_features =
        |opts: &FeatureOptions| -> Result<(f64, GeometryFeatures), Box<dyn std::error::Error>> {
            let mut best_ms = f64::INFINITY;
            let mut last = None;
            for _ in 0..3 {
                let t = Instant::now();
                last = Some(GeometryFeatures::on_system(mesh, &system, opts)?);
                best_ms = best_ms.min(t.elapsed().as_secs_f64() * 1e3);
            }
            Ok((best_ms, last.ok_or("no run")?))
        };
    let (exact_ms, _) = time_features(&defaults)?;
    println!("geometry features, pairs on the mesh itself: {exact_ms:.1} ms");
    for per_wavelength in [6.0, 8.0, 10.0, 14.0] {
        for refine_steps in [0, 1] {
            let opts = FeatureOptions {
                spectrum: SpectrumOptions {
                    coarse_elements_per_wavelength: per_wavelength,
                    min_coarsening: 1.0,
                    refine_steps,
                    ..SpectrumOptions::default()
                },
                ..defaults
            };
            let (ms, g) = time_features(&opts)?;
            println!(
                "{per_wavelength} elements per wavelength, {refine_steps} refine steps \
                 ({:?}): {ms:.1} ms, {}",
                g.spectrum_source(),
                moved(&g)
            );
        }
    }
    Ok(())
}
