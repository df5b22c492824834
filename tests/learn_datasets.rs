//! Every family and split must generate: each geometry meshes, every goal lies in the
//! meshed part (its exact geodesic reaches every node, so targets are finite), and the
//! samples carry the full feature matrix; the files read back as written.

use groundstation::learn::{build_dataset, Dataset, DatasetOptions, Family, Split};

#[test]
fn every_family_and_split_generates_finite_samples() {
    let dir = tempfile::tempdir().expect("tmp");
    for family in [
        Family::Flight,
        Family::Rooms,
        Family::Square,
        Family::Disk,
        Family::Maze,
    ] {
        for split in [Split::Train, Split::Ood] {
            let out = dir.path().join(format!("{family}-{split}"));
            let summary = build_dataset(&DatasetOptions {
                family,
                split,
                out: Some(out.clone()),
                geometries: 2,
                goals_per_geometry: 2,
                max_edge_m: 0.15,
                ..DatasetOptions::default()
            })
            .unwrap_or_else(|e| panic!("{family}/{split}: {e}"));
            assert_eq!(summary.manifest.samples, 4, "{family}/{split}");
            let data = Dataset::load(&out).expect("load");
            assert_eq!(data.samples.len(), 4);
            for s in &data.samples {
                assert_eq!(s.feature_names.len(), 11, "{}", s.label);
                assert!(s.features.iter().all(|v| v.is_finite()), "{}", s.label);
                assert!(
                    s.target.iter().all(|v| v.is_finite() && *v >= 0.0),
                    "{}",
                    s.label
                );
                assert!(
                    s.target.iter().any(|v| *v > 0.5),
                    "{}: goal too close to all",
                    s.label
                );
            }
        }
    }
}
