//! The `streets` family: seeded crops of the Moving AI street maps become meshed rooms
//! with finite targets, every crop is recorded in the manifest, and the OOD split only
//! cuts from the held-out maps.
//!
//! Needs the maps in `../shared/data/street-maps` beside the package, or
//! `$GROUNDSTATION_STREET_MAPS`.

use groundstation::learn::{
    build_dataset, default_street_maps_dir, street_maps, Dataset, DatasetOptions, Family, Split,
};

fn tiny(split: Split, out: std::path::PathBuf) -> DatasetOptions {
    DatasetOptions {
        family: Family::Streets,
        split,
        out: Some(out),
        geometries: 2,
        goals_per_geometry: 2,
        max_edge_m: 0.15,
        ..DatasetOptions::default()
    }
}

#[test]
fn ood_street_maps_are_held_out_of_the_id_splits() {
    let id = street_maps(Split::Train);
    assert_eq!(id, street_maps(Split::Test));
    let ood = street_maps(Split::Ood);
    assert!(!ood.is_empty() && !id.is_empty());
    assert!(ood.iter().all(|m| !id.contains(m)), "{ood:?} vs {id:?}");
}

#[test]
fn a_tiny_streets_dataset_records_its_crops_and_has_finite_targets() {
    assert!(
        default_street_maps_dir().is_dir(),
        "street maps not found at {} (set GROUNDSTATION_STREET_MAPS)",
        default_street_maps_dir().display()
    );
    let dir = tempfile::tempdir().expect("tmp");
    for split in [Split::Train, Split::Ood] {
        let out = dir.path().join(format!("streets-{split}"));
        let summary = build_dataset(&tiny(split, out.clone()))
            .unwrap_or_else(|e| panic!("streets/{split}: {e}"));
        let m = &summary.manifest;
        assert_eq!(m.samples, 4, "{split}");
        assert_eq!(m.crops.len(), 2, "{split}: one crop per geometry");
        for (g, crop) in m.crops.iter().enumerate() {
            assert_eq!(crop.geometry, g);
            assert!(
                street_maps(split).contains(&crop.map.as_str()),
                "{split}: crop from {}",
                crop.map
            );
            assert!(crop.width > 0 && crop.cell_m > 0.0);
        }
        let data = Dataset::load(&out).expect("load");
        for s in &data.samples {
            assert!(s.rows() > 50, "{}: {} nodes", s.label, s.rows());
            assert!(s.features.iter().all(|v| v.is_finite()), "{}", s.label);
            assert!(
                s.target.iter().all(|v| v.is_finite() && *v >= 0.0),
                "{}",
                s.label
            );
        }
        // Seeded: the same options give the same manifest id (and so hit the cache).
        let again = build_dataset(&tiny(split, out)).expect("cached");
        assert!(again.cached);
        assert_eq!(again.manifest.crops, m.crops);
    }
}
