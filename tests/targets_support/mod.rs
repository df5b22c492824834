//! Structured test meshes for the targets tests and benches: a square room cut into n × n
//! cells, optionally minus an axis-aligned square pillar, each cell split into two
//! triangles, with interior nodes optionally jittered (which makes obtuse triangles).
#![allow(dead_code)]

use geo::{LineString, MultiPolygon, Polygon};
use groundstation::mesh::Mesh;
use rand::{Rng, SeedableRng};

/// A square room [0, side]² with an optional pillar [lo, hi]² (grid-aligned for n cells).
#[derive(Debug, Clone, Copy)]
pub struct Room {
    pub side_m: f64,
    pub pillar: Option<(f64, f64)>,
}

impl Room {
    /// The room's free space as polygons.
    pub fn space(&self) -> MultiPolygon<f64> {
        let s = self.side_m;
        let exterior = LineString::from(vec![(0.0, 0.0), (s, 0.0), (s, s), (0.0, s)]);
        let holes = self
            .pillar
            .map(|(lo, hi)| LineString::from(vec![(lo, lo), (hi, lo), (hi, hi), (lo, hi)]))
            .into_iter()
            .collect();
        MultiPolygon(vec![Polygon::new(exterior, holes)])
    }

    /// An n × n structured mesh of the room; interior nodes moved by up to `jitter` cell
    /// widths in each coordinate (seeded), diagonals alternating between cells.
    pub fn mesh(&self, n: usize, jitter: f64, seed: u64) -> Mesh {
        let h = self.side_m / n as f64;
        let index = |i: usize, j: usize| (j * (n + 1) + i) as u32;
        let inside_pillar = |x: f64, y: f64| {
            self.pillar
                .is_some_and(|(lo, hi)| x > lo && x < hi && y > lo && y < hi)
        };
        let mut triangles = Vec::new();
        for j in 0..n {
            for i in 0..n {
                let (cx, cy) = ((i as f64 + 0.5) * h, (j as f64 + 0.5) * h);
                if inside_pillar(cx, cy) {
                    continue;
                }
                let (a, b, c, d) = (index(i, j), index(i + 1, j), index(i + 1, j + 1), index(i, j + 1));
                if (i + j) % 2 == 0 {
                    triangles.push([a, b, c]);
                    triangles.push([a, c, d]);
                } else {
                    triangles.push([a, b, d]);
                    triangles.push([b, c, d]);
                }
            }
        }
        let nodes: Vec<[f64; 2]> = (0..=n)
            .flat_map(|j| (0..=n).map(move |i| [i as f64 * h, j as f64 * h]))
            .collect();
        let flat = Mesh::from_triangles(nodes.clone(), triangles.clone()).expect("flat mesh");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let moved: Vec<[f64; 2]> = nodes
            .iter()
            .zip(&flat.boundary_node)
            .map(|(p, &on_boundary)| {
                if on_boundary || jitter == 0.0 {
                    *p
                } else {
                    [
                        p[0] + rng.random_range(-jitter..jitter) * h,
                        p[1] + rng.random_range(-jitter..jitter) * h,
                    ]
                }
            })
            .collect();
        for tri in &triangles {
            let [a, b, c] = tri.map(|v| moved[v as usize]);
            assert!(
                groundstation::mesh::signed_area2(a, b, c) > 0.0,
                "jitter {jitter} inverted a triangle"
            );
        }
        compact(moved, triangles)
    }
}

/// Drops nodes no triangle uses (the pillar's inside) and renumbers.
fn compact(nodes: Vec<[f64; 2]>, triangles: Vec<[u32; 3]>) -> Mesh {
    let mut new_index = vec![u32::MAX; nodes.len()];
    let mut kept = Vec::new();
    let triangles: Vec<[u32; 3]> = triangles
        .iter()
        .map(|tri| {
            tri.map(|v| {
                if new_index[v as usize] == u32::MAX {
                    new_index[v as usize] = kept.len() as u32;
                    kept.push(nodes[v as usize]);
                }
                new_index[v as usize]
            })
        })
        .collect();
    Mesh::from_triangles(kept, triangles).expect("compacted mesh")
}

/// Number of triangle angles above 90°.
pub fn obtuse_angles(mesh: &Mesh) -> usize {
    (0..mesh.triangles.len())
        .map(|t| {
            let p = mesh.corners(t);
            (0..3)
                .filter(|&k| {
                    let c = p[k];
                    let a = p[(k + 1) % 3];
                    let b = p[(k + 2) % 3];
                    (a[0] - c[0]) * (b[0] - c[0]) + (a[1] - c[1]) * (b[1] - c[1]) < 0.0
                })
                .count()
        })
        .sum()
}
