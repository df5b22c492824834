//! Exact geodesic distance to the goal in a polygonal free space (uniform speed).
//!
//! Shortest paths in a polygonal domain are polylines that bend only at reflex vertices of
//! the boundary, wrapping around them (Lozano-Pérez & Wesley 1979). So: a visibility graph
//! on the reflex vertices and the goal centre, pruned to edges tangent at their polygon
//! vertices; Dijkstra from the goal centre; then each query point takes the minimum over the
//! graph vertices v it sees of |x − v| + d(v). Candidates are tried in order of that sum, so
//! the first visible one is the answer and most queries test one or two segments.
//!
//! Distance to the goal DISK is taken as (distance to its centre) − radius, clamped at 0. It
//! is exact when the disk holds no obstacle (the last leg then runs straight to the centre
//! through free space); where a wall cuts into the disk it can overestimate, by at most the
//! detour the wall forces inside the disk.
//!
//! Visibility uses tolerant predicates (lengths relative to the domain's size) so that a
//! segment touching a vertex or running along a wall is visible, while a segment that
//! enters an obstacle through a vertex, or leaves a boundary point into the obstacle, is not.

use std::collections::BinaryHeap;

use geo::{Area, MultiPolygon};
use rayon::prelude::*;
use rstar::{primitives::GeomWithData, primitives::Line, RTree, AABB};

use super::vec2::{cross, dist, dot, norm, sub};
use super::TargetError;
use crate::scene::{segment_parameter, Goal};

/// Relative tolerance of the visibility predicates, times the domain's bounding diagonal.
const RELATIVE_TOLERANCE: f64 = 1e-9;

/// Geodesic distance from each of `points` to the goal disk through `space` (uniform speed),
/// metres. Points that see no graph vertex (outside the free space, or in a pocket cut off
/// from the goal) are errors.
pub fn exact_geodesic(
    space: &MultiPolygon<f64>,
    goal: &Goal,
    points: &[[f64; 2]],
) -> Result<Vec<f64>, TargetError> {
    super::check_goal(goal)?;
    let map = VisibilityMap::new(space, goal.position)?;
    points
        .par_iter()
        .enumerate()
        .map_init(Vec::new, |order, (node, &x)| {
            map.distance_to_centre(x, order)
                .map(|d| (d - goal.radius_m).max(0.0))
                .ok_or(TargetError::Unreachable { node })
        })
        .collect()
}

/// A boundary vertex with its neighbours along a ring oriented free-side-left.
#[derive(Debug, Clone, Copy)]
struct RingVertex {
    at: [f64; 2],
    prev: [f64; 2],
    next: [f64; 2],
}

impl RingVertex {
    /// True when direction `d` from this vertex points strictly into the obstacle.
    fn blocks(&self, d: [f64; 2], angle_tol: f64) -> bool {
        let to_prev = sub(self.prev, self.at);
        let to_next = sub(self.next, self.at);
        // Free side is left of prev→at→next; the obstacle is the counter-clockwise sweep from
        // the direction to prev to the direction to next.
        let span = ccw_angle(to_prev, to_next);
        let a = ccw_angle(to_prev, d);
        a > angle_tol && a < span - angle_tol
    }

    /// True when the free-space angle here exceeds π (a vertex shortest paths bend at).
    fn is_reflex(&self) -> bool {
        cross(sub(self.at, self.prev), sub(self.next, self.at)) < 0.0
    }

    /// True when the line from `from` through this vertex leaves both ring neighbours on
    /// one side (within tolerance): only then can a shortest path bend here.
    fn is_tangent(&self, from: [f64; 2], tol: f64) -> bool {
        let d = sub(self.at, from);
        let len = norm(d);
        if len <= tol {
            return true;
        }
        let sp = cross(d, sub(self.prev, self.at)) / len;
        let sn = cross(d, sub(self.next, self.at)) / len;
        !((sp > tol && sn < -tol) || (sp < -tol && sn > tol))
    }
}

/// The free space's boundary, indexed, with the shortest-path graph from the goal centre.
struct VisibilityMap {
    vertices: Vec<RingVertex>,
    edges: RTree<GeomWithData<Line<[f64; 2]>, usize>>,
    /// Graph vertices: index into `vertices`, or `None` for the goal centre.
    graph: Vec<(Option<usize>, [f64; 2])>,
    /// Distance from each graph vertex to the goal centre.
    graph_distance: Vec<f64>,
    tol: f64,
}

impl VisibilityMap {
    fn new(space: &MultiPolygon<f64>, centre: [f64; 2]) -> Result<Self, TargetError> {
        let vertices = ring_vertices(space);
        if vertices.is_empty() {
            return Err(TargetError::EmptySpace);
        }
        let (lo, hi) = vertices.iter().fold(
            ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]),
            |(lo, hi), v| {
                (
                    [lo[0].min(v.at[0]), lo[1].min(v.at[1])],
                    [hi[0].max(v.at[0]), hi[1].max(v.at[1])],
                )
            },
        );
        let tol = RELATIVE_TOLERANCE * dist(lo, hi).max(f64::MIN_POSITIVE);
        let edges = RTree::bulk_load(
            vertices
                .iter()
                .enumerate()
                .map(|(i, v)| GeomWithData::new(Line::new(v.at, v.next), i))
                .collect(),
        );
        let mut graph: Vec<(Option<usize>, [f64; 2])> = vec![(None, centre)];
        graph.extend(
            vertices
                .iter()
                .enumerate()
                .filter(|(_, v)| v.is_reflex())
                .map(|(i, v)| (Some(i), v.at)),
        );
        let mut map = Self {
            vertices,
            edges,
            graph,
            graph_distance: Vec::new(),
            tol,
        };
        map.graph_distance = map.dijkstra();
        Ok(map)
    }

    /// Dijkstra over the tangent visibility graph from the goal centre (graph vertex 0).
    fn dijkstra(&self) -> Vec<f64> {
        let m = self.graph.len();
        let mut adjacency: Vec<Vec<(usize, f64)>> = vec![Vec::new(); m];
        for i in 0..m {
            for j in (i + 1)..m {
                let (vi, pi) = self.graph[i];
                let (vj, pj) = self.graph[j];
                let tangent_i = vi.is_none_or(|v| self.vertices[v].is_tangent(pj, self.tol));
                let tangent_j = vj.is_none_or(|v| self.vertices[v].is_tangent(pi, self.tol));
                if tangent_i && tangent_j && self.visible(pi, vi, pj, vj) {
                    let w = dist(pi, pj);
                    adjacency[i].push((j, w));
                    adjacency[j].push((i, w));
                }
            }
        }
        let mut d = vec![f64::INFINITY; m];
        d[0] = 0.0;
        let mut heap = BinaryHeap::new();
        heap.push(Entry(0.0, 0));
        while let Some(Entry(di, i)) = heap.pop() {
            if di > d[i] {
                continue;
            }
            for &(j, w) in &adjacency[i] {
                if di + w < d[j] {
                    d[j] = di + w;
                    heap.push(Entry(d[j], j));
                }
            }
        }
        d
    }

    /// Geodesic distance from `x` to the goal centre, if `x` sees any reached graph vertex.
    fn distance_to_centre(&self, x: [f64; 2], order: &mut Vec<(f64, usize)>) -> Option<f64> {
        order.clear();
        order.extend(
            self.graph
                .iter()
                .zip(&self.graph_distance)
                .enumerate()
                .filter(|(_, (_, d))| d.is_finite())
                .map(|(g, ((_, p), d))| (dist(x, *p) + d, g)),
        );
        order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        order.iter().find_map(|&(total, g)| {
            let (v, p) = self.graph[g];
            let tangent = v.is_none_or(|v| self.vertices[v].is_tangent(x, self.tol));
            (tangent && self.visible(x, None, p, v)).then_some(total)
        })
    }

    /// Whether the closed segment p–q lies in the closed free space. `pv`/`qv` name the
    /// boundary vertex an end sits on, when known.
    fn visible(&self, p: [f64; 2], pv: Option<usize>, q: [f64; 2], qv: Option<usize>) -> bool {
        let len = dist(p, q);
        if len <= self.tol {
            return true;
        }
        let tol = self.tol;
        let angle_tol = tol / len;
        let envelope = AABB::from_corners(
            [p[0].min(q[0]) - tol, p[1].min(q[1]) - tol],
            [p[0].max(q[0]) + tol, p[1].max(q[1]) + tol],
        );
        let pq = sub(q, p);
        for edge in self.edges.locate_in_envelope_intersecting(&envelope) {
            let i = edge.data;
            let a = self.vertices[i].at;
            let b = self.vertices[i].next;
            let ab = sub(b, a);
            let ab_len = norm(ab);
            // Signed distances of each segment's ends from the other's line.
            let oa = cross(pq, sub(a, p)) / len;
            let ob = cross(pq, sub(b, p)) / len;
            let op = cross(ab, sub(p, a)) / ab_len;
            let oq = cross(ab, sub(q, a)) / ab_len;
            let straddles = |x: f64, y: f64| (x > tol && y < -tol) || (x < -tol && y > tol);
            if straddles(oa, ob) && straddles(op, oq) {
                return false;
            }
            // Vertex a lies on the segment: the segment may not pass into the obstacle there.
            if Some(i) != pv && Some(i) != qv && point_segment_distance(a, p, q) <= tol {
                let vertex = &self.vertices[i];
                if dist(a, p) > tol && vertex.blocks(sub(p, a), angle_tol) {
                    return false;
                }
                if dist(a, q) > tol && vertex.blocks(sub(q, a), angle_tol) {
                    return false;
                }
            }
            // An end on the edge's interior may not leave into the obstacle (its right side).
            for (end, other, known) in [(p, q, pv), (q, p, qv)] {
                if known.is_none()
                    && dist(end, a) > tol
                    && dist(end, b) > tol
                    && point_segment_distance(end, a, b) <= tol
                    && cross(ab, sub(other, end)) / ab_len < -tol
                {
                    return false;
                }
            }
        }
        for (end, other, known) in [(p, q, pv), (q, p, qv)] {
            if let Some(v) = known {
                if self.vertices[v].blocks(sub(other, end), angle_tol) {
                    return false;
                }
            }
        }
        true
    }
}

/// Every ring vertex of `space`, each ring oriented so that free space lies to its left
/// (exteriors counter-clockwise, holes clockwise), repeated closing points dropped.
fn ring_vertices(space: &MultiPolygon<f64>) -> Vec<RingVertex> {
    let mut out = Vec::new();
    for polygon in &space.0 {
        let rings = std::iter::once((polygon.exterior(), true))
            .chain(polygon.interiors().iter().map(|r| (r, false)));
        for (ring, exterior) in rings {
            let mut pts: Vec<[f64; 2]> = ring.coords().map(|c| [c.x, c.y]).collect();
            pts.dedup();
            if pts.len() > 1 && pts.first() == pts.last() {
                pts.pop();
            }
            if pts.len() < 3 {
                continue;
            }
            let ccw = geo::Polygon::new(ring.clone(), vec![]).signed_area() > 0.0;
            if ccw != exterior {
                pts.reverse();
            }
            let n = pts.len();
            out.extend((0..n).map(|i| RingVertex {
                at: pts[i],
                prev: pts[(i + n - 1) % n],
                next: pts[(i + 1) % n],
            }));
        }
    }
    out
}

/// Dijkstra heap entry: smallest distance first (also the metrics' band dilation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Entry(pub(super) f64, pub(super) usize);
impl Eq for Entry {}
impl PartialOrd for Entry {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Entry {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        other.0.total_cmp(&self.0)
    }
}

/// Counter-clockwise angle from `from` to `to`, in [0, 2π).
fn ccw_angle(from: [f64; 2], to: [f64; 2]) -> f64 {
    let a = cross(from, to).atan2(dot(from, to));
    if a < 0.0 {
        a + std::f64::consts::TAU
    } else {
        a
    }
}

fn point_segment_distance(x: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let ab = sub(b, a);
    let s = segment_parameter(x, a, b);
    dist(x, [a[0] + s * ab[0], a[1] + s * ab[1]])
}

#[cfg(test)]
mod tests {
    use super::*;
    use geo::{polygon, MultiPolygon};

    /// A 4 m square room with a 1 m square pillar at [1, 2] × [1, 2].
    fn room_with_pillar() -> MultiPolygon<f64> {
        MultiPolygon(vec![polygon!(
            exterior: [(x: 0.0, y: 0.0), (x: 4.0, y: 0.0), (x: 4.0, y: 4.0), (x: 0.0, y: 4.0)],
            interiors: [[(x: 1.0, y: 1.0), (x: 2.0, y: 1.0), (x: 2.0, y: 2.0), (x: 1.0, y: 2.0)]],
        )])
    }

    #[test]
    fn pillar_corners_are_the_reflex_vertices() {
        let map = VisibilityMap::new(&room_with_pillar(), [0.5, 0.5]).expect("map");
        let mut reflex: Vec<[f64; 2]> = map.graph.iter().skip(1).map(|g| g.1).collect();
        reflex.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
        assert_eq!(reflex, vec![[1.0, 1.0], [1.0, 2.0], [2.0, 1.0], [2.0, 2.0]]);
    }

    #[test]
    fn diagonal_through_the_pillar_is_blocked_but_its_sides_are_not() {
        let map = VisibilityMap::new(&room_with_pillar(), [0.5, 0.5]).expect("map");
        let index = |p: [f64; 2]| map.vertices.iter().position(|v| v.at == p);
        // Corner to opposite corner through the pillar's inside.
        assert!(!map.visible([1.0, 1.0], index([1.0, 1.0]), [2.0, 2.0], index([2.0, 2.0])));
        // Corner to corner along a face.
        assert!(map.visible([1.0, 1.0], index([1.0, 1.0]), [2.0, 1.0], index([2.0, 1.0])));
        // Along a pillar face.
        assert!(map.visible([0.5, 1.0], None, [3.0, 1.0], None));
        // Grazing a corner from outside.
        assert!(map.visible([0.0, 2.0], None, [2.0, 0.0], None));
        // Through a corner into the pillar and out of the far face.
        assert!(!map.visible([0.5, 0.5], None, [1.5, 1.5], None));
        // From a point on the wall, into the free side and into the pillar.
        assert!(map.visible([1.5, 2.0], None, [1.5, 3.0], None));
        assert!(!map.visible([1.5, 2.0], None, [1.5, 1.5], None));
    }
}
