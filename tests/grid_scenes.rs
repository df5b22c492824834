//! Occupancy grids become scene files whose free space is exactly the goal's free cells.
//!
//! Tracing along cell edges is exact, so without simplification the free area must equal
//! the free cell count times the cell area, and the rings must be the staircase we can
//! draw by hand; simplification may move the boundary by at most half a cell, which bounds
//! the area change by half a cell per unit of boundary length. Real street maps must come
//! out as TOML with the keys of `scene-format.md`.

use std::path::PathBuf;

use geo::{Area, Polygon, Validation};
use groundstation::grid::{
    grid_polygons, scene_toml_from_grid, scene_toml_from_grid_with, GridSceneOptions,
    OccupancyGrid,
};

/// 7 × 6 cells: a blocked top-left cell, a 3 × 3 ring of blocked cells around a free pocket
/// (which must become blocked), and a blocked run at the bottom right.
const TINY: &str = "type octile\r\nheight 6\r\nwidth 7\r\nmap\r\n\
@......\r\n\
..@@@..\r\n\
..@.@..\r\n\
..@@@..\r\n\
.......\r\n\
....@@@\r\n";

const CELL_M: f64 = 0.5;

/// Rotates a ring so it starts at its smallest point, for order-independent comparison.
fn canonical(ring: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let start = (0..ring.len())
        .min_by(|&a, &b| ring[a].partial_cmp(&ring[b]).expect("finite"))
        .expect("non-empty ring");
    ring[start..].iter().chain(&ring[..start]).copied().collect()
}

fn scaled(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    points.iter().map(|p| [p[0] * CELL_M, p[1] * CELL_M]).collect()
}

#[test]
fn tiny_map_converts_to_the_hand_drawn_polygons() {
    let grid = OccupancyGrid::from_moving_ai_str(TINY, "tiny.map").expect("grid");
    // Goal in column 0, row 4 (the second row from the bottom).
    let goal = [0.25, 0.75];
    let exact = GridSceneOptions {
        simplify_tolerance_cells: 0.0,
        ..GridSceneOptions::default()
    };
    let polygons = grid_polygons(&grid, CELL_M, goal, &exact).expect("polygons");
    let arena = scaled(&[
        [0.0, 0.0],
        [4.0, 0.0],
        [4.0, 1.0],
        [7.0, 1.0],
        [7.0, 6.0],
        [1.0, 6.0],
        [1.0, 5.0],
        [0.0, 5.0],
    ]);
    assert_eq!(canonical(&polygons.arena), arena);
    assert_eq!(polygons.obstacles.len(), 1, "the pocket must merge into the ring");
    let hole = scaled(&[[2.0, 2.0], [5.0, 2.0], [5.0, 5.0], [2.0, 5.0]]);
    assert_eq!(canonical(&polygons.obstacles[0]), hole);
    // 42 cells − 1 − 8 (ring) − 1 (pocket) − 3 = 29 free cells.
    let area = polygons.to_polygon().unsigned_area();
    assert!((area - 29.0 * CELL_M * CELL_M).abs() < 1e-12, "area {area}");
    // Default simplification cuts each of the 12 corners through its edge midpoints (an
    // eighth of a cell of area each) and keeps the shape otherwise.
    let simplified = grid_polygons(&grid, CELL_M, goal, &GridSceneOptions::default())
        .expect("simplified")
        .to_polygon();
    assert!(simplified.is_valid());
    let change = (simplified.unsigned_area() - area).abs();
    assert!(change <= 12.0 / 8.0 * CELL_M * CELL_M + 1e-12, "area moved by {change}");
}

/// A diagonal staircase of blocked cells: simplification must cut it, exact tracing not.
fn staircase() -> OccupancyGrid {
    let n = 12;
    let blocked = (0..n * n).map(|i| (i % n) + (i / n) < n / 2).collect();
    OccupancyGrid::new(n, n, blocked).expect("grid")
}

#[test]
fn exact_tracing_keeps_the_free_area_and_simplification_stays_within_half_a_cell() {
    let grid = staircase();
    let goal = [11.5 * CELL_M, 0.5 * CELL_M];
    let exact = GridSceneOptions {
        simplify_tolerance_cells: 0.0,
        ..GridSceneOptions::default()
    };
    let polygon = grid_polygons(&grid, CELL_M, goal, &exact).expect("exact").to_polygon();
    let cell_area = CELL_M * CELL_M;
    assert!((polygon.unsigned_area() - grid.free_cells() as f64 * cell_area).abs() < 1e-12);
    let simplified: Polygon<f64> = grid_polygons(&grid, CELL_M, goal, &GridSceneOptions::default())
        .expect("simplified")
        .to_polygon();
    assert!(simplified.is_valid());
    assert!(simplified.exterior().0.len() < polygon.exterior().0.len(), "nothing simplified");
    let perimeter_cells = 4.0 * grid.width as f64;
    let bound = 0.5 * perimeter_cells * cell_area;
    let change = (simplified.unsigned_area() - polygon.unsigned_area()).abs();
    assert!(change <= bound, "area moved by {change} > {bound}");
}

#[test]
fn rejects_a_goal_in_a_blocked_cell_and_a_start_cut_off_from_it() {
    let grid = OccupancyGrid::from_moving_ai_str(TINY, "tiny.map").expect("grid");
    let e = scene_toml_from_grid(&grid, CELL_M, [0.25, 2.75], None, "tiny").expect_err("blocked");
    assert!(e.to_string().contains("goal") && e.to_string().contains("blocked"), "{e}");
    // The pocket at column 3, row 2 is free but enclosed.
    let e = scene_toml_from_grid(&grid, CELL_M, [0.25, 0.75], Some([1.75, 1.75]), "tiny")
        .expect_err("pocket");
    assert!(e.to_string().contains("start"), "{e}");
}

fn street_maps() -> Option<Vec<PathBuf>> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/street-maps");
    let Ok(entries) = std::fs::read_dir(&dir) else {
        eprintln!("skipping: no street maps at {}", dir.display());
        return None;
    };
    let mut maps: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "map"))
        .collect();
    maps.sort();
    Some(maps)
}

/// The free cell nearest the crop's centre in its largest 4-connected free component, and
/// the free cell of that component farthest from it, as scene points (metres).
fn goal_and_start(grid: &OccupancyGrid, cell_m: f64) -> ([f64; 2], [f64; 2]) {
    let (w, h) = (grid.width, grid.height);
    let mut label = vec![usize::MAX; w * h];
    let mut sizes = Vec::new();
    for seed in 0..w * h {
        if grid.blocked[seed] || label[seed] != usize::MAX {
            continue;
        }
        let id = sizes.len();
        let mut stack = vec![seed];
        label[seed] = id;
        let mut size = 0;
        while let Some(i) = stack.pop() {
            size += 1;
            let (c, r) = (i % w, i / w);
            let near = [
                (c > 0).then(|| i - 1),
                (c + 1 < w).then(|| i + 1),
                (r > 0).then(|| i - w),
                (r + 1 < h).then(|| i + w),
            ];
            for j in near.into_iter().flatten() {
                if !grid.blocked[j] && label[j] == usize::MAX {
                    label[j] = id;
                    stack.push(j);
                }
            }
        }
        sizes.push(size);
    }
    let biggest = (0..sizes.len()).max_by_key(|&i| sizes[i]).expect("a free cell");
    let point = |i: usize| {
        let (c, r) = (i % w, i / w);
        [(c as f64 + 0.5) * cell_m, ((h - r) as f64 - 0.5) * cell_m]
    };
    let centre = [w as f64 * cell_m / 2.0, h as f64 * cell_m / 2.0];
    let d = |p: [f64; 2]| (p[0] - centre[0]).hypot(p[1] - centre[1]);
    let cells: Vec<usize> = (0..w * h).filter(|&i| label[i] == biggest).collect();
    // Prefer cells whose 3 × 3 neighbourhood is free, so the goal is off the walls.
    let open = |i: usize| {
        let (c, r) = ((i % w) as i64, (i / w) as i64);
        (-1..=1).all(|dc| (-1..=1).all(|dr| !grid.is_blocked(c + dc, r + dr)))
    };
    let goal = cells
        .iter()
        .copied()
        .filter(|&i| open(i))
        .min_by(|&a, &b| d(point(a)).total_cmp(&d(point(b))))
        .expect("an open cell");
    let start = cells
        .iter()
        .copied()
        .filter(|&i| open(i))
        .max_by(|&a, &b| d(point(a)).total_cmp(&d(point(b))))
        .expect("an open cell");
    (point(goal), point(start))
}

#[test]
fn street_map_crops_convert_to_scene_toml() {
    let Some(maps) = street_maps() else {
        return;
    };
    assert!(!maps.is_empty(), "the street-map folder holds no .map files");
    let cell_m = 0.25;
    for path in maps {
        let grid = OccupancyGrid::load(&path).expect("map");
        let crop = grid.crop(grid.width / 2 - 32, grid.height / 2 - 32, 64, 64).expect("crop");
        let (goal, start) = goal_and_start(&crop, cell_m);
        let options = GridSceneOptions {
            description: Some(format!("64 × 64 crop of {}", path.display())),
            ..GridSceneOptions::default()
        };
        let text = scene_toml_from_grid_with(&crop, cell_m, goal, Some(start), "street", &options)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let value: toml::Table = text.parse().expect("valid TOML");
        let keys: Vec<&str> = value.keys().map(String::as_str).collect();
        for key in ["name", "arena", "goal", "flight"] {
            assert!(keys.contains(&key), "{}: missing {key} in {keys:?}", path.display());
        }
        let polygon = value["arena"]["polygon"].as_array().expect("arena.polygon");
        assert!(polygon.len() >= 3);
        let obstacles = value.get("obstacles").and_then(|o| o.as_array());
        for o in obstacles.into_iter().flatten() {
            assert_eq!(o["kind"].as_str(), Some("polygon"));
            assert!(o["points"].as_array().is_some_and(|p| p.len() >= 3));
        }
        let polygons = grid_polygons(&crop, cell_m, goal, &options).expect("polygons");
        assert!(polygons.to_polygon().is_valid(), "{}", path.display());
    }
}
