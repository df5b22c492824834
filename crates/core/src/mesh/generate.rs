//! Mesh generation: a constrained Delaunay triangulation of a polygon set, refined by
//! spade (Ruppert/Chew) to an angle bound and an edge length, with every cotangent
//! weight nonnegative.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};

use geo::{Area, LineString, MultiPolygon, Polygon};
use spade::handles::{FixedFaceHandle, InnerTag};
use spade::{
    AngleLimit, ConstrainedDelaunayTriangulation, Point2, RefinementParameters, Triangulation,
};

use super::{Mesh, MeshError, COT_TOLERANCE};

/// How finely to mesh.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MeshOptions {
    /// Target longest edge, metres (default 0.05). Boundary segments are split to at
    /// most this length and no triangle is larger than the equilateral one of this edge.
    pub max_edge_m: f64,
    /// Smallest angle refinement aims for, degrees (default 28; spade terminates
    /// reliably up to about 30). Acute corners of the input itself stay as they are.
    pub min_angle_deg: f64,
}

/// Default [`MeshOptions::max_edge_m`], metres.
pub const DEFAULT_MAX_EDGE_M: f64 = 0.05;
/// Default [`MeshOptions::min_angle_deg`], degrees.
pub const DEFAULT_MIN_ANGLE_DEG: f64 = 28.0;
/// How many times encroached boundary edges left by spade are split by hand and the
/// triangulation refined again before giving up.
const MAX_ENCROACHMENT_ROUNDS: usize = 8;

impl Default for MeshOptions {
    fn default() -> Self {
        Self {
            max_edge_m: DEFAULT_MAX_EDGE_M,
            min_angle_deg: DEFAULT_MIN_ANGLE_DEG,
        }
    }
}

type Cdt = ConstrainedDelaunayTriangulation<Point2<f64>>;

/// Meshes `space` (exteriors and holes of every polygon) with triangles whose edges
/// are about `opts.max_edge_m` long, angles at least about `opts.min_angle_deg`
/// (except at acute input corners), every interior edge locally Delaunay and every
/// boundary edge's opposite angle at most 90°: all cotangent weights are >= 0.
///
/// When refinement cannot finish on `space` (almost always a passage far narrower than
/// an edge, where an inflated obstacle grazes a wall), passages narrower than 4 % of the
/// edge are closed and `space` meshed again: [`generate_with_space`] says which space
/// the mesh covers.
pub fn generate(space: &MultiPolygon<f64>, opts: &MeshOptions) -> Result<Mesh, MeshError> {
    generate_with_space(space, opts).map(|(mesh, _)| mesh)
}

/// [`generate`], with the space the mesh covers: `space` itself, or `space` with its
/// narrow passages closed.
pub fn generate_with_space<'a>(
    space: &'a MultiPolygon<f64>,
    opts: &MeshOptions,
) -> Result<(Mesh, Cow<'a, MultiPolygon<f64>>), MeshError> {
    if !(opts.max_edge_m.is_finite() && opts.max_edge_m > 0.0) {
        return Err(MeshError::Triangulation(format!(
            "max_edge_m must be positive and finite, got {}",
            opts.max_edge_m
        )));
    }
    if !(opts.min_angle_deg >= 0.0 && opts.min_angle_deg <= 34.0) {
        return Err(MeshError::Triangulation(format!(
            "min_angle_deg must lie in [0, 34], got {}",
            opts.min_angle_deg
        )));
    }
    let min_edge = SHORTEST_EDGE_FRACTION * opts.max_edge_m;
    let space = without_stubs(space, min_edge, Bevels::Keep);
    // Out of budget, still encroached or crossing: all come from slivers of free space, so the
    // second attempt closes passages narrower than 2 · NARROW_FRACTION of an edge, and
    // the tips of acute corners of free space where they are that narrow.
    match refine(&space, opts) {
        Ok(mesh) => return Ok((mesh, space)),
        Err(Refinement::Failed(e)) => return Err(e),
        Err(_) => {}
    }
    let delta = NARROW_FRACTION * opts.max_edge_m;
    let opened = without_narrow_passages(&space, delta);
    let opened = without_stubs(&opened, min_edge, Bevels::Merge).into_owned();
    let narrow = 2.0 * delta;
    let last = match refine(&opened, opts) {
        Ok(mesh) => return Ok((mesh, Cow::Owned(opened))),
        Err(Refinement::Failed(e) | Refinement::Crossing(e)) => return Err(e),
        Err(other) => other,
    };
    Err(MeshError::Triangulation(match last {
        Refinement::OutOfBudget(budget) => format!(
            "refinement ran out of its {budget} extra vertices, also with passages \
             narrower than {narrow:.4} m closed"
        ),
        _ => format!(
            "boundary edges still encroached after {MAX_ENCROACHMENT_ROUNDS} rounds of \
             splitting, also with passages narrower than {narrow:.4} m closed"
        ),
    }))
}

/// Passages of free space narrower than twice this fraction of the target edge are
/// closed when refinement cannot finish without: a robot centre with under 2 % of an
/// edge of clearance on either side could not use them anyway.
const NARROW_FRACTION: f64 = 0.02;

/// Why one refinement attempt stopped.
enum Refinement {
    /// Spade needed more vertices than the budget (this many).
    OutOfBudget(usize),
    /// Boundary edges stayed encroached after [`MAX_ENCROACHMENT_ROUNDS`] rounds of
    /// splitting (seen where a sliver of free space runs between two boundary pieces).
    StillEncroached,
    /// Boundary segments of different rings cross: merging a stub cut across a passage
    /// narrower than the stub (a ring is only kept clear of itself).
    Crossing(MeshError),
    /// Anything else.
    Failed(MeshError),
}

impl From<MeshError> for Refinement {
    fn from(e: MeshError) -> Self {
        Self::Failed(e)
    }
}

/// `space` opened by `delta` (shrunk with mitred corners, grown back with round ones):
/// passages and slivers narrower than `2 delta` vanish, and so do the tips of acute
/// corners of free space where they are that narrow (a mitred regrowth would restore
/// them: a 4° wedge between a tilted obstacle's side and a wall stays encroached however
/// often its edges are split). Everything else keeps its shape, convex corners rounded
/// with radius `delta`. Of each polygon only the largest piece is kept: the others hung
/// on it by a closed passage, so nothing could reach them any more.
fn without_narrow_passages(space: &MultiPolygon<f64>, delta: f64) -> MultiPolygon<f64> {
    use geo::algorithm::buffer::{BufferStyle, LineJoin};
    use geo::Buffer;
    // Mitred up to the sharpest corner i_overlay allows (1.8°): a round join here would
    // put a small arc at every vertex of an inflated obstacle's polygonised arc.
    let shrink = BufferStyle::new(-delta).line_join(LineJoin::Miter(0.01 * std::f64::consts::PI));
    // Arcs in steps of 1/16 turn, every one at a convex corner of free space, where
    // the stubs they leave merge away.
    let grow = BufferStyle::new(delta).line_join(LineJoin::Round(std::f64::consts::PI / 8.0));
    let pieces = space.0.iter().filter_map(|polygon| {
        polygon
            .buffer_with_style(shrink.clone())
            .buffer_with_style(grow.clone())
            .0
            .into_iter()
            .max_by(|a, b| a.unsigned_area().total_cmp(&b.unsigned_area()))
    });
    MultiPolygon::new(pieces.collect())
}

/// One constrained triangulation and refinement of `space`.
fn refine(space: &MultiPolygon<f64>, opts: &MeshOptions) -> Result<Mesh, Refinement> {
    let (mut vertices, mut constraints) = boundary_loops(space, opts.max_edge_m);
    if constraints.is_empty() {
        return Err(MeshError::Triangulation("the space to mesh is empty".into()).into());
    }
    let max_area = 0.25 * 3f64.sqrt() * opts.max_edge_m * opts.max_edge_m;
    // Room for the interior nodes (about two triangles of max_area per node, and
    // refinement makes them smaller) plus boundary splits.
    let budget = (8.0 * space.unsigned_area() / max_area) as usize + 20 * vertices.len() + 1000;
    for _ in 0..MAX_ENCROACHMENT_ROUNDS {
        let mut conflict = None;
        let mut cdt = Cdt::try_bulk_load_cdt(vertices.clone(), constraints.clone(), |e| {
            conflict.get_or_insert(e);
        })
        .map_err(|e| MeshError::Triangulation(format!("{e:?}")))?;
        if let Some([a, b]) = conflict {
            return Err(Refinement::Crossing(MeshError::Triangulation(format!(
                "boundary segments cross near {:?} - {:?}",
                vertices[a], vertices[b]
            ))));
        }
        let result = cdt.refine(
            RefinementParameters::new()
                .with_angle_limit(AngleLimit::from_deg(opts.min_angle_deg))
                .with_max_allowed_area(max_area)
                .with_max_additional_vertices(budget)
                .exclude_outer_faces(true),
        );
        if !result.refinement_complete {
            return Err(Refinement::OutOfBudget(budget));
        }
        let excluded: HashSet<FixedFaceHandle<InnerTag>> =
            result.excluded_faces.into_iter().collect();
        let encroached = encroached_constraints(&cdt, &excluded);
        if encroached.is_empty() {
            let (nodes, triangles) = inner_triangles(&cdt, &excluded);
            return Ok(Mesh::from_triangles(nodes, triangles)?);
        }
        (vertices, constraints) = split_constraints(&cdt, &encroached);
    }
    Err(Refinement::StillEncroached)
}

/// Every ring of `space`, resampled so no segment exceeds `max_edge`, as deduplicated
/// vertices and constraint edges.
fn boundary_loops(space: &MultiPolygon<f64>, max_edge: f64) -> (Vec<Point2<f64>>, Vec<[usize; 2]>) {
    let mut vertices = Vec::new();
    let mut index: HashMap<(u64, u64), usize> = HashMap::new();
    let mut constraints = Vec::new();
    let mut id = |x: f64, y: f64, vertices: &mut Vec<Point2<f64>>| {
        *index.entry((x.to_bits(), y.to_bits())).or_insert_with(|| {
            vertices.push(Point2::new(x, y));
            vertices.len() - 1
        })
    };
    let rings = space
        .0
        .iter()
        .flat_map(|p| std::iter::once(p.exterior()).chain(p.interiors()));
    for ring in rings {
        let ring_ids = resample(ring, max_edge)
            .into_iter()
            .map(|[x, y]| id(x, y, &mut vertices))
            .collect::<Vec<_>>();
        let n = ring_ids.len();
        if n < 3 {
            continue;
        }
        for k in 0..n {
            let (a, b) = (ring_ids[k], ring_ids[(k + 1) % n]);
            if a != b {
                constraints.push([a, b]);
            }
        }
    }
    (vertices, constraints)
}

/// Edges shorter than this fraction of the target edge are merged away before meshing:
/// where an inflated obstacle's arc meets a wall or another arc, polygon offsetting leaves
/// stubs a fraction of a millimetre long, and refining down to them would take more
/// vertices than the budget (or forever). Moves the boundary by at most 2 mm at 0.1 m.
const SHORTEST_EDGE_FRACTION: f64 = 0.02;

/// `space` with its ring edges shorter than `min_len` merged away ([`ring_without_stubs`]);
/// borrowed when there was none. The result lies inside `space`, but for the merged
/// bevels of [`Bevels::Merge`] (under 9 µm outside it).
fn without_stubs(
    space: &MultiPolygon<f64>,
    min_len: f64,
    bevels: Bevels,
) -> Cow<'_, MultiPolygon<f64>> {
    let ring = |r: &LineString<f64>, free_inside: bool| {
        let mut kept: LineString<f64> = ring_without_stubs(r, min_len, free_inside, bevels)
            .into_iter()
            .map(|[x, y]| (x, y))
            .collect();
        kept.close();
        kept
    };
    let cleaned = MultiPolygon::new(
        space
            .0
            .iter()
            .map(|p| {
                Polygon::new(
                    ring(p.exterior(), true),
                    p.interiors().iter().map(|h| ring(h, false)).collect(),
                )
            })
            .collect(),
    );
    if cleaned == *space {
        Cow::Borrowed(space)
    } else {
        Cow::Owned(cleaned)
    }
}

/// The ring's vertices (open) with each edge shorter than `min_len` merged away by
/// dropping an endpoint at which the free space (inside the ring when `free_inside`) is
/// convex: the new edge then cuts a sliver off the free space, never adds to it. An edge
/// between two reflex vertices stays; so does a ring that would fall below three.
fn ring_without_stubs(
    ring: &LineString<f64>,
    min_len: f64,
    free_inside: bool,
    bevels: Bevels,
) -> Vec<[f64; 2]> {
    let mut points: Vec<[f64; 2]> = ring.0.iter().map(|c| [c.x, c.y]).collect();
    if points.len() > 1 && points.first() == points.last() {
        points.pop();
    }
    let n = points.len();
    let twice_area: f64 = (0..n)
        .map(|k| {
            let (a, b) = (points[k], points[(k + 1) % n]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum();
    // Free space lies left of the ring's direction when this is positive.
    let free_left = (twice_area > 0.0) == free_inside;
    loop {
        let n = points.len();
        if n <= 3 {
            return points;
        }
        let at = |k: usize| points[k % n];
        // Twice the area cut off by dropping vertex k, when that cuts free space away
        // (a convex or straight vertex), else None.
        let cut = |k: usize| {
            let (p, v, q) = (at(k + n - 1), at(k), at(k + 1));
            let turn = (v[0] - p[0]) * (q[1] - v[1]) - (v[1] - p[1]) * (q[0] - v[0]);
            let turn = if free_left { turn } else { -turn };
            (turn >= 0.0).then_some(turn)
        };
        // Whether the boundary turns by less than BEVEL_MAX_TURN_DEG at vertex k.
        let slight = |k: usize| {
            let (p, v, q) = (at(k + n - 1), at(k), at(k + 1));
            let (u, w) = ([v[0] - p[0], v[1] - p[1]], [q[0] - v[0], q[1] - v[1]]);
            let turn = (u[0] * w[1] - u[1] * w[0]).atan2(u[0] * w[0] + u[1] * w[1]);
            turn.abs() < BEVEL_MAX_TURN_DEG.to_radians()
        };
        let drop = (0..n).find_map(|k| {
            let (a, b) = (at(k), at(k + 1));
            let length = (b[0] - a[0]).hypot(b[1] - a[1]);
            if length >= min_len {
                return None;
            }
            match (cut(k), cut(k + 1)) {
                (Some(x), Some(y)) if y < x => Some(Merge::Drop((k + 1) % n)),
                (Some(_), _) => Some(Merge::Drop(k)),
                (None, Some(_)) => Some(Merge::Drop((k + 1) % n)),
                (None, None)
                    if matches!(bevels, Bevels::Merge)
                        && length < BEVEL_FRACTION * min_len
                        && slight(k)
                        && slight(k + 1) =>
                {
                    Some(Merge::Midpoint(k))
                }
                (None, None) => None,
            }
        });
        match drop {
            Some(Merge::Drop(k)) => {
                points.remove(k);
            }
            Some(Merge::Midpoint(k)) => {
                let (a, b) = (at(k), at(k + 1));
                points[k] = [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])];
                points.remove((k + 1) % n);
            }
            None => return points,
        }
    }
}

/// How [`ring_without_stubs`] merges a stub.
enum Merge {
    /// Drop this vertex (a convex or straight one).
    Drop(usize),
    /// Replace the stub from this vertex to the next (both reflex) by its midpoint.
    Midpoint(usize),
}

/// Whether [`without_stubs`] also merges bevels: stubs between two reflex vertices
/// shorter than [`BEVEL_FRACTION`] of the shortest edge kept, where the boundary turns
/// by less than [`BEVEL_MAX_TURN_DEG`] at both ends, are replaced by their midpoint.
/// Polygon offsetting bevels the slight turns of an inflated obstacle's polygonised arc
/// into such pairs (nanometres to a tenth of a millimetre apart), which refinement would
/// otherwise chase. Only the opened space of the second attempt has them; the merge
/// moves the boundary into the inflation margin by at most half the stub times the sine
/// of the turn: under 9 µm at the 0.1 m edge.
#[derive(Debug, Clone, Copy)]
enum Bevels {
    Keep,
    Merge,
}

/// See [`Bevels`]: 0.1 mm at the 0.1 m edge.
const BEVEL_FRACTION: f64 = 0.05;
/// See [`Bevels`], degrees.
const BEVEL_MAX_TURN_DEG: f64 = 10.0;

/// The open ring's points with each segment split evenly into pieces <= max_edge.
fn resample(ring: &LineString<f64>, max_edge: f64) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    for line in ring.lines() {
        let (a, b) = (line.start, line.end);
        let length = (b.x - a.x).hypot(b.y - a.y);
        let pieces = (length / max_edge).ceil().max(1.0) as usize;
        for j in 0..pieces {
            let t = j as f64 / pieces as f64;
            out.push([a.x + t * (b.x - a.x), a.y + t * (b.y - a.y)]);
        }
    }
    out
}

/// cot of the angle at `o` in triangle (a, o, b).
fn cot_at(o: Point2<f64>, a: Point2<f64>, b: Point2<f64>) -> f64 {
    let (u, v) = ([a.x - o.x, a.y - o.y], [b.x - o.x, b.y - o.y]);
    (u[0] * v[0] + u[1] * v[1]) / (u[0] * v[1] - u[1] * v[0]).abs()
}

/// Constraint edges whose inner-side opposite angle exceeds 90°.
fn encroached_constraints(
    cdt: &Cdt,
    excluded: &HashSet<FixedFaceHandle<InnerTag>>,
) -> Vec<[usize; 2]> {
    let mut out = Vec::new();
    for face in cdt.inner_faces() {
        if excluded.contains(&face.fix()) {
            continue;
        }
        for edge in face.adjacent_edges() {
            if !edge.as_undirected().data().is_constraint_edge() {
                continue;
            }
            let Some(o) = edge.opposite_vertex() else {
                continue;
            };
            if cot_at(o.position(), edge.from().position(), edge.to().position()) < -COT_TOLERANCE {
                out.push([edge.from().fix().index(), edge.to().fix().index()]);
            }
        }
    }
    out
}

/// All vertices and constraint edges of `cdt`, with each edge in `split` replaced by
/// its two halves.
fn split_constraints(cdt: &Cdt, split: &[[usize; 2]]) -> (Vec<Point2<f64>>, Vec<[usize; 2]>) {
    let mut vertices: Vec<Point2<f64>> = cdt.vertices().map(|v| v.position()).collect();
    let to_split: HashSet<[usize; 2]> = split.iter().map(|&[a, b]| [a.min(b), a.max(b)]).collect();
    let mut constraints = Vec::new();
    for edge in cdt.undirected_edges() {
        if !edge.data().is_constraint_edge() {
            continue;
        }
        let [a, b] = edge.vertices().map(|v| v.fix().index());
        if to_split.contains(&[a.min(b), a.max(b)]) {
            let (pa, pb) = (vertices[a], vertices[b]);
            vertices.push(Point2::new(0.5 * (pa.x + pb.x), 0.5 * (pa.y + pb.y)));
            let m = vertices.len() - 1;
            constraints.push([a, m]);
            constraints.push([m, b]);
        } else {
            constraints.push([a, b]);
        }
    }
    (vertices, constraints)
}

/// The inner faces as a compact node list and triangles.
fn inner_triangles(
    cdt: &Cdt,
    excluded: &HashSet<FixedFaceHandle<InnerTag>>,
) -> (Vec<[f64; 2]>, Vec<[u32; 3]>) {
    let mut renumber: HashMap<usize, u32> = HashMap::new();
    let mut nodes = Vec::new();
    let mut triangles = Vec::new();
    for face in cdt.inner_faces() {
        if excluded.contains(&face.fix()) {
            continue;
        }
        let tri = face.vertices().map(|v| {
            *renumber.entry(v.fix().index()).or_insert_with(|| {
                let p = v.position();
                nodes.push([p.x, p.y]);
                (nodes.len() - 1) as u32
            })
        });
        triangles.push(tri);
    }
    (nodes, triangles)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ring(points: &[[f64; 2]]) -> LineString<f64> {
        let mut ring: LineString<f64> = points.iter().map(|&[x, y]| (x, y)).collect();
        ring.close();
        ring
    }

    #[test]
    fn stubs_shorter_than_the_limit_are_merged_and_only_free_space_is_cut() {
        use geo::Contains;
        let square_with_stubs = ring(&[
            [0.0, 0.0],
            [1.0, 0.0],
            [1.0005, 0.0004],
            [1.0, 1.0],
            [0.0, 1.0],
            [0.0, 0.0005],
        ]);
        for free_inside in [true, false] {
            let kept = ring_without_stubs(&square_with_stubs, 0.002, free_inside, Bevels::Keep);
            let n = kept.len();
            let shortest = (0..n)
                .map(|k| {
                    (kept[(k + 1) % n][0] - kept[k][0]).hypot(kept[(k + 1) % n][1] - kept[k][1])
                })
                .fold(f64::INFINITY, f64::min);
            if free_inside {
                // Every stub has a convex end seen from inside.
                assert!(shortest >= 0.002, "{kept:?}");
            } else {
                // Seen from outside, the spike's ends are both reflex: it stays.
                assert_eq!(n, 5, "{kept:?}");
            }
            let before = Polygon::new(square_with_stubs.clone(), vec![]);
            let after = Polygon::new(ring(&kept), vec![]);
            // Free inside: the merged ring lies inside; free outside (a hole): around.
            let (outer, inner) = if free_inside {
                (&before, &after)
            } else {
                (&after, &before)
            };
            let slack = geo::Scale::scale(outer, 1.0 + 1e-12);
            assert!(slack.contains(inner), "{free_inside}: {kept:?}");
        }
    }

    #[test]
    fn a_ring_too_small_to_merge_is_left_alone() {
        let tiny = ring(&[[0.0, 0.0], [0.001, 0.0], [0.0, 0.001]]);
        assert_eq!(ring_without_stubs(&tiny, 0.01, true, Bevels::Keep).len(), 3);
    }

    #[test]
    fn a_passage_far_narrower_than_an_edge_is_closed_rather_than_refined_forever() {
        use geo::BooleanOps;
        // A 1.6 m long block 0.05 mm above the floor of a 2 m × 1 m room, meshed at 0.1 m.
        let room = Polygon::new(
            ring(&[[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]]),
            vec![],
        );
        let block = Polygon::new(
            ring(&[[0.2, 0.00005], [1.8, 0.00005], [1.8, 0.5], [0.2, 0.5]]),
            vec![],
        );
        let space = MultiPolygon::new(vec![room]).difference(&MultiPolygon::new(vec![block]));
        let opts = MeshOptions {
            max_edge_m: 0.1,
            ..MeshOptions::default()
        };
        let (mesh, meshed) = generate_with_space(&space, &opts).expect("meshes");
        assert!(matches!(meshed, Cow::Owned(_)), "the passage was closed");
        assert!(mesh.nodes.len() < 2000, "{} nodes", mesh.nodes.len());
        let lost = space.unsigned_area() - meshed.unsigned_area();
        assert!(lost > 0.0 && lost < 1e-3, "area lost {lost} m²");
    }
}
