//! The `streets` family: seeded crops of the Moving AI street maps become meshed rooms
//! with finite targets, every crop is recorded in the manifest, and the OOD split only
//! cuts from the held-out maps.
//!
//! The tiny dataset is cut from synthetic city grids written under the real maps' file
//! names (blocks of buildings between streets, seeded), so the test needs nothing outside
//! the repository; the real maps go through the same code in `dataset build`.

use groundstation::learn::{build_dataset, street_maps, Dataset, DatasetOptions, Family, Split};

use rand::{Rng, SeedableRng};

/// Writes a Moving AI `.map` of `side` cells: a street grid of period `side / 16` (so a
/// crop, 1/8 of the side, spans two blocks at either resolution), streets 3/8 of a period
/// wide, some blocks split by alleys, some streets closed.
fn write_city(path: &std::path::Path, side: usize, seed: u64) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut free = vec![false; side * side];
    let block = side / 16;
    let width = block * 3 / 8;
    let street = |i: usize| i % block < width;
    for y in 0..side {
        for x in 0..side {
            free[y * side + x] = street(x) || street(y);
        }
    }
    for by in (0..side).step_by(block) {
        for bx in (0..side).step_by(block) {
            match rng.random_range(0..4) {
                0 => {
                    // An alley through the block.
                    let mid = by + (block + width) / 2;
                    for x in bx..(bx + block).min(side) {
                        for y in mid..(mid + width / 2).min(side) {
                            free[y * side + x] = true;
                        }
                    }
                }
                1 => {
                    // A closed street: the gap to the next block is built over.
                    for y in by..(by + width).min(side) {
                        for x in (bx + width)..(bx + block).min(side) {
                            free[y * side + x] = false;
                        }
                    }
                }
                _ => {}
            }
        }
    }
    let mut text = format!("type octile\nheight {side}\nwidth {side}\nmap\n");
    for row in free.chunks(side) {
        text.extend(row.iter().map(|&f| if f { '.' } else { '@' }));
        text.push('\n');
    }
    std::fs::write(path, text).expect("writes the map");
}

/// A directory with a synthetic city under every map name the family reads.
fn synthetic_maps(dir: &std::path::Path) -> std::path::PathBuf {
    let maps = dir.join("street-maps");
    std::fs::create_dir_all(&maps).expect("mkdir");
    for (i, name) in street_maps(Split::Train)
        .iter()
        .chain(street_maps(Split::Ood))
        .enumerate()
    {
        let side = if name.contains("_256") { 256 } else { 512 };
        write_city(&maps.join(name), side, i as u64);
    }
    maps
}

fn tiny(split: Split, out: std::path::PathBuf, maps: &std::path::Path) -> DatasetOptions {
    DatasetOptions {
        family: Family::Streets,
        split,
        out: Some(out),
        street_maps: Some(maps.to_path_buf()),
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
    let dir = tempfile::tempdir().expect("tmp");
    let maps = synthetic_maps(dir.path());
    for split in [Split::Train, Split::Ood] {
        let out = dir.path().join(format!("streets-{split}"));
        let summary = build_dataset(&tiny(split, out.clone(), &maps))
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
        let again = build_dataset(&tiny(split, out, &maps)).expect("cached");
        assert!(again.cached);
        assert_eq!(again.manifest.crops, m.crops);
    }
}
