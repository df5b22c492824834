//! Fast marching on an unstructured triangle mesh with a nodal speed field.
//!
//! Solves |∇T| = 1/F on the mesh with T = 0 on the goal nodes, first order, after
//! Kimmel & Sethian, "Computing geodesic paths on manifolds", PNAS 95 (1998). A node's
//! tentative time through a triangle is the cheapest straight path to the opposite edge,
//! with T linear along that edge. An update through an obtuse angle is not causal (it can
//! undercut a value accepted before it), so, as in that paper, the obtuse triangle is split
//! by a virtual edge to a vertex found by unfolding the neighbouring triangles until one lies
//! in the section of directions that makes both halves acute; on a planar mesh the unfolding
//! is a walk along the angle's bisector. Every edge that walk crosses spans the whole
//! section, so the virtual edge to the vertex found stays inside the crossed triangles; a
//! walk that reaches the boundary first leaves that angle to edge-only updates.
//!
//! Speeds enter as slowness averaged between the updated node and the nodes it is updated
//! from (trapezoidal along the last leg). Values are accepted smallest first from a binary
//! heap with lazy deletion; each acceptance re-evaluates its neighbours in full.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use super::vec2::{add, cross, dist, dot, norm, scale, sub};
use super::TargetError;
use crate::mesh::Mesh;
use crate::scene::Goal;

/// How many triangles the unfolding walk may cross before it gives up; an obtuse angle that
/// finds no acute split in this many steps falls back to edge-only updates (still causal).
const MAX_UNFOLD_STEPS: usize = 64;

/// Arrival times T at every node of `mesh` for nodal speeds `speed` (m/s, all > 0), from the
/// goal disk: nodes inside the disk start at 0; if none lies inside, the nearest node starts
/// at its distance to the disk over its speed.
pub fn fast_marching(mesh: &Mesh, speed: &[f64], goal: &Goal) -> Result<Vec<f64>, TargetError> {
    let n = mesh.node_count();
    if n == 0 || mesh.triangles.is_empty() {
        return Err(TargetError::EmptyMesh);
    }
    check_speed(speed, n)?;
    super::check_goal(goal)?;
    let marcher = Marcher::new(mesh, speed);
    let times = marcher.run(&goal_sources(mesh, speed, goal));
    if let Some(node) = times.iter().position(|t| !t.is_finite()) {
        return Err(TargetError::Unreachable { node });
    }
    Ok(times)
}

fn check_speed(speed: &[f64], nodes: usize) -> Result<(), TargetError> {
    if speed.len() != nodes {
        return Err(TargetError::SpeedLength {
            expected: nodes,
            got: speed.len(),
        });
    }
    match speed.iter().position(|f| !(f.is_finite() && *f > 0.0)) {
        Some(node) => Err(TargetError::BadSpeed {
            node,
            value: speed[node],
        }),
        None => Ok(()),
    }
}

/// The initial (node, time) pairs for a goal disk.
fn goal_sources(mesh: &Mesh, speed: &[f64], goal: &Goal) -> Vec<(usize, f64)> {
    let c = goal.position;
    let gap = |p: &[f64; 2]| dist(*p, c) - goal.radius_m;
    let inside: Vec<(usize, f64)> = mesh
        .nodes
        .iter()
        .enumerate()
        .filter(|(_, p)| gap(p) <= 0.0)
        .map(|(i, _)| (i, 0.0))
        .collect();
    if !inside.is_empty() {
        return inside;
    }
    let nearest = mesh
        .nodes
        .iter()
        .enumerate()
        .min_by(|a, b| gap(a.1).total_cmp(&gap(b.1)))
        .map_or(0, |(i, _)| i);
    vec![(nearest, gap(&mesh.nodes[nearest]) / speed[nearest])]
}

/// A heap entry ordered by smallest time first.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Trial {
    time: f64,
    node: usize,
}

impl Eq for Trial {}

impl PartialOrd for Trial {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Trial {
    fn cmp(&self, other: &Self) -> Ordering {
        other.time.total_cmp(&self.time)
    }
}

/// Mesh connectivity and per-triangle virtual split vertices, built once per solve.
struct Marcher<'a> {
    mesh: &'a Mesh,
    slowness: Vec<f64>,
    /// Triangles incident to each node (CSR).
    node_tri_start: Vec<usize>,
    node_tris: Vec<u32>,
    /// For triangle t and local vertex k: the virtual vertex that splits an obtuse angle
    /// at k, or `u32::MAX` where the angle is not obtuse or no split was found.
    split: Vec<[u32; 3]>,
    /// Nodes whose update reads node i through a virtual edge (CSR).
    dependent_start: Vec<usize>,
    dependents: Vec<u32>,
}

impl<'a> Marcher<'a> {
    fn new(mesh: &'a Mesh, speed: &[f64]) -> Self {
        let n = mesh.node_count();
        let (node_tri_start, node_tris) = csr(
            n,
            mesh.triangles
                .iter()
                .enumerate()
                .flat_map(|(t, tri)| tri.iter().map(move |&v| (v as usize, t as u32))),
        );
        let split = virtual_splits(mesh);
        let (dependent_start, dependents) = csr(
            n,
            mesh.triangles.iter().zip(&split).flat_map(|(tri, s)| {
                (0..3)
                    .filter(move |&k| s[k] != u32::MAX)
                    .map(move |k| (s[k] as usize, tri[k]))
            }),
        );
        Self {
            mesh,
            slowness: speed.iter().map(|f| 1.0 / f).collect(),
            node_tri_start,
            node_tris,
            split,
            dependent_start,
            dependents,
        }
    }

    fn run(&self, sources: &[(usize, f64)]) -> Vec<f64> {
        let n = self.mesh.node_count();
        let mut time = vec![f64::INFINITY; n];
        let mut known = vec![false; n];
        let mut heap = BinaryHeap::new();
        for &(node, t) in sources {
            time[node] = t;
            heap.push(Trial { time: t, node });
        }
        while let Some(Trial { time: t, node }) = heap.pop() {
            if known[node] || t > time[node] {
                continue;
            }
            known[node] = true;
            let tris = &self.node_tris[self.node_tri_start[node]..self.node_tri_start[node + 1]];
            let neighbours = tris
                .iter()
                .flat_map(|&t| self.mesh.triangles[t as usize])
                .chain(
                    self.dependents[self.dependent_start[node]..self.dependent_start[node + 1]]
                        .iter()
                        .copied(),
                );
            for c in neighbours {
                let c = c as usize;
                if known[c] {
                    continue;
                }
                let candidate = self.tentative(c, &time, &known);
                if candidate < time[c] {
                    time[c] = candidate;
                    heap.push(Trial {
                        time: candidate,
                        node: c,
                    });
                }
            }
        }
        time
    }

    /// The best time at `c` through any of its triangles from accepted nodes.
    fn tentative(&self, c: usize, time: &[f64], known: &[bool]) -> f64 {
        let mut best = f64::INFINITY;
        let nodes = &self.mesh.nodes;
        let known_time = |v: usize| if known[v] { time[v] } else { f64::INFINITY };
        for &t in &self.node_tris[self.node_tri_start[c]..self.node_tri_start[c + 1]] {
            let tri = self.mesh.triangles[t as usize];
            let Some(k) = tri.iter().position(|&v| v as usize == c) else {
                continue;
            };
            let a = tri[(k + 1) % 3] as usize;
            let b = tri[(k + 2) % 3] as usize;
            let bases: [(usize, usize); 2] = match self.split[t as usize][k] {
                u32::MAX => [(a, b), (a, b)],
                d => [(a, d as usize), (d as usize, b)],
            };
            for (p, q) in bases {
                let value = segment_update(
                    nodes[c],
                    (nodes[p], known_time(p)),
                    (nodes[q], known_time(q)),
                    0.5 * self.slowness[c] + 0.25 * (self.slowness[p] + self.slowness[q]),
                );
                best = best.min(value);
            }
            for p in [a, b] {
                if known[p] {
                    let w = 0.5 * (self.slowness[c] + self.slowness[p]);
                    best = best.min(time[p] + w * dist(nodes[c], nodes[p]));
                }
            }
        }
        best
    }
}

/// Groups `(key, value)` pairs by key into compressed rows.
fn csr(n: usize, pairs: impl Iterator<Item = (usize, u32)> + Clone) -> (Vec<usize>, Vec<u32>) {
    let mut start = vec![0usize; n + 1];
    for (k, _) in pairs.clone() {
        start[k + 1] += 1;
    }
    for i in 0..n {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut values = vec![0u32; start[n]];
    for (k, v) in pairs {
        values[fill[k]] = v;
        fill[k] += 1;
    }
    (start, values)
}

/// min over P on segment [a, b] of T(P) + w |c − P|, with T linear from `ta` to `tb`.
///
/// Either time may be infinite (not yet accepted); then only the other end counts.
fn segment_update(c: [f64; 2], (a, ta): ([f64; 2], f64), (b, tb): ([f64; 2], f64), w: f64) -> f64 {
    let end_a = ta + w * dist(c, a);
    let end_b = tb + w * dist(c, b);
    let mut best = end_a.min(end_b);
    if !(ta.is_finite() && tb.is_finite()) {
        return best;
    }
    let e = sub(b, a);
    let len = norm(e);
    let ac = sub(a, c);
    // Foot of the perpendicular from c at parameter s0, distance h from the line.
    let s0 = -dot(ac, e) / (len * len);
    let h = cross(ac, e).abs() / len;
    let r = -(tb - ta) / (w * len);
    if r.abs() < 1.0 && h > 0.0 {
        let s = s0 + r * h / (1.0 - r * r).sqrt() / len;
        if (0.0..=1.0).contains(&s) {
            let p = [a[0] + s * e[0], a[1] + s * e[1]];
            best = best.min(ta + s * (tb - ta) + w * dist(c, p));
        }
    }
    best
}

/// For every obtuse angle of the mesh, the vertex that splits it into two acute halves.
fn virtual_splits(mesh: &Mesh) -> Vec<[u32; 3]> {
    let mut edge_tris = vec![[u32::MAX; 2]; mesh.edges.len()];
    for (t, te) in mesh.triangle_edges.iter().enumerate() {
        for &e in te {
            let slot = &mut edge_tris[e as usize];
            if slot[0] == u32::MAX {
                slot[0] = t as u32;
            } else {
                slot[1] = t as u32;
            }
        }
    }
    let mut split = vec![[u32::MAX; 3]; mesh.triangles.len()];
    for (t, tri) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            let c = mesh.nodes[tri[k] as usize];
            let a = mesh.nodes[tri[(k + 1) % 3] as usize];
            let b = mesh.nodes[tri[(k + 2) % 3] as usize];
            if dot(sub(a, c), sub(b, c)) < 0.0 {
                if let Some(d) = unfold(mesh, &edge_tris, t, k) {
                    split[t][k] = d;
                }
            }
        }
    }
    split
}

/// Walks from triangle `t` across the edge opposite its obtuse vertex `k`, along the angle's
/// bisector, until a vertex falls in the section where both split angles are acute.
fn unfold(mesh: &Mesh, edge_tris: &[[u32; 2]], t: usize, k: usize) -> Option<u32> {
    let tri = mesh.triangles[t];
    let c = mesh.nodes[tri[k] as usize];
    let ca = sub(mesh.nodes[tri[(k + 1) % 3] as usize], c);
    let cb = sub(mesh.nodes[tri[(k + 2) % 3] as usize], c);
    let bisector = add(scale(ca, 1.0 / norm(ca)), scale(cb, 1.0 / norm(cb)));
    let in_section = |v: [f64; 2]| {
        let cv = sub(v, c);
        dot(cv, ca) > 0.0 && dot(cv, cb) > 0.0
    };
    // Crossed edge as (left, right) seen from c along the bisector, and the triangle behind.
    let (mut left, mut right) = (tri[(k + 2) % 3], tri[(k + 1) % 3]);
    let mut edge = mesh.triangle_edges[t][k] as usize;
    let mut from = t as u32;
    for _ in 0..MAX_UNFOLD_STEPS {
        let next = match edge_tris[edge] {
            [x, y] if x == from => y,
            [x, _] => x,
        };
        if next == u32::MAX {
            return None;
        }
        let ntri = mesh.triangles[next as usize];
        let j = ntri.iter().position(|&v| v != left && v != right)?;
        let v = ntri[j];
        let pv = mesh.nodes[v as usize];
        if in_section(pv) {
            return Some(v);
        }
        // The bisector leaves through (left, v) if v lies right of it, else through (v, right).
        let v_right_of_ray = cross(bisector, sub(pv, c)) < 0.0;
        let (keep, new_left, new_right) = if v_right_of_ray {
            (left, left, v)
        } else {
            (right, v, right)
        };
        let opposite_local = ntri.iter().position(|&x| x != keep && x != v)?;
        edge = mesh.triangle_edges[next as usize][opposite_local] as usize;
        left = new_left;
        right = new_right;
        from = next;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_update_recovers_a_plane_wave() {
        // A plane wave T = d·x is reproduced exactly when its characteristic through c
        // meets the base inside the segment (here at (0.4, 0)).
        let dir = [0.6_f64, 0.8];
        let t = |p: [f64; 2]| dot(p, dir);
        let a = [0.0, 0.0];
        let b = [1.0, 0.0];
        let c = [0.7, 0.4];
        let got = segment_update(c, (a, t(a)), (b, t(b)), 1.0);
        assert!((got - t(c)).abs() < 1e-12, "got {got}, want {}", t(c));
    }

    #[test]
    fn segment_update_falls_back_to_the_known_end() {
        let got = segment_update(
            [0.0, 1.0],
            ([0.0, 0.0], 2.0),
            ([1.0, 0.0], f64::INFINITY),
            1.0,
        );
        assert!((got - 3.0).abs() < 1e-12);
    }

    #[test]
    fn unfolding_splits_an_obtuse_angle_into_acute_halves() {
        // Obtuse triangle (0,0),(2,0),(1,0.2): angle at (1,0.2) is obtuse; a node below at
        // (1,-1) lies in its acute section.
        let nodes = vec![[0.0, 0.0], [2.0, 0.0], [1.0, 0.2], [1.0, -1.0]];
        let mesh = Mesh::from_triangles(nodes, vec![[0, 1, 2], [0, 3, 1]]).expect("mesh");
        let split = virtual_splits(&mesh);
        let t = mesh
            .triangles
            .iter()
            .position(|tri| tri.contains(&2))
            .expect("triangle with node 2");
        let k = mesh.triangles[t]
            .iter()
            .position(|&v| v == 2)
            .expect("local index");
        assert_eq!(split[t][k], 3);
    }
}
