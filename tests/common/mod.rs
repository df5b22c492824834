//! Structured test meshes shared by the fem and solve integration tests and benches:
//! rectangles (optionally smoothly warped), corridors and a U-shaped room, built with
//! `Mesh::from_triangles` so they do not depend on the mesh generator.
#![allow(dead_code)]

use groundstation::mesh::Mesh;

/// A grid of `nx × ny` cells of size `cell_m` with its lower-left corner at the origin,
/// keeping the cells whose centre passes `keep`, each cut into two triangles (along
/// alternating diagonals when `alternate`, else all lower-left to upper-right), then
/// node positions mapped by `warp`.
pub fn grid_mesh(
    nx: usize,
    ny: usize,
    cell_m: f64,
    alternate: bool,
    keep: impl Fn([f64; 2]) -> bool,
    warp: impl Fn([f64; 2]) -> [f64; 2],
) -> Mesh {
    let mut index = vec![u32::MAX; (nx + 1) * (ny + 1)];
    let mut nodes = Vec::new();
    let mut triangles = Vec::new();
    let mut node = |i: usize, j: usize, nodes: &mut Vec<[f64; 2]>| -> u32 {
        let slot = &mut index[j * (nx + 1) + i];
        if *slot == u32::MAX {
            *slot = nodes.len() as u32;
            nodes.push(warp([i as f64 * cell_m, j as f64 * cell_m]));
        }
        *slot
    };
    for j in 0..ny {
        for i in 0..nx {
            let centre = [(i as f64 + 0.5) * cell_m, (j as f64 + 0.5) * cell_m];
            if !keep(centre) {
                continue;
            }
            let a = node(i, j, &mut nodes);
            let b = node(i + 1, j, &mut nodes);
            let c = node(i + 1, j + 1, &mut nodes);
            let d = node(i, j + 1, &mut nodes);
            if !alternate || (i + j) % 2 == 0 {
                triangles.push([a, b, c]);
                triangles.push([a, c, d]);
            } else {
                triangles.push([a, b, d]);
                triangles.push([b, c, d]);
            }
        }
    }
    Mesh::from_triangles(nodes, triangles).expect("structured grid is a valid mesh")
}

/// The unit square cut into `n × n` cells, interior warped by a smooth map of amplitude
/// `warp` that fixes the boundary (so meshes are irregular but refine uniformly).
pub fn unit_square(n: usize, warp: f64) -> Mesh {
    use std::f64::consts::PI;
    grid_mesh(
        n,
        n,
        1.0 / n as f64,
        true,
        |_| true,
        |[x, y]| {
            let s = warp * (PI * x).sin() * (PI * y).sin();
            [x + s * (2.0 * PI * y).sin(), y + s * (2.0 * PI * x).sin()]
        },
    )
}

/// A straight corridor `[0, length] × [0, width]` of square cells of size `cell_m`, all
/// diagonals parallel: every node then has the same lumped mass per unit of cotangent
/// weight, so the `Diagonal` scheme on an x-only solution is exactly the 1-D
/// three-point scheme.
pub fn corridor(length_m: f64, width_m: f64, cell_m: f64) -> Mesh {
    let nx = (length_m / cell_m).round() as usize;
    let ny = (width_m / cell_m).round() as usize;
    grid_mesh(nx, ny, cell_m, false, |_| true, |p| p)
}

/// A U-shaped room: the square `[0, 3] × [0, 3]` m without the notch `[1, 2] × [1, 3]`,
/// cut into cells of size `cell_m` (which should divide 1 m).
pub fn u_room(cell_m: f64) -> Mesh {
    let n = (3.0 / cell_m).round() as usize;
    grid_mesh(
        n,
        n,
        cell_m,
        true,
        |[x, y]| !(x > 1.0 && x < 2.0 && y > 1.0),
        |p| p,
    )
}
