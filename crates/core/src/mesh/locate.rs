//! Point location in a mesh: which triangle holds a point, and the point's barycentric
//! coordinates in it. `field` answers flight-time queries with it; `features` carries
//! eigenvectors from a coarse mesh of the same domain onto a fine one with
//! [`TriangleGrid::locate_or_nearest`].

use rstar::AABB;

use super::Mesh;
use crate::scene::segment_parameter;

/// A mesh triangle for point location: its index, its first corner and the linear map
/// from a point's offset to that corner to its barycentric coordinates of the other two
/// corners (no division per query; offsets keep the rounding relative to the triangle).
#[derive(Debug, Clone)]
pub(crate) struct TriangleEntry {
    pub(crate) index: u32,
    origin: [f64; 2],
    /// `l_1 = m[0] · (p - origin)`, `l_2 = m[1] · (p - origin)`, `l_0 = 1 - l_1 - l_2`.
    pub(crate) map: [[f64; 2]; 2],
}

/// Barycentric tolerance: points this far outside an edge (relative) still count
/// as inside, so that points on shared edges and vertices are always located.
const BARY_TOL: f64 = 1e-12;

impl TriangleEntry {
    pub(crate) fn new(index: u32, [a, b, c]: [[f64; 2]; 3]) -> Self {
        let (e1, e2) = ([b[0] - a[0], b[1] - a[1]], [c[0] - a[0], c[1] - a[1]]);
        let area2 = e1[0] * e2[1] - e1[1] * e2[0];
        // p - a = l_1 e1 + l_2 e2, solved by Cramer's rule.
        Self {
            index,
            origin: a,
            map: [
                [e2[1] / area2, -e2[0] / area2],
                [-e1[1] / area2, e1[0] / area2],
            ],
        }
    }

    pub(crate) fn barycentric(&self, p: [f64; 2]) -> [f64; 3] {
        let d = [p[0] - self.origin[0], p[1] - self.origin[1]];
        let [m1, m2] = &self.map;
        let l1 = m1[0] * d[0] + m1[1] * d[1];
        let l2 = m2[0] * d[0] + m2[1] * d[1];
        [1.0 - l1 - l2, l1, l2]
    }

    /// The squared distance from `p` to the triangle with `corners` (this entry's) and
    /// the barycentric coordinates of the triangle's point closest to `p` (`p`'s own
    /// when it lies inside).
    fn closest(&self, corners: [[f64; 2]; 3], p: [f64; 2]) -> (f64, [f64; 3]) {
        let bary = self.barycentric(p);
        if within_tolerance(&bary) {
            return (0.0, bary);
        }
        let mut best = (f64::INFINITY, bary);
        for (i, j) in [(0, 1), (1, 2), (2, 0)] {
            let (a, b) = (corners[i], corners[j]);
            let s = segment_parameter(p, a, b);
            let q = [a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1])];
            let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
            if d2 < best.0 {
                let mut l = [0.0; 3];
                l[i] = 1.0 - s;
                l[j] = s;
                best = (d2, l);
            }
        }
        best
    }

    #[cfg(test)]
    fn contains_point(&self, point: [f64; 2]) -> bool {
        within_tolerance(&self.barycentric(point))
    }
}

/// Whether barycentric coordinates place their point in the triangle, to [`BARY_TOL`].
fn within_tolerance(bary: &[f64; 3]) -> bool {
    bary.iter().all(|&l| l >= -BARY_TOL)
}

/// Point location by a uniform grid of buckets over the mesh's bounding box: each cell
/// lists the triangles whose bounding box overlaps it, cells of about a quarter of a
/// triangle pair's area, so a query computes its cell and tests the few triangles listed
/// there. A whole query on case1 takes 101 ns this way against 365 ns with an R*-tree
/// descent (`cargo bench --profile dev --bench plan -- field_query`).
#[derive(Debug, Clone)]
pub(crate) struct TriangleGrid {
    pub(crate) entries: Vec<TriangleEntry>,
    origin: [f64; 2],
    /// Side of a cell, metres.
    cell_m: f64,
    /// Cells along x and y.
    dims: [usize; 2],
    /// Offsets of each cell's triangles in `items` (compressed rows, `cells + 1`).
    start: Vec<u32>,
    /// Indices into `entries`, cell by cell, ascending within a cell.
    items: Vec<u32>,
}

impl TriangleGrid {
    pub(crate) fn new(mesh: &Mesh) -> Self {
        let corners: Vec<[[f64; 2]; 3]> =
            (0..mesh.triangles.len()).map(|t| mesh.corners(t)).collect();
        let entries: Vec<TriangleEntry> = corners
            .iter()
            .enumerate()
            .map(|(t, &c)| TriangleEntry::new(t as u32, c))
            .collect();
        let envelopes: Vec<AABB<[f64; 2]>> = corners
            .iter()
            .map(|c| AABB::from_points(c.iter()))
            .collect();
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for e in &envelopes {
            let (a, b) = (e.lower(), e.upper());
            for k in 0..2 {
                lo[k] = lo[k].min(a[k]);
                hi[k] = hi[k].max(b[k]);
            }
        }
        if entries.is_empty() {
            lo = [0.0; 2];
            hi = [0.0; 2];
        }
        let size = [(hi[0] - lo[0]).max(0.0), (hi[1] - lo[1]).max(0.0)];
        let area = (size[0] * size[1]).max(f64::MIN_POSITIVE);
        let cell_m = (0.5 * area / entries.len().max(1) as f64)
            .sqrt()
            .max(1e-9 * size[0].max(size[1]))
            .max(f64::MIN_POSITIVE);
        let dims = size.map(|s| ((s / cell_m).ceil() as usize).clamp(1, 1 << 14));
        let cell_of = |p: [f64; 2]| {
            let c =
                |k: usize| (((p[k] - lo[k]) / cell_m).floor().max(0.0) as usize).min(dims[k] - 1);
            [c(0), c(1)]
        };
        let mut counts = vec![0u32; dims[0] * dims[1] + 1];
        let mut ranges = Vec::with_capacity(entries.len());
        for e in &envelopes {
            let (a, b) = (cell_of(e.lower()), cell_of(e.upper()));
            for y in a[1]..=b[1] {
                for x in a[0]..=b[0] {
                    counts[y * dims[0] + x + 1] += 1;
                }
            }
            ranges.push((a, b));
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let start = counts.clone();
        let mut items = vec![0u32; counts[counts.len() - 1] as usize];
        let mut next = counts;
        for (t, (a, b)) in ranges.into_iter().enumerate() {
            for y in a[1]..=b[1] {
                for x in a[0]..=b[0] {
                    let slot = &mut next[y * dims[0] + x];
                    items[*slot as usize] = t as u32;
                    *slot += 1;
                }
            }
        }
        Self {
            entries,
            origin: lo,
            cell_m,
            dims,
            start,
            items,
        }
    }

    /// A triangle containing `p` (to [`BARY_TOL`]), the lowest index among those listed
    /// in `p`'s cell, with `p`'s barycentric coordinates in it; `None` outside the mesh.
    pub(crate) fn locate(&self, p: [f64; 2]) -> Option<(&TriangleEntry, [f64; 3])> {
        let mut cell = [0usize; 2];
        for k in 0..2 {
            let c = ((p[k] - self.origin[k]) / self.cell_m).floor();
            // A point a hair outside the bounding box may still be on a boundary edge.
            if !(c >= -1.0 && c <= self.dims[k] as f64) {
                return None;
            }
            cell[k] = (c.max(0.0) as usize).min(self.dims[k] - 1);
        }
        let i = cell[1] * self.dims[0] + cell[0];
        let (a, b) = (self.start[i] as usize, self.start[i + 1] as usize);
        self.items[a..b].iter().find_map(|&t| {
            let e = &self.entries[t as usize];
            let bary = e.barycentric(p);
            within_tolerance(&bary).then_some((e, bary))
        })
    }

    /// As [`TriangleGrid::locate`] in `mesh` (the mesh this grid was made of), and for a
    /// point outside it the triangle nearest to it with the barycentric coordinates of
    /// its closest point (a node of a finer mesh of the same domain can lie a little
    /// outside a coarser one where the boundary is curved). `None` only for an empty
    /// mesh.
    pub(crate) fn locate_or_nearest(&self, mesh: &Mesh, p: [f64; 2]) -> Option<(u32, [f64; 3])> {
        if let Some((e, bary)) = self.locate(p) {
            return Some((e.index, bary));
        }
        let cell = |k: usize| {
            let c = ((p[k] - self.origin[k]) / self.cell_m).floor();
            (c.max(0.0) as usize).min(self.dims[k] - 1)
        };
        let (cx, cy) = (cell(0), cell(1));
        let mut best: Option<(f64, u32, [f64; 3])> = None;
        let max_ring = self.dims[0].max(self.dims[1]);
        let mut found_at: Option<usize> = None;
        for ring in 0..=max_ring {
            // One ring beyond the first hit: a nearer triangle may be listed only there.
            if found_at.is_some_and(|r| ring > r + 1) {
                break;
            }
            let (x0, x1) = (cx.saturating_sub(ring), (cx + ring).min(self.dims[0] - 1));
            let (y0, y1) = (cy.saturating_sub(ring), (cy + ring).min(self.dims[1] - 1));
            for y in y0..=y1 {
                for x in x0..=x1 {
                    let on_ring = x == x0 || x == x1 || y == y0 || y == y1;
                    if !on_ring {
                        continue;
                    }
                    let i = y * self.dims[0] + x;
                    let (a, b) = (self.start[i] as usize, self.start[i + 1] as usize);
                    for &t in &self.items[a..b] {
                        let e = &self.entries[t as usize];
                        let (d2, bary) = e.closest(mesh.corners(e.index as usize), p);
                        if best.is_none_or(|(b2, _, _)| d2 < b2) {
                            best = Some((d2, e.index, bary));
                            found_at.get_or_insert(ring);
                        }
                    }
                }
            }
        }
        best.map(|(_, t, bary)| (t, bary))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_location_finds_a_containing_triangle_exactly_when_one_exists() {
        // An irregular mesh (the square grid with its nodes jittered), probed at random
        // points, at every node and at edge midpoints, inside and outside.
        let mut mesh = crate::mesh::structured_grid(1.0, 1.0, 9, 9);
        for (i, p) in mesh.nodes.iter_mut().enumerate() {
            if !(p[0] == 0.0 || p[0] == 1.0 || p[1] == 0.0 || p[1] == 1.0) {
                p[0] += 0.02 * ((i * 37 % 11) as f64 / 11.0 - 0.5);
                p[1] += 0.02 * ((i * 53 % 13) as f64 / 13.0 - 0.5);
            }
        }
        let grid = TriangleGrid::new(&mesh);
        let entries = &grid.entries;
        let mut probes: Vec<[f64; 2]> = mesh.nodes.clone();
        probes.extend(mesh.edges.iter().map(|e| {
            let (a, b) = (mesh.nodes[e[0] as usize], mesh.nodes[e[1] as usize]);
            [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])]
        }));
        let mut x = 0.123_f64;
        for _ in 0..2000 {
            x = (x * 9301.0 + 49297.0) % 233280.0;
            let u = x / 233280.0;
            x = (x * 9301.0 + 49297.0) % 233280.0;
            probes.push([1.3 * u - 0.15, 1.3 * (x / 233280.0) - 0.15]);
        }
        for p in probes {
            let any = entries.iter().any(|e| e.contains_point(p));
            match grid.locate(p) {
                Some((e, _)) => {
                    assert!(e.contains_point(p), "{p:?}: located a triangle without it")
                }
                None => assert!(!any, "{p:?}: inside a triangle but not located"),
            }
        }
    }

    #[test]
    fn a_point_outside_the_mesh_takes_the_closest_point_of_the_nearest_triangle() {
        let mesh = crate::mesh::structured_grid(1.0, 1.0, 5, 5);
        let grid = TriangleGrid::new(&mesh);
        for (p, expect) in [
            ([1.2, 0.5], [1.0, 0.5]),
            ([-0.1, -0.3], [0.0, 0.0]),
            ([0.37, 1.05], [0.37, 1.0]),
            ([2.5, 3.0], [1.0, 1.0]),
        ] {
            let (t, bary) = grid.locate_or_nearest(&mesh, p).expect("a triangle");
            let c = mesh.corners(t as usize);
            let q = [0, 1].map(|k| (0..3).map(|v| bary[v] * c[v][k]).sum::<f64>());
            assert!(bary.iter().all(|&l| l >= -1e-12), "{p:?}: {bary:?}");
            assert!(
                (q[0] - expect[0]).abs() < 1e-12 && (q[1] - expect[1]).abs() < 1e-12,
                "{p:?} → {q:?}, expected {expect:?}"
            );
        }
        let inside = [0.31, 0.62];
        let (t, bary) = grid.locate_or_nearest(&mesh, inside).expect("a triangle");
        let c = mesh.corners(t as usize);
        let q = [0, 1].map(|k| (0..3).map(|v| bary[v] * c[v][k]).sum::<f64>());
        assert!((q[0] - inside[0]).abs() < 1e-12 && (q[1] - inside[1]).abs() < 1e-12);
    }
}
