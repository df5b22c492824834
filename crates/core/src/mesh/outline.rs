//! The outline of a mesh: its boundary loops as a `geo` polygon set (counter-clockwise
//! exteriors, clockwise holes), and a coarser mesh of the same domain made from it, for
//! work that needs less resolution than the mesh has (the heat kernel's low eigenpairs,
//! see `features`).

use geo::{Area, Contains, Coord, LineString, MultiPolygon, Point, Polygon, Simplify, Winding};

use super::{generate, Mesh, MeshError, MeshOptions};

impl Mesh {
    /// The domain the mesh covers, as polygons made of its boundary edges; `None` when
    /// the boundary is not a set of disjoint simple loops (two loops meeting at a node).
    pub fn outline(&self) -> Option<MultiPolygon<f64>> {
        let n = self.node_count();
        // Each boundary edge directed with the domain on its left (triangles are
        // counter-clockwise): `next[a] = b`.
        let mut next: Vec<Option<u32>> = vec![None; n];
        for (tri, edges) in self.triangles.iter().zip(&self.triangle_edges) {
            for k in 0..3 {
                if self.boundary_edge[edges[k] as usize] {
                    let (a, b) = (tri[(k + 1) % 3], tri[(k + 2) % 3]);
                    if next[a as usize].replace(b).is_some() {
                        return None;
                    }
                }
            }
        }
        let mut seen = vec![false; n];
        let (mut exteriors, mut holes) = (Vec::new(), Vec::new());
        for start in 0..n {
            if seen[start] || next[start].is_none() {
                continue;
            }
            let mut ring = Vec::new();
            let mut v = start;
            while !seen[v] {
                seen[v] = true;
                let [x, y] = self.nodes[v];
                ring.push(Coord { x, y });
                v = next[v]? as usize;
            }
            if v != start {
                return None;
            }
            ring.push(ring[0]);
            let ring = LineString::new(ring);
            if ring.is_ccw() {
                exteriors.push(ring);
            } else {
                holes.push(ring);
            }
        }
        // Each exterior as a polygon (for the containment test), its area, its holes.
        let mut polygons: Vec<(Polygon<f64>, f64, Vec<LineString<f64>>)> = exteriors
            .into_iter()
            .map(|e| {
                let p = Polygon::new(e, Vec::new());
                let area = p.unsigned_area();
                (p, area, Vec::new())
            })
            .collect();
        for hole in holes {
            let probe = Point::from(hole.0[0]);
            // The hole's own vertices lie on no exterior, so the innermost exterior
            // holding one of its points is the one around it.
            let owner = polygons
                .iter_mut()
                .filter(|(p, _, _)| p.contains(&probe))
                .min_by(|a, b| a.1.total_cmp(&b.1))?;
            owner.2.push(hole);
        }
        Some(MultiPolygon::new(
            polygons
                .into_iter()
                .map(|(p, _, holes)| Polygon::new(p.into_inner().0, holes))
                .collect(),
        ))
    }

    /// A mesh of the same domain with edges up to `max_edge_m`: the outline with
    /// vertices closer than `max_edge_m / 100` to the line through their neighbours
    /// dropped (the straight walls' subdivisions and the finest steps along arcs),
    /// meshed again. `None` when the outline is not simple loops.
    pub fn coarsened(&self, max_edge_m: f64) -> Option<Result<Mesh, MeshError>> {
        let outline = self.outline()?.simplify(0.01 * max_edge_m);
        let opts = MeshOptions {
            max_edge_m,
            ..MeshOptions::default()
        };
        Some(generate(&outline, &opts))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_outline_of_a_mesh_with_a_hole_is_its_square_minus_the_hole() {
        let outer = LineString::from(vec![(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)]);
        let hole = LineString::from(vec![(0.5, 0.3), (0.5, 0.6), (0.9, 0.6), (0.9, 0.3)]);
        let space = MultiPolygon::new(vec![Polygon::new(outer, vec![hole])]);
        let mesh = generate(&space, &MeshOptions::default()).expect("meshes");
        let outline = mesh.outline().expect("simple loops");
        assert_eq!(outline.0.len(), 1);
        assert_eq!(outline.0[0].interiors().len(), 1);
        assert!((outline.unsigned_area() - (2.0 - 0.12)).abs() < 1e-9);
        let coarse = mesh.coarsened(0.2).expect("simple loops").expect("meshes");
        assert!(coarse.node_count() * 4 < mesh.node_count());
        let area: f64 = (0..coarse.triangles.len()).map(|t| coarse.area(t)).sum();
        assert!((area - (2.0 - 0.12)).abs() < 1e-9, "{area}");
    }

    #[test]
    fn two_loops_meeting_at_a_node_have_no_outline() {
        // Two triangles sharing only node 0.
        let nodes = vec![[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]];
        let mesh = Mesh::from_triangles(nodes, vec![[0, 1, 2], [0, 3, 4]]).expect("valid");
        assert!(mesh.outline().is_none());
    }
}
