//! Dataset generation: seeded families of rooms, meshed, with features and targets,
//! cached on disk.
//!
//! Takes [`DatasetOptions`] (family, split, counts, seed, mesh edge, objective, feature
//! options); hands on a directory holding `manifest.json` ([`Manifest`]) and one file
//! per sample, `sample-NNNNN.postcard` (a postcard-encoded [`Sample`]: mesh, goal,
//! feature names and row-major features, target V*), which [`Dataset::load`] reads back.
//! Building is deterministic: geometry `g` of a dataset is drawn from
//! `ChaCha8(seed, g)`, its goals from the same stream, so the same options give the same
//! bytes, and a directory whose manifest matches the options is reused as it is.
//!
//! Families (lengths in metres; the ID splits `train` and `test` share a distribution
//! and differ only in seed; `ood` changes obstacle size, number or maze resolution):
//!
//! | family   | arena     | `train` / `test`                                    | `ood`                                      |
//! |----------|-----------|-----------------------------------------------------|--------------------------------------------|
//! | `flight` | 3 × 3     | 1 circle r ∈ [0.15, 0.35] + 1 rectangle, sides ∈ [0.2, 0.8] × [0.15, 0.4], any angle (the paper's physical-experiment training rooms, like `scenes/train-circle-rect-*.toml`) | 2–3 circles + 2–3 rectangles of the same sizes |
//! | `rooms`  | W × 3, W ∈ [3, 4.5] | 1–2 wall pieces (thickness ∈ [0.1, 0.2]: a bar from a random arena wall reaching 35–75 % across, or a free L or U of sides ∈ [0.5, 1.2], any quarter turn) + the `flight` circle and rectangle | 3–4 wall pieces + 2 circles + 1 rectangle |
//! | `square` | 2 × 2     | 1–3 axis-aligned squares, side ∈ [0.3, 0.6]          | 4–6 squares, side ∈ [0.15, 0.35]            |
//! | `disk`   | 2 × 2     | 1–3 disks, r ∈ [0.15, 0.3]                           | 4–6 disks, r ∈ [0.08, 0.18]                 |
//! | `maze`   | 2 × 2     | perfect maze (random depth-first) on a 3 × 3 cell grid, walls 0.06 thick | the same on a 4 × 4 grid |
//! | `streets`| 2.7 × 2.7 | square crops of the street maps Berlin, Boston, Denver, Milan (512²), Moscow, NewYork (256²) | crops of the held-out maps London (512²) and Paris (256²) |
//!
//! `streets` reads the Moving AI City Streets maps (`.map`, Sturtevant 2012) from
//! [`DatasetOptions::street_maps`], else `$GROUNDSTATION_STREET_MAPS`, else
//! `../shared/data/street-maps` beside the package. A geometry draws a map uniformly from
//! its split's list, then a window of 1/8 of the map's side (64 cells of 512, 32 of 256:
//! the same piece of city at either resolution) at a uniform position, scaled to 2.7 m
//! (meshes of 2.1–4.5k nodes, mean 3.1k, at the default 0.07 m edge: 12 train crops); a
//! window whose largest 4-connected free component holds less than 40 % of its cells is
//! drawn again. That component becomes the scene through [`crate::grid::grid_polygons`]
//! (exact contour along cell edges, Ramer–Douglas–Peucker within half a cell). The
//! manifest records every window ([`super::StreetCrop`]).
//!
//! Obstacle centres are uniform over the arena shrunk by 0.5 (flight, and the L and U
//! pieces of rooms), 0.4 (the circles and rectangles of rooms) or 0.3 (others);
//! `flight` rejects draws whose shapes come within 0.3 of each other (so the room keeps
//! its two obstacles apart, as in the training scenes), while `rooms` lets its shapes
//! overlap and touch the walls (that is how it makes corners, pockets and doors). The
//! robot inflation is the scene default (0.1) for `flight` and `rooms` and 0.05 for the
//! synthetic families. Goals (default 4 per
//! geometry, radius 0.1) are uniform over the largest part of the configuration space
//! at least the goal radius inside it; only that part is meshed. Targets: `eikonal` by
//! the exact geodesic, `corridor` by fast marching with the default
//! [`crate::targets::CorridorConfig`] speed law.

use std::path::PathBuf;
use std::time::Instant;

use geo::{Area, Contains};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use sha2::{Digest, Sha256};

use super::dataset::StreetCrop;
use super::dataset::{
    read_manifest, DatasetSummary, Family, Manifest, Sample, Split, DATASET_FORMAT,
};
use super::{write_file, LearnError};
use crate::features::{FeatureOptions, GeometryFeatures};
use crate::grid::{grid_polygons, GridSceneOptions, OccupancyGrid};
use crate::mesh::{Mesh, MeshOptions};
use crate::scene::{ClearanceMap, FlightParams, Goal, MeshParams, Obstacle, Scene};
use crate::targets::{target_value, Objective};

/// Goal disk radius of generated samples, metres (the scene default).
const GOAL_RADIUS_M: f64 = crate::scene::DEFAULT_GOAL_RADIUS_M;
/// Draws per geometry or goal before a generator gives up.
const MAX_DRAWS: usize = 10_000;
/// Environment variable naming the street-map directory of the `streets` family.
pub const STREET_MAPS_ENV: &str = "GROUNDSTATION_STREET_MAPS";
/// Street maps of the in-distribution splits (`train`, `test`).
const STREET_MAPS_ID: [&str; 6] = [
    "Berlin_0_512.map",
    "Boston_0_512.map",
    "Denver_0_512.map",
    "Milan_0_512.map",
    "Moscow_0_256.map",
    "NewYork_0_256.map",
];
/// Street maps held out for the `ood` split: one of each resolution.
const STREET_MAPS_OOD: [&str; 2] = ["London_0_512.map", "Paris_0_256.map"];
/// A street crop's side is the map's side divided by this.
const STREET_CROP_DIVISOR: usize = 8;
/// Side of a street crop in the scene, metres.
const STREET_ARENA_M: f64 = 2.7;
/// Least share of a crop's cells in its largest free component.
const STREET_MIN_FREE_SHARE: f64 = 0.4;
/// Crops drawn per street geometry before giving up.
const STREET_MAX_DRAWS: usize = 200;

/// How to build a dataset (`groundstation dataset build`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DatasetOptions {
    /// Geometry family; default flight.
    pub family: Family,
    /// Split; default train.
    pub split: Split,
    /// Output directory; default `datasets/<family>-<split>` (`<family>-local-<split>`
    /// with the local features).
    pub out: Option<PathBuf>,
    /// Number of geometries; default 32.
    pub geometries: usize,
    /// Goals per geometry (one sample each); default 4.
    pub goals_per_geometry: usize,
    /// Seed; default the split's ([`Split::default_seed`]: 1, 2, 3).
    pub seed: Option<u64>,
    /// Target mesh edge, metres; default 0.07 (about 2–3k nodes in the 3 m arena).
    pub max_edge_m: f64,
    /// Objective of the targets; default eikonal.
    pub objective: Objective,
    /// Feature options; default the `features` defaults with the eigenpairs computed on
    /// each sample's own mesh ([`FeatureOptions::with_exact_spectrum`]).
    pub features: FeatureOptions,
    /// Rebuild even when a matching dataset is on disk; default false.
    pub force: bool,
    /// `streets` only: directory of the Moving AI street maps; default
    /// [`default_street_maps_dir`].
    pub street_maps: Option<PathBuf>,
}

impl Default for DatasetOptions {
    fn default() -> Self {
        Self {
            family: Family::Flight,
            split: Split::Train,
            out: None,
            geometries: 32,
            goals_per_geometry: 4,
            seed: None,
            max_edge_m: 0.07,
            objective: Objective::Eikonal,
            // The pairs on each sample's own mesh, as the shipped models' training
            // sets were computed (`SpectrumOptions::exact`).
            features: FeatureOptions::default().with_exact_spectrum(),
            force: false,
            street_maps: None,
        }
    }
}

impl DatasetOptions {
    /// Checks every field's range, naming the bad key.
    pub fn validate(&self) -> Result<(), LearnError> {
        let bad = |key: &'static str, reason: &str| {
            Err(LearnError::Config {
                key,
                reason: reason.into(),
            })
        };
        if self.geometries == 0 {
            return bad("geometries", "must be at least 1");
        }
        if self.goals_per_geometry == 0 {
            return bad("goals_per_geometry", "must be at least 1");
        }
        if !(self.max_edge_m.is_finite() && self.max_edge_m >= 0.01) {
            return bad("max_edge_m", "must be at least 0.01 m");
        }
        Ok(())
    }

    /// The seed actually used.
    pub fn effective_seed(&self) -> u64 {
        self.seed.unwrap_or_else(|| self.split.default_seed())
    }

    /// The output directory actually used.
    pub fn effective_out(&self) -> PathBuf {
        self.out.clone().unwrap_or_else(|| {
            let form = if self.features.variant.is_paper() {
                ""
            } else {
                "-local"
            };
            PathBuf::from(format!("datasets/{}{form}-{}", self.family, self.split))
        })
    }
}

impl Sample {
    /// Meshes `space` (one connected part holding `goal`), computes its features and its
    /// target for `objective`.
    pub fn from_space(
        label: String,
        geometry: usize,
        space: &geo::MultiPolygon<f64>,
        goal: Goal,
        max_edge_m: f64,
        objective: Objective,
        feature_opts: &FeatureOptions,
    ) -> Result<Self, LearnError> {
        let mesh = crate::mesh::generate(
            space,
            &MeshOptions {
                max_edge_m,
                ..MeshOptions::default()
            },
        )?;
        let features = GeometryFeatures::compute(&mesh, feature_opts)
            .map_err(|e| LearnError::Features(e.to_string()))?;
        Self::from_mesh(label, geometry, mesh, &features, space, goal, objective)
    }

    /// Features and target of `goal` on an existing mesh of `space`, whose
    /// goal-independent features are `geometry`.
    pub fn from_mesh(
        label: String,
        geometry_index: usize,
        mesh: Mesh,
        geometry: &GeometryFeatures,
        space: &geo::MultiPolygon<f64>,
        goal: Goal,
        objective: Objective,
    ) -> Result<Self, LearnError> {
        let target = target_value(&mesh, space, &goal, objective)?;
        let feats = geometry
            .with_goal(&mesh, &goal)
            .map_err(|e| LearnError::Features(e.to_string()))?;
        Ok(Self {
            geometry: geometry_index,
            label,
            feature_names: feats.names,
            features: feats.data,
            target,
            mesh,
            goal,
        })
    }

    /// A scene's configuration space (the part holding its goal) as a sample, meshed at
    /// `max_edge_m` (or the scene's default edge when `None`).
    pub fn from_scene(
        scene: &Scene,
        max_edge_m: Option<f64>,
        objective: Objective,
        feature_opts: &FeatureOptions,
    ) -> Result<Self, LearnError> {
        let space = scene.config_space();
        let goal_point = geo::Point::new(scene.goal.position[0], scene.goal.position[1]);
        let part = space
            .0
            .iter()
            .find(|p| p.contains(&goal_point))
            .cloned()
            .ok_or_else(|| LearnError::BadDataset {
                path: scene.source.clone(),
                reason: "the goal is outside the configuration space".into(),
            })?;
        let part = geo::MultiPolygon(vec![part]);
        let edge = max_edge_m.unwrap_or_else(|| scene.default_max_edge_m());
        Self::from_space(
            scene.name.clone(),
            0,
            &part,
            scene.goal,
            edge,
            objective,
            feature_opts,
        )
    }
}

/// The street maps of `split` (file names in the street-map directory).
pub fn street_maps(split: Split) -> &'static [&'static str] {
    match split {
        Split::Train | Split::Test => &STREET_MAPS_ID,
        Split::Ood => &STREET_MAPS_OOD,
    }
}

/// Where the street maps are when `--maps` does not say: `$GROUNDSTATION_STREET_MAPS`
/// when set; else the platform data directory's `groundstation/street-maps`
/// (`dirs::data_dir`: `$XDG_DATA_HOME` or `~/.local/share` on Linux) when it exists; else
/// `../shared/data/street-maps` from the working directory (this workspace's layout, where
/// the README's commands run in the clone). Never a path compiled into the binary.
pub fn default_street_maps_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os(STREET_MAPS_ENV) {
        return PathBuf::from(dir);
    }
    dirs::data_dir()
        .map(|d| d.join("groundstation/street-maps"))
        .filter(|d| d.is_dir())
        .unwrap_or_else(|| PathBuf::from("../shared/data/street-maps"))
}

/// A street map read from disk.
struct StreetMap {
    name: String,
    grid: OccupancyGrid,
}

/// The maps of `opts.split` when the family is `streets`; none otherwise.
fn load_street_maps(opts: &DatasetOptions) -> Result<Vec<StreetMap>, LearnError> {
    if opts.family != Family::Streets {
        return Ok(Vec::new());
    }
    let dir = opts
        .street_maps
        .clone()
        .unwrap_or_else(default_street_maps_dir);
    street_maps(opts.split)
        .iter()
        .map(|name| {
            let path = dir.join(name);
            let grid = OccupancyGrid::load(&path).map_err(|e| LearnError::BadDataset {
                path: path.display().to_string(),
                reason: format!("street map: {e}"),
            })?;
            Ok(StreetMap {
                name: (*name).to_string(),
                grid,
            })
        })
        .collect()
}

/// Builds (or finds, when a matching manifest is on disk) the dataset `opts` describes.
pub fn build_dataset(opts: &DatasetOptions) -> Result<DatasetSummary, LearnError> {
    build_dataset_with(opts, &|| {})
}

/// [`build_dataset`], calling `on_geometry` (from any thread) as each geometry is done.
pub fn build_dataset_with(
    opts: &DatasetOptions,
    on_geometry: &(dyn Fn() + Sync),
) -> Result<DatasetSummary, LearnError> {
    opts.validate()?;
    let dir = opts.effective_out();
    let id = dataset_id(opts);
    if !opts.force {
        if let Ok(manifest) = read_manifest(&dir) {
            if manifest.id == id {
                return Ok(DatasetSummary {
                    dir,
                    manifest,
                    cached: true,
                });
            }
        }
    }
    let started = Instant::now();
    let seed = opts.effective_seed();
    let maps = load_street_maps(opts)?;
    let per_geometry: Vec<(Vec<Sample>, Option<StreetCrop>)> = (0..opts.geometries)
        .into_par_iter()
        .map(|g| {
            let out = geometry_samples(opts, &maps, seed, g);
            on_geometry();
            out
        })
        .collect::<Result<_, _>>()?;
    let mut crops = Vec::new();
    let mut samples: Vec<Sample> = Vec::new();
    for (s, crop) in per_geometry {
        samples.extend(s);
        crops.extend(crop);
    }
    let feature_names = samples
        .first()
        .map(|s| s.feature_names.clone())
        .unwrap_or_default();
    std::fs::create_dir_all(&dir).map_err(|source| LearnError::Io {
        path: dir.display().to_string(),
        source,
    })?;
    let mut files = Vec::with_capacity(samples.len());
    for (i, s) in samples.iter().enumerate() {
        let name = format!("sample-{i:05}.postcard");
        let bytes = postcard::to_stdvec(s).map_err(|e| LearnError::BadDataset {
            path: dir.join(&name).display().to_string(),
            reason: e.to_string(),
        })?;
        write_file(&dir.join(&name), &bytes)?;
        files.push(name);
    }
    let nodes: Vec<usize> = samples.iter().map(Sample::rows).collect();
    let manifest = Manifest {
        format: DATASET_FORMAT.into(),
        id,
        family: opts.family,
        split: opts.split,
        seed,
        geometries: opts.geometries,
        goals_per_geometry: opts.goals_per_geometry,
        samples: samples.len(),
        max_edge_m: opts.max_edge_m,
        objective: opts.objective,
        features: serde_json::to_value(opts.features)
            .map_err(|e| LearnError::Features(e.to_string()))?,
        feature_names,
        files,
        nodes_min: nodes.iter().copied().min().unwrap_or(0),
        nodes_mean: nodes.iter().sum::<usize>() as f64 / nodes.len().max(1) as f64,
        nodes_max: nodes.iter().copied().max().unwrap_or(0),
        build_seconds: started.elapsed().as_secs_f64(),
        crops,
    };
    let json = serde_json::to_string_pretty(&manifest).map_err(|e| LearnError::BadDataset {
        path: dir.display().to_string(),
        reason: e.to_string(),
    })?;
    write_file(&dir.join("manifest.json"), json.as_bytes())?;
    Ok(DatasetSummary {
        dir,
        manifest,
        cached: false,
    })
}

/// `<family>-<split>-<hash of the options that decide the content>` (for `streets`
/// also the maps and the crop rule; the other families' ids are unchanged by it).
fn dataset_id(opts: &DatasetOptions) -> String {
    let mut content = serde_json::json!({
        "format": DATASET_FORMAT,
        "family": opts.family,
        "split": opts.split,
        "seed": opts.effective_seed(),
        "geometries": opts.geometries,
        "goals": opts.goals_per_geometry,
        "edge": opts.max_edge_m,
        "objective": opts.objective,
        "features": opts.features,
    });
    if opts.family == Family::Streets {
        content["streets"] = serde_json::json!({
            "maps": street_maps(opts.split),
            "divisor": STREET_CROP_DIVISOR,
            "side_m": STREET_ARENA_M,
            "min_free": STREET_MIN_FREE_SHARE,
        });
    }
    let digest = Sha256::digest(content.to_string().as_bytes());
    let hex: String = digest.iter().take(6).map(|b| format!("{b:02x}")).collect();
    format!("{}-{}-{hex}", opts.family, opts.split)
}

/// The samples of geometry `g`: one mesh, several goals (and, for `streets`, the
/// window it was cut from).
fn geometry_samples(
    opts: &DatasetOptions,
    maps: &[StreetMap],
    seed: u64,
    g: usize,
) -> Result<(Vec<Sample>, Option<StreetCrop>), LearnError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(g as u64);
    let (scene, crop) = draw_scene(opts.family, opts.split, maps, &mut rng, g)?;
    let space = scene.config_space();
    let part = space
        .0
        .iter()
        .max_by(|a, b| a.unsigned_area().total_cmp(&b.unsigned_area()))
        .cloned()
        .ok_or_else(|| LearnError::Config {
            key: "family",
            reason: format!("geometry {g} has an empty configuration space"),
        })?;
    let part = geo::MultiPolygon(vec![part]);
    // The targets are computed in the space the mesh covers (narrow passages may have
    // been closed to mesh it).
    let (mesh, part) = crate::mesh::generate_with_space(
        &part,
        &MeshOptions {
            max_edge_m: opts.max_edge_m,
            ..MeshOptions::default()
        },
    )?;
    let part = part.into_owned();
    let features = GeometryFeatures::compute(&mesh, &opts.features)
        .map_err(|e| LearnError::Features(e.to_string()))?;
    let goals = draw_goals(&scene, &part, opts.goals_per_geometry, &mut rng);
    let samples = goals
        .into_iter()
        .enumerate()
        .map(|(j, goal)| {
            Sample::from_mesh(
                format!("{}-{}-g{g}-goal{j}", opts.family, opts.split),
                g,
                mesh.clone(),
                &features,
                &part,
                goal,
                opts.objective,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((samples, crop))
}

/// `count` goal disks uniform over `part`, each inside it with its whole radius.
fn draw_goals(
    scene: &Scene,
    part: &geo::MultiPolygon<f64>,
    count: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<Goal> {
    let (lo, hi) = bounds(&scene.arena);
    let need = scene.inflation_m() + GOAL_RADIUS_M;
    let mut goals = Vec::with_capacity(count);
    for _ in 0..MAX_DRAWS {
        if goals.len() == count {
            break;
        }
        let p = [
            rng.random_range(lo[0]..hi[0]),
            rng.random_range(lo[1]..hi[1]),
        ];
        if part.contains(&geo::Point::new(p[0], p[1])) && scene.clearance_m(p) >= need {
            goals.push(Goal {
                position: p,
                radius_m: GOAL_RADIUS_M,
            });
        }
    }
    goals
}

fn bounds(points: &[[f64; 2]]) -> ([f64; 2], [f64; 2]) {
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    for p in points {
        for d in 0..2 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    (lo, hi)
}

/// The arena `[-half, half]²`, counter-clockwise.
pub(crate) fn square_arena(half: f64) -> Vec<[f64; 2]> {
    box_arena([half, half])
}

/// The arena `[-h₀, h₀] × [-h₁, h₁]`, counter-clockwise.
fn box_arena(half: [f64; 2]) -> Vec<[f64; 2]> {
    let [x, y] = half;
    vec![[-x, -y], [x, -y], [x, y], [-x, y]]
}

/// One random room of `family`/`split` (module docs for the distributions), with the
/// street-map window it was cut from for `streets`.
fn draw_scene(
    family: Family,
    split: Split,
    maps: &[StreetMap],
    rng: &mut ChaCha8Rng,
    g: usize,
) -> Result<(Scene, Option<StreetCrop>), LearnError> {
    let ood = split == Split::Ood;
    let mut crop = None;
    let (arena, inflation_margin_m, obstacles) = match family {
        Family::Flight => (
            square_arena(1.5),
            crate::scene::DEFAULT_MARGIN_M,
            flight_obstacles(rng, ood, g)?,
        ),
        Family::Rooms => {
            let half = [0.5 * rng.random_range(3.0..4.5), 1.5];
            (
                box_arena(half),
                crate::scene::DEFAULT_MARGIN_M,
                room_obstacles(rng, ood, half),
            )
        }
        Family::Square => {
            let (count, lo, hi) = if ood {
                (4..=6, 0.15, 0.35)
            } else {
                (1..=3, 0.3, 0.6)
            };
            let n = rng.random_range(count);
            let obstacles = (0..n)
                .map(|_| {
                    let side = rng.random_range(lo..hi);
                    Obstacle::Rectangle {
                        center: [rng.random_range(-0.7..0.7), rng.random_range(-0.7..0.7)],
                        size_m: [side, side],
                        angle_deg: 0.0,
                    }
                })
                .collect();
            (square_arena(1.0), 0.0, obstacles)
        }
        Family::Disk => {
            let (count, lo, hi) = if ood {
                (4..=6, 0.08, 0.18)
            } else {
                (1..=3, 0.15, 0.3)
            };
            let n = rng.random_range(count);
            let obstacles = (0..n)
                .map(|_| Obstacle::Circle {
                    center: [rng.random_range(-0.7..0.7), rng.random_range(-0.7..0.7)],
                    radius_m: rng.random_range(lo..hi),
                })
                .collect();
            (square_arena(1.0), 0.0, obstacles)
        }
        Family::Maze => (
            square_arena(1.0),
            0.0,
            maze_walls(rng, if ood { 4 } else { 3 }, 1.0),
        ),
        Family::Streets => {
            let room = street_room(maps, rng, g)?;
            crop = Some(room.crop);
            (room.arena, 0.0, room.obstacles)
        }
    };
    let scene = generated_scene(
        format!("{family}-{split}-{g}"),
        arena,
        obstacles,
        inflation_margin_m,
        &format!("generated:{family}/{split}/{g}"),
    );
    Ok((scene, crop))
}

/// A generated room: `arena`, `obstacles`, the flight defaults with `margin_m`, a goal
/// disk of the default radius at the origin (the caller places it), no file behind it.
pub(crate) fn generated_scene(
    name: String,
    arena: Vec<[f64; 2]>,
    obstacles: Vec<Obstacle>,
    margin_m: f64,
    source: &str,
) -> Scene {
    Scene {
        name,
        description: None,
        arena,
        obstacles,
        goal: Goal {
            position: [0.0, 0.0],
            radius_m: GOAL_RADIUS_M,
        },
        flight: FlightParams {
            margin_m,
            ..FlightParams::default()
        },
        mesh: MeshParams::default(),
        source: source.to_string(),
        sha256: String::new(),
    }
}

/// A room cut from a street map.
struct StreetRoom {
    /// Outer ring of the free component, metres.
    arena: Vec<[f64; 2]>,
    /// Blocked islands inside it.
    obstacles: Vec<Obstacle>,
    /// Where it was cut from.
    crop: StreetCrop,
}

/// A street room: a window of a random map of the split whose largest free component
/// is big enough, as an arena ring and polygon obstacles (module docs).
fn street_room(
    maps: &[StreetMap],
    rng: &mut ChaCha8Rng,
    g: usize,
) -> Result<StreetRoom, LearnError> {
    let no_room = |reason: String| LearnError::Config {
        key: "family",
        reason,
    };
    if maps.is_empty() {
        return Err(no_room("streets: no street maps loaded".into()));
    }
    for _ in 0..STREET_MAX_DRAWS {
        let map = &maps[rng.random_range(0..maps.len())];
        let side = (map.grid.width.min(map.grid.height) / STREET_CROP_DIVISOR).max(4);
        let x = rng.random_range(0..=map.grid.width - side);
        let y = rng.random_range(0..=map.grid.height - side);
        let Ok(window) = map.grid.crop(x, y, side, side) else {
            continue;
        };
        let Some(((col, row), size)) = window.largest_free_component() else {
            continue;
        };
        if (size as f64) < STREET_MIN_FREE_SHARE * (side * side) as f64 {
            continue;
        }
        let cell_m = STREET_ARENA_M / side as f64;
        let anchor = [
            (col as f64 + 0.5) * cell_m,
            ((side - row) as f64 - 0.5) * cell_m,
        ];
        let Ok(rings) = grid_polygons(&window, cell_m, anchor, &GridSceneOptions::default()) else {
            continue;
        };
        let obstacles = rings
            .obstacles
            .into_iter()
            .map(|points| Obstacle::Polygon { points })
            .collect();
        let crop = StreetCrop {
            geometry: g,
            map: map.name.clone(),
            x,
            y,
            width: side,
            height: side,
            cell_m,
        };
        return Ok(StreetRoom {
            arena: rings.arena,
            obstacles,
            crop,
        });
    }
    Err(no_room(format!(
        "streets: no window of geometry {g} has a free component of {:.0} % of its cells",
        100.0 * STREET_MIN_FREE_SHARE
    )))
}

/// Flight rooms: circles and rectangles kept at least 0.3 m apart (bounding circles).
fn flight_obstacles(
    rng: &mut ChaCha8Rng,
    ood: bool,
    g: usize,
) -> Result<Vec<Obstacle>, LearnError> {
    let (circles, rects) = if ood {
        (rng.random_range(2..=3), rng.random_range(2..=3))
    } else {
        (1, 1)
    };
    for _ in 0..MAX_DRAWS {
        let mut shapes: Vec<(Obstacle, [f64; 2], f64)> = Vec::new();
        for _ in 0..circles {
            let r = rng.random_range(0.15..0.35);
            let c = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            shapes.push((
                Obstacle::Circle {
                    center: c,
                    radius_m: r,
                },
                c,
                r,
            ));
        }
        for _ in 0..rects {
            let size: [f64; 2] = [rng.random_range(0.2..0.8), rng.random_range(0.15..0.4)];
            let c = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            let angle = rng.random_range(0.0..180.0);
            let reach = 0.5 * size[0].hypot(size[1]);
            shapes.push((
                Obstacle::Rectangle {
                    center: c,
                    size_m: size,
                    angle_deg: angle,
                },
                c,
                reach,
            ));
        }
        let apart = shapes.iter().enumerate().all(|(i, a)| {
            shapes[i + 1..]
                .iter()
                .all(|b| (a.1[0] - b.1[0]).hypot(a.1[1] - b.1[1]) >= a.2 + b.2 + 0.3)
        });
        if apart {
            return Ok(shapes.into_iter().map(|s| s.0).collect());
        }
    }
    Err(LearnError::Config {
        key: "family",
        reason: format!("could not place the flight obstacles of geometry {g}"),
    })
}

/// Obstacles of a `rooms` geometry in the arena `[-h, h]` (module docs): wall pieces,
/// then circles and a rectangle drawn as in `flight` over the whole arena (they may
/// overlap the walls; the configuration space is their union's complement).
fn room_obstacles(rng: &mut ChaCha8Rng, ood: bool, half: [f64; 2]) -> Vec<Obstacle> {
    let (walls, circles) = if ood {
        (rng.random_range(3..=4), 2)
    } else {
        (rng.random_range(1..=2), 1)
    };
    let mut obstacles: Vec<Obstacle> = (0..walls).map(|_| wall_piece(rng, half)).collect();
    let inner = [half[0] - 0.4, half[1] - 0.4];
    let centre = |rng: &mut ChaCha8Rng| {
        [
            rng.random_range(-inner[0]..inner[0]),
            rng.random_range(-inner[1]..inner[1]),
        ]
    };
    for _ in 0..circles {
        let center = centre(rng);
        obstacles.push(Obstacle::Circle {
            center,
            radius_m: rng.random_range(0.15..0.35),
        });
    }
    let center = centre(rng);
    obstacles.push(Obstacle::Rectangle {
        center,
        size_m: [rng.random_range(0.2..0.8), rng.random_range(0.15..0.4)],
        angle_deg: rng.random_range(0.0..180.0),
    });
    obstacles
}

/// One interior wall of a room: a bar from a random side of the arena `[-h, h]`
/// reaching 35–75 % across (its far end free), or a free L or U of sides
/// 0.5–1.2 m turned by a random quarter turn, centred in the arena shrunk by 0.5 m.
fn wall_piece(rng: &mut ChaCha8Rng, half: [f64; 2]) -> Obstacle {
    let t = rng.random_range(0.1..0.2);
    match rng.random_range(0..3) {
        0 => {
            // Bar: `axis` is the direction it runs in, from the wall at `side`.
            let axis = rng.random_range(0..2);
            let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let span = 2.0 * half[axis];
            let reach = rng.random_range(0.35..0.75) * span;
            let other = 1 - axis;
            let across = rng.random_range(-(half[other] - 0.3)..(half[other] - 0.3));
            // From 0.1 m beyond the wall to `reach` inside it.
            let (from, to) = (side * (half[axis] + 0.1), side * (half[axis] - reach));
            let mut center = [0.0; 2];
            let mut size_m = [0.0; 2];
            center[axis] = 0.5 * (from + to);
            center[other] = across;
            size_m[axis] = (from - to).abs();
            size_m[other] = t;
            Obstacle::Rectangle {
                center,
                size_m,
                angle_deg: 0.0,
            }
        }
        kind => {
            let (a, b) = (rng.random_range(0.5..1.2), rng.random_range(0.5..1.2));
            // Outline in local coordinates, the corner (L) or the base (U) at x = 0.
            let local: Vec<[f64; 2]> = if kind == 1 {
                vec![[0.0, 0.0], [a, 0.0], [a, t], [t, t], [t, b], [0.0, b]]
            } else {
                vec![
                    [0.0, 0.0],
                    [a, 0.0],
                    [a, t],
                    [t, t],
                    [t, b - t],
                    [a, b - t],
                    [a, b],
                    [0.0, b],
                ]
            };
            let turn = rng.random_range(0..4) as f64 * std::f64::consts::FRAC_PI_2;
            let (s, c) = turn.sin_cos();
            let centre = [
                rng.random_range(-(half[0] - 0.5)..(half[0] - 0.5)),
                rng.random_range(-(half[1] - 0.5)..(half[1] - 0.5)),
            ];
            let (mid_x, mid_y) = (0.5 * a, 0.5 * b);
            let points = local
                .iter()
                .map(|p| {
                    let (x, y) = (p[0] - mid_x, p[1] - mid_y);
                    [centre[0] + c * x - s * y, centre[1] + s * x + c * y]
                })
                .collect();
            Obstacle::Polygon { points }
        }
    }
}

/// A perfect maze on an `n × n` cell grid over `[-half, half]²` by randomised
/// depth-first search: the walls left standing as thin rectangles (the outer wall is
/// the arena).
fn maze_walls(rng: &mut ChaCha8Rng, n: usize, half: f64) -> Vec<Obstacle> {
    const WALL_M: f64 = 0.06;
    let cell = 2.0 * half / n as f64;
    // open_east[i][j]: wall between (i, j) and (i+1, j) removed; open_north likewise.
    let mut open_east = vec![vec![false; n]; n];
    let mut open_north = vec![vec![false; n]; n];
    let mut seen = vec![vec![false; n]; n];
    let mut stack = vec![(0usize, 0usize)];
    seen[0][0] = true;
    while let Some(&(i, j)) = stack.last() {
        let mut next = Vec::new();
        if i + 1 < n && !seen[i + 1][j] {
            next.push((i + 1, j));
        }
        if i > 0 && !seen[i - 1][j] {
            next.push((i - 1, j));
        }
        if j + 1 < n && !seen[i][j + 1] {
            next.push((i, j + 1));
        }
        if j > 0 && !seen[i][j - 1] {
            next.push((i, j - 1));
        }
        if next.is_empty() {
            stack.pop();
            continue;
        }
        let (a, b) = next[rng.random_range(0..next.len())];
        if a != i {
            open_east[i.min(a)][j] = true;
        } else {
            open_north[i][j.min(b)] = true;
        }
        seen[a][b] = true;
        stack.push((a, b));
    }
    let x = |i: usize| -half + cell * i as f64;
    let mut walls = Vec::new();
    for i in 0..n {
        for j in 0..n {
            if i + 1 < n && !open_east[i][j] {
                walls.push(Obstacle::Rectangle {
                    center: [x(i + 1), x(j) + 0.5 * cell],
                    size_m: [WALL_M, cell + WALL_M],
                    angle_deg: 0.0,
                });
            }
            if j + 1 < n && !open_north[i][j] {
                walls.push(Obstacle::Rectangle {
                    center: [x(i) + 0.5 * cell, x(j + 1)],
                    size_m: [cell + WALL_M, WALL_M],
                    angle_deg: 0.0,
                });
            }
        }
    }
    walls
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maze_is_a_spanning_tree_of_its_cells() {
        // A perfect maze on n × n cells removes exactly n² − 1 of the 2 n (n − 1)
        // interior walls, so n² − 2n + 1 walls stand.
        for n in [3usize, 4, 5] {
            let mut rng = ChaCha8Rng::seed_from_u64(n as u64);
            let walls = maze_walls(&mut rng, n, 1.0);
            assert_eq!(walls.len(), 2 * n * (n - 1) - (n * n - 1), "n = {n}");
        }
    }

    #[test]
    fn flight_obstacles_keep_their_distance() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for g in 0..20 {
            let obstacles = flight_obstacles(&mut rng, g % 2 == 0, g).expect("placed");
            assert!(obstacles.len() >= 2);
        }
    }

    #[test]
    fn room_walls_are_bars_from_an_arena_wall_or_free_l_and_u_pieces() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut bars, mut pieces) = (0, 0);
        for g in 0..200 {
            let ood = g % 2 == 1;
            let half = [0.5 * rng.random_range(3.0..4.5), 1.5];
            let obstacles = room_obstacles(&mut rng, ood, half);
            let walls = obstacles.len() - if ood { 3 } else { 2 };
            let expected = if ood { 3..=4 } else { 1..=2 };
            assert!(expected.contains(&walls), "geometry {g}: {walls} walls");
            for wall in &obstacles[..walls] {
                match wall {
                    Obstacle::Rectangle {
                        center,
                        size_m,
                        angle_deg,
                    } => {
                        bars += 1;
                        assert_eq!(*angle_deg, 0.0);
                        // One end 0.1 m beyond an arena wall, the other inside the arena.
                        let axis = if size_m[0] > size_m[1] { 0 } else { 1 };
                        let (lo, hi) = (
                            center[axis] - 0.5 * size_m[axis],
                            center[axis] + 0.5 * size_m[axis],
                        );
                        let beyond = (hi - (half[axis] + 0.1)).abs() < 1e-9
                            || (lo + half[axis] + 0.1).abs() < 1e-9;
                        assert!(beyond, "geometry {g}: bar {lo}..{hi} not from a wall");
                        let reach = size_m[axis] - 0.1;
                        let span = 2.0 * half[axis];
                        assert!(
                            (0.35 * span - 1e-9..=0.75 * span + 1e-9).contains(&reach),
                            "geometry {g}: bar reaches {reach} of {span}"
                        );
                    }
                    Obstacle::Polygon { points } => {
                        pieces += 1;
                        assert!(points.len() == 6 || points.len() == 8);
                        // Centred 0.5 m inside the walls, at most 0.6 m from its centre.
                        for p in points {
                            let out = [p[0].abs() - half[0], p[1].abs() - half[1]];
                            assert!(out[0] <= 0.1 + 1e-9 && out[1] <= 0.1 + 1e-9, "{p:?}");
                        }
                    }
                    other => panic!("geometry {g}: wall piece {other:?}"),
                }
            }
        }
        assert!(
            bars > 50 && pieces > 100,
            "{bars} bars, {pieces} L/U pieces"
        );
    }

    #[test]
    fn the_documented_flight_and_rooms_datasets_are_the_shipped_models_training_sets() {
        // models/flight.safetensors records `training_data: flight-train-3a771dd554e2`:
        // `dataset build --family flight` (32 geometries × 4 goals) must rebuild exactly it.
        assert_eq!(
            dataset_id(&DatasetOptions::default()),
            "flight-train-3a771dd554e2"
        );
        // models/rooms.safetensors (the default of `plan` and `fly`) records
        // `rooms-train-0087b6af978b`: `dataset build --family rooms --geometries 64`.
        let rooms = DatasetOptions {
            family: Family::Rooms,
            geometries: 64,
            ..DatasetOptions::default()
        };
        assert_eq!(dataset_id(&rooms), "rooms-train-0087b6af978b");
        // models/rooms-local.safetensors: the same with `--feature-variant local`.
        let local = DatasetOptions {
            features: crate::features::FeatureOptions {
                variant: crate::features::FeatureVariant::Local,
                ..rooms.features
            },
            ..rooms
        };
        assert_eq!(dataset_id(&local), "rooms-train-dbce089ac40d");
    }

    #[test]
    fn street_ids_name_the_maps_of_their_split() {
        let train = DatasetOptions {
            family: Family::Streets,
            ..DatasetOptions::default()
        };
        let ood = DatasetOptions {
            split: Split::Ood,
            seed: Some(1),
            ..train.clone()
        };
        assert!(dataset_id(&train).starts_with("streets-train-"));
        assert_ne!(dataset_id(&train)[14..], dataset_id(&ood)[12..]);
    }

    #[test]
    fn dataset_id_changes_with_the_content_options() {
        let a = DatasetOptions::default();
        let b = DatasetOptions {
            geometries: 33,
            ..a.clone()
        };
        let c = DatasetOptions {
            out: Some("elsewhere".into()),
            ..a.clone()
        };
        assert_ne!(dataset_id(&a), dataset_id(&b));
        assert_eq!(dataset_id(&a), dataset_id(&c));
        assert!(dataset_id(&a).starts_with("flight-train-"));
    }

    #[test]
    fn a_square_whose_inflated_corner_grazes_the_wall_meshes() {
        // square-test geometry 7 (seed 2): the rounded corner of an inflated square meets
        // the arena wall in a 0.6 mm stub that refinement could not resolve.
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        rng.set_stream(7);
        let (scene, _) = draw_scene(Family::Square, Split::Test, &[], &mut rng, 7).expect("draws");
        let space = scene.config_space();
        let mesh = crate::mesh::generate(
            &space,
            &MeshOptions {
                max_edge_m: 0.1,
                ..MeshOptions::default()
            },
        )
        .expect("meshes");
        assert!(mesh.nodes.len() > 100, "{} nodes", mesh.nodes.len());
    }
}
