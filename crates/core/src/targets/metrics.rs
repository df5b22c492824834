//! Metrics that compare a predicted value function V with its target V* on a mesh.
//!
//! Fields are P1 (one value per node). Integrals use the lumped mass: each node carries a
//! third of the area of every triangle around it, so Σ m_i f_i² ≈ ∫ f².

use super::TargetError;
use crate::mesh::Mesh;
use crate::scene::segment_parameter;

/// Whether a metric ignores an additive constant between V and V*.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shift {
    /// Compare V and V* as they are.
    None,
    /// Subtract the mass-weighted mean of V − V* first: the constant that minimises the
    /// weighted L2 error, so the metric is invariant to V ↦ V + constant.
    BestConstant,
}

/// Lumped mass of each node: a third of the area of each adjacent triangle, square metres.
pub fn lumped_mass(mesh: &Mesh) -> Vec<f64> {
    let mut mass = vec![0.0; mesh.node_count()];
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let third = mesh.area(t) / 3.0;
        for &v in tri {
            mass[v as usize] += third;
        }
    }
    mass
}

/// Relative L2 error ‖V − V* − s‖ / ‖V*‖ under the lumped mass, with s = 0 or the best
/// constant (see [`Shift`]). When V* is zero everywhere the absolute norm ‖V − V* − s‖ is
/// returned.
pub fn relative_l2(
    mesh: &Mesh,
    value: &[f64],
    target: &[f64],
    shift: Shift,
) -> Result<f64, TargetError> {
    check_len(mesh, value)?;
    check_len(mesh, target)?;
    let mass = lumped_mass(mesh);
    let total: f64 = mass.iter().sum();
    let offset = match shift {
        Shift::None => 0.0,
        Shift::BestConstant if total > 0.0 => {
            mass.iter()
                .zip(value.iter().zip(target))
                .map(|(m, (v, t))| m * (v - t))
                .sum::<f64>()
                / total
        }
        Shift::BestConstant => 0.0,
    };
    let mut err = 0.0;
    let mut norm = 0.0;
    for (m, (v, t)) in mass.iter().zip(value.iter().zip(target)) {
        err += m * (v - t - offset).powi(2);
        norm += m * t * t;
    }
    Ok(if norm > 0.0 {
        (err / norm).sqrt()
    } else {
        err.sqrt()
    })
}

/// The constant gradient of the P1 interpolant of `values` on triangle `t`, per metre.
pub fn p1_gradient(mesh: &Mesh, t: usize, values: &[f64]) -> [f64; 2] {
    let [a, b, c] = mesh.corners(t);
    let tri = mesh.triangles[t];
    let (fa, fb, fc) = (
        values[tri[0] as usize],
        values[tri[1] as usize],
        values[tri[2] as usize],
    );
    let area2 = crate::mesh::signed_area2(a, b, c);
    // ∇f = Σ f_i ∇λ_i with ∇λ_i = perp(opposite edge) / 2A.
    let grad_lambda = |p: [f64; 2], q: [f64; 2]| [(p[1] - q[1]) / area2, (q[0] - p[0]) / area2];
    let ga = grad_lambda(b, c);
    let gb = grad_lambda(c, a);
    let gc = grad_lambda(a, b);
    [
        fa * ga[0] + fb * gb[0] + fc * gc[0],
        fa * ga[1] + fb * gb[1] + fc * gc[1],
    ]
}

/// Area-weighted mean over triangles of 1 − cos(∇V, ∇V*), in [0, 2]: the distance between
/// the policies −∇V and −∇V*. Triangles where ∇V* vanishes (inside the goal disk, where
/// V* ≡ 0) carry no policy and are skipped; a triangle where ∇V vanishes but ∇V* does not
/// counts as distance 1. With no triangle left the result is 0.
pub fn policy_cosine_distance(
    mesh: &Mesh,
    value: &[f64],
    target: &[f64],
) -> Result<f64, TargetError> {
    check_len(mesh, value)?;
    check_len(mesh, target)?;
    let grads = gradient_pairs(mesh, value, target);
    Ok(mean_cosine_distance(mesh, &grads, |_| true, |_, gs| gs))
}

/// Where the policy direction is scored apart from the full measure
/// ([`policy_cosine_measures`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CosineBands {
    /// Width of the wall band and of the cut-locus band, m. Default 0.1: twice the
    /// default temperature, the width of the layer in which the Neumann walls turn the
    /// policy tangent.
    pub band_m: f64,
    /// Two neighbouring triangles whose target directions differ by more than this lie
    /// on a cut locus of V* (where two shortest paths meet), rad. Default π/4.
    pub cut_locus_angle_rad: f64,
}

impl Default for CosineBands {
    fn default() -> Self {
        Self {
            band_m: 0.1,
            cut_locus_angle_rad: std::f64::consts::FRAC_PI_4,
        }
    }
}

/// The policy cosine distance three ways (each as [`policy_cosine_distance`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PolicyCosine {
    /// Over every triangle.
    pub full: f64,
    /// Over the bulk: triangles farther than the band from every wall and from the
    /// cut locus of V*, where V* is smooth and the walls do not bend the policy.
    pub bulk: f64,
    /// Over every triangle, with ∇V* on the triangles touching a wall, where its policy
    /// −∇V* runs into the nearest wall, replaced by its projection on that wall's
    /// tangent: what a policy that the Neumann walls turn tangent can match there.
    pub wall_tangent: f64,
    /// Share of the scored area in the bulk.
    pub bulk_area_fraction: f64,
}

/// The policy cosine distance over every triangle, over the bulk (wall band and
/// cut-locus band masked), and against the tangential projection of ∇V* on the
/// triangles touching a wall (see
/// [`PolicyCosine`]). Distances to walls and to the cut locus are measured from triangle
/// centroids through the triangles' adjacency (centroid to centroid, seeded at each wall
/// edge's or cut-locus triangle's own distance), an over-estimate by at most one
/// triangle's size of the Euclidean distance.
pub fn policy_cosine_measures(
    mesh: &Mesh,
    value: &[f64],
    target: &[f64],
    bands: CosineBands,
) -> Result<PolicyCosine, TargetError> {
    check_len(mesh, value)?;
    check_len(mesh, target)?;
    let grads = gradient_pairs(mesh, value, target);
    let centroids: Vec<[f64; 2]> = (0..mesh.triangles.len())
        .map(|t| {
            let [a, b, c] = mesh.corners(t);
            [(a[0] + b[0] + c[0]) / 3.0, (a[1] + b[1] + c[1]) / 3.0]
        })
        .collect();
    let neighbours = triangle_neighbours(mesh);
    // Seeds of the wall band: each triangle with a wall edge, at its centroid's distance
    // to that edge, carrying the edge's unit tangent.
    let mut wall_seeds = Vec::new();
    for (t, tri_edges) in mesh.triangle_edges.iter().enumerate() {
        for &e in tri_edges {
            if mesh.boundary_edge[e as usize] {
                let [i, j] = mesh.edges[e as usize];
                let (p, q) = (mesh.nodes[i as usize], mesh.nodes[j as usize]);
                let (d, tangent) = segment_distance_and_tangent(centroids[t], p, q);
                // The normal into the free space points from the wall to the centroid.
                let mut inward = [-tangent[1], tangent[0]];
                let to_centroid = [centroids[t][0] - p[0], centroids[t][1] - p[1]];
                if inward[0] * to_centroid[0] + inward[1] * to_centroid[1] < 0.0 {
                    inward = [-inward[0], -inward[1]];
                }
                wall_seeds.push((t, d, [tangent[0], tangent[1], inward[0], inward[1]]));
            }
        }
    }
    let wall = dilate(&centroids, &neighbours, &wall_seeds, bands.band_m);
    let cos_limit = bands.cut_locus_angle_rad.cos();
    let direction = |g: [f64; 2]| {
        let n = g[0].hypot(g[1]);
        (n > 0.0).then(|| [g[0] / n, g[1] / n])
    };
    let mut cut_seeds = Vec::new();
    for (t, around) in neighbours.iter().enumerate() {
        let Some(a) = direction(grads[t].1) else {
            continue;
        };
        let on_cut = around
            .iter()
            .any(|&u| direction(grads[u].1).is_some_and(|b| a[0] * b[0] + a[1] * b[1] < cos_limit));
        if on_cut {
            cut_seeds.push((t, 0.0, [0.0; 4]));
        }
    }
    let cut = dilate(&centroids, &neighbours, &cut_seeds, bands.band_m);
    let in_bulk = |t: usize| wall[t].is_none() && cut[t].is_none();
    let full = mean_cosine_distance(mesh, &grads, |_| true, |_, gs| gs);
    let bulk = mean_cosine_distance(mesh, &grads, in_bulk, |_, gs| gs);
    let touches_wall = |t: usize| {
        mesh.triangles[t]
            .iter()
            .any(|&v| mesh.boundary_node[v as usize])
    };
    let wall_tangent = mean_cosine_distance(
        mesh,
        &grads,
        |_| true,
        |t, gs| match wall[t].filter(|_| touches_wall(t)) {
            // The policy −∇V* runs into the wall: only its tangential part can be flown.
            Some([tx, ty, nx, ny]) if gs[0] * nx + gs[1] * ny > 0.0 => {
                let along = gs[0] * tx + gs[1] * ty;
                [along * tx, along * ty]
            }
            _ => gs,
        },
    );
    let (mut bulk_area, mut scored_area) = (0.0, 0.0);
    for (t, (_, gs)) in grads.iter().enumerate() {
        if gs[0] != 0.0 || gs[1] != 0.0 {
            scored_area += mesh.area(t);
            if in_bulk(t) {
                bulk_area += mesh.area(t);
            }
        }
    }
    Ok(PolicyCosine {
        full,
        bulk,
        wall_tangent,
        bulk_area_fraction: if scored_area > 0.0 {
            bulk_area / scored_area
        } else {
            0.0
        },
    })
}

/// `(∇V, ∇V*)` per triangle.
fn gradient_pairs(mesh: &Mesh, value: &[f64], target: &[f64]) -> Vec<([f64; 2], [f64; 2])> {
    (0..mesh.triangles.len())
        .map(|t| (p1_gradient(mesh, t, value), p1_gradient(mesh, t, target)))
        .collect()
}

/// The area-weighted mean of 1 − cos(∇V, reference) over the triangles `keep` admits,
/// the reference being `reference(t, ∇V*)`; triangles whose reference vanishes (below
/// 1e-9 of the largest |∇V*|) are skipped.
fn mean_cosine_distance(
    mesh: &Mesh,
    grads: &[([f64; 2], [f64; 2])],
    keep: impl Fn(usize) -> bool,
    reference: impl Fn(usize, [f64; 2]) -> [f64; 2],
) -> f64 {
    let largest = grads
        .iter()
        .map(|(_, g)| g[0].hypot(g[1]))
        .fold(0.0, f64::max);
    let floor = 1e-9 * largest;
    let mut weighted = 0.0;
    let mut area = 0.0;
    for (t, (g, gs)) in grads.iter().enumerate() {
        if !keep(t) {
            continue;
        }
        let gs = reference(t, *gs);
        let ns = gs[0].hypot(gs[1]);
        if ns <= floor || ns == 0.0 {
            continue;
        }
        let n = g[0].hypot(g[1]);
        let cos = if n > 0.0 {
            (g[0] * gs[0] + g[1] * gs[1]) / (n * ns)
        } else {
            0.0
        };
        let a = mesh.area(t);
        weighted += a * (1.0 - cos.clamp(-1.0, 1.0));
        area += a;
    }
    if area > 0.0 {
        weighted / area
    } else {
        0.0
    }
}

/// The triangles sharing an edge with each triangle.
fn triangle_neighbours(mesh: &Mesh) -> Vec<Vec<usize>> {
    let mut by_edge: Vec<Vec<usize>> = vec![Vec::new(); mesh.edges.len()];
    for (t, tri_edges) in mesh.triangle_edges.iter().enumerate() {
        for &e in tri_edges {
            by_edge[e as usize].push(t);
        }
    }
    let mut neighbours = vec![Vec::new(); mesh.triangles.len()];
    for around in &by_edge {
        if let [a, b] = around[..] {
            neighbours[a].push(b);
            neighbours[b].push(a);
        }
    }
    neighbours
}

/// Distance from `x` to the segment `p q`, and the segment's unit tangent.
fn segment_distance_and_tangent(x: [f64; 2], p: [f64; 2], q: [f64; 2]) -> (f64, [f64; 2]) {
    let d = [q[0] - p[0], q[1] - p[1]];
    let s = segment_parameter(x, p, q);
    let foot = [p[0] + s * d[0], p[1] + s * d[1]];
    let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
    let tangent = if len > 0.0 {
        [d[0] / len, d[1] / len]
    } else {
        [0.0, 0.0]
    };
    ((x[0] - foot[0]).hypot(x[1] - foot[1]), tangent)
}

/// The triangles within `band_m` of a seed `(triangle, its distance, a label)`, through
/// the adjacency from centroid to centroid (Dijkstra), each with the label of its
/// nearest seed; `None` outside the band.
fn dilate(
    centroids: &[[f64; 2]],
    neighbours: &[Vec<usize>],
    seeds: &[(usize, f64, [f64; 4])],
    band_m: f64,
) -> Vec<Option<[f64; 4]>> {
    use super::geodesic::Entry;
    use std::collections::BinaryHeap;
    let mut best = vec![f64::INFINITY; centroids.len()];
    let mut label = vec![None; centroids.len()];
    let mut heap = BinaryHeap::new();
    for &(t, d, l) in seeds {
        if d < best[t] && d < band_m {
            best[t] = d;
            label[t] = Some(l);
            heap.push(Entry(d, t));
        }
    }
    while let Some(Entry(d, t)) = heap.pop() {
        if d > best[t] {
            continue;
        }
        for &u in &neighbours[t] {
            let step = (centroids[t][0] - centroids[u][0]).hypot(centroids[t][1] - centroids[u][1]);
            let du = d + step;
            if du < best[u] && du < band_m {
                best[u] = du;
                label[u] = label[t];
                heap.push(Entry(du, u));
            }
        }
    }
    label
}

fn check_len(mesh: &Mesh, field: &[f64]) -> Result<(), TargetError> {
    if field.len() == mesh.node_count() {
        Ok(())
    } else {
        Err(TargetError::FieldLength {
            expected: mesh.node_count(),
            got: field.len(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_triangles() -> Mesh {
        Mesh::from_triangles(
            vec![[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]],
            vec![[0, 1, 2], [0, 2, 3]],
        )
        .expect("mesh")
    }

    #[test]
    fn lumped_mass_sums_to_the_area() {
        let total: f64 = lumped_mass(&two_triangles()).iter().sum();
        assert!((total - 2.0).abs() < 1e-12);
    }

    #[test]
    fn p1_gradient_is_exact_for_linear_fields() {
        let mesh = two_triangles();
        let f: Vec<f64> = mesh
            .nodes
            .iter()
            .map(|p| 3.0 * p[0] - 2.0 * p[1] + 1.0)
            .collect();
        for t in 0..2 {
            let g = p1_gradient(&mesh, t, &f);
            assert!(
                (g[0] - 3.0).abs() < 1e-12 && (g[1] + 2.0).abs() < 1e-12,
                "{g:?}"
            );
        }
    }

    #[test]
    fn relative_l2_with_best_constant_ignores_offsets() {
        let mesh = two_triangles();
        let target: Vec<f64> = mesh.nodes.iter().map(|p| p[0] + p[1]).collect();
        let shifted: Vec<f64> = target.iter().map(|v| v + 5.0).collect();
        let e = relative_l2(&mesh, &shifted, &target, Shift::BestConstant).expect("metric");
        assert!(e < 1e-12, "{e}");
        let e = relative_l2(&mesh, &shifted, &target, Shift::None).expect("metric");
        assert!(e > 1.0, "{e}");
    }

    #[test]
    fn policy_distance_is_zero_for_scaled_fields_and_two_for_negated() {
        let mesh = two_triangles();
        let target: Vec<f64> = mesh.nodes.iter().map(|p| p[0] - 0.5 * p[1]).collect();
        let scaled: Vec<f64> = target.iter().map(|v| 3.0 * v + 1.0).collect();
        let negated: Vec<f64> = target.iter().map(|v| -v).collect();
        let d = policy_cosine_distance(&mesh, &scaled, &target).expect("metric");
        assert!(d.abs() < 1e-12);
        let d = policy_cosine_distance(&mesh, &negated, &target).expect("metric");
        assert!((d - 2.0).abs() < 1e-12);
    }

    /// The rectangle [0, w] × [0, h] as a structured grid of cell size `cell`.
    fn rectangle(w: f64, h: f64, cell: f64) -> Mesh {
        let cells = |l: f64| (l / cell).round() as usize;
        crate::mesh::structured_grid(w, h, cells(w), cells(h))
    }

    fn field(mesh: &Mesh, f: impl Fn([f64; 2]) -> f64) -> Vec<f64> {
        mesh.nodes.iter().map(|&p| f(p)).collect()
    }

    #[test]
    fn the_bulk_leaves_out_a_wall_layer_and_the_full_measure_does_not() {
        // V bends only within 0.05 m of the long walls: the bulk sees V = V*.
        let mesh = rectangle(4.0, 1.0, 0.025);
        let target = field(&mesh, |p| p[0]);
        let layer = |y: f64| 3.0 * ((0.05 - y).max(0.0) + (y - 0.95).max(0.0));
        let value = field(&mesh, |p| p[0] + layer(p[1]));
        let m =
            policy_cosine_measures(&mesh, &value, &target, CosineBands::default()).expect("metric");
        assert!(m.bulk < 1e-12, "{m:?}");
        assert!(m.full > 0.01, "{m:?}");
        assert!((0.7..0.8).contains(&m.bulk_area_fraction), "{m:?}");
        let same = policy_cosine_measures(&mesh, &target, &target, CosineBands::default())
            .expect("metric");
        assert!(same.full < 1e-12 && same.bulk < 1e-12 && same.wall_tangent < 1e-12);
    }

    #[test]
    fn the_bulk_leaves_out_the_cut_locus_of_the_target() {
        // V* = 0.3 x + |y − 0.5|: paths from above and below meet at y = 0.5. V rounds the
        // kink off within about 0.03 m of it, as a viscous solution does.
        let mesh = rectangle(4.0, 1.0, 0.025);
        let target = field(&mesh, |p| 0.3 * p[0] + (p[1] - 0.5).abs());
        let value = field(&mesh, |p| 0.3 * p[0] + (p[1] - 0.5).hypot(0.03));
        let m =
            policy_cosine_measures(&mesh, &value, &target, CosineBands::default()).expect("metric");
        assert!(m.full > 0.003, "{m:?}");
        // Beyond 0.1 m of the kink the rounded V turns the policy by under 3°.
        assert!(m.bulk < 0.1 * m.full, "{m:?}");
        let wider = CosineBands {
            band_m: 0.2,
            ..CosineBands::default()
        };
        let w = policy_cosine_measures(&mesh, &value, &target, wider).expect("metric");
        assert!(w.bulk_area_fraction < m.bulk_area_fraction, "{w:?} {m:?}");
    }

    #[test]
    fn the_wall_measure_compares_against_the_targets_tangent_at_walls() {
        // V*'s policy runs into the bottom wall at 27°, V along it. On the triangles
        // touching the bottom wall (a quarter of this channel) V matches the projected V*
        // exactly; the top wall, which the policy leaves, is compared as it is.
        let mesh = rectangle(20.0, 0.2, 0.05);
        let target = field(&mesh, |p| p[0] + 0.5 * p[1]);
        let value = field(&mesh, |p| p[0]);
        let m =
            policy_cosine_measures(&mesh, &value, &target, CosineBands::default()).expect("metric");
        assert!(m.wall_tangent < 0.8 * m.full, "{m:?}");
        // V* itself is not tangent: against its own projection it scores above zero.
        let own = policy_cosine_measures(&mesh, &target, &target, CosineBands::default())
            .expect("metric");
        assert!(own.full < 1e-12 && own.wall_tangent > 0.01, "{own:?}");
    }
}
