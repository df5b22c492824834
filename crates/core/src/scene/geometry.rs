//! Planar geometry of a scene: obstacle and arena polygons, their inflation by
//! `robot_radius + margin`, and the exact signed clearance to the true shapes.

use geo::algorithm::buffer::{BufferStyle, LineJoin};
use geo::{BooleanOps, Buffer, Coord, LineString, MultiPolygon, Polygon};

use super::{Obstacle, Point2, Scene};

/// Largest distance between a polygonized curve and the true curve, metres (0.5 mm).
///
/// Circles become circumscribed regular polygons (every edge tangent to the circle,
/// vertices at most this far outside it); rounded offset corners are traced on a
/// circle enlarged so that every chord stays outside the true arc. So a polygonized
/// obstacle covers the true one and exceeds it by at most this much.
pub const CHORD_TOLERANCE_M: f64 = 5e-4;

/// Extra distance every polygonized curve keeps outside the true one, metres, so
/// that the boolean operations' snapping to their integer grid (nanometres for a
/// room of a few metres) cannot pull a boundary point inside the true offset.
pub(crate) const SNAP_MARGIN_M: f64 = 1e-7;

/// Fewest sides of a circle polygon.
const MIN_CIRCLE_SIDES: usize = 8;

/// A regular polygon whose edges are tangent to a circle [`SNAP_MARGIN_M`] larger than
/// (center, radius): it covers the disk and its vertices lie at most
/// [`CHORD_TOLERANCE_M`] outside it.
pub(crate) fn circle_polygon(center: Point2, radius: f64) -> Polygon<f64> {
    // Edges tangent to the circle of radius a = r + SNAP_MARGIN_M; vertex radius
    // R = a / cos(pi / n) <= r + tol  <=>  n >= pi / acos(a / (r + tol)).
    let radius = radius + SNAP_MARGIN_M;
    let half_angle = (radius / (radius - SNAP_MARGIN_M + CHORD_TOLERANCE_M)).acos();
    let sides = ((std::f64::consts::PI / half_angle).ceil() as usize).max(MIN_CIRCLE_SIDES);
    let vertex_radius = radius / (std::f64::consts::PI / sides as f64).cos();
    let coords: Vec<Coord<f64>> = (0..sides)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / sides as f64;
            Coord {
                x: center[0] + vertex_radius * a.cos(),
                y: center[1] + vertex_radius * a.sin(),
            }
        })
        .collect();
    Polygon::new(LineString::new(coords), vec![])
}

/// A polygon from points (the ring is closed by `geo`).
pub(crate) fn polygon(points: &[Point2]) -> Polygon<f64> {
    Polygon::new(
        LineString::new(points.iter().map(|p| Coord { x: p[0], y: p[1] }).collect()),
        vec![],
    )
}

/// The four corners of a rotated rectangle, counter-clockwise.
pub(crate) fn rectangle_corners(center: Point2, size_m: [f64; 2], angle_deg: f64) -> Vec<Point2> {
    let (s, c) = angle_deg.to_radians().sin_cos();
    let (hx, hy) = (0.5 * size_m[0], 0.5 * size_m[1]);
    [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]
        .iter()
        .map(|q| {
            [
                center[0] + c * q[0] - s * q[1],
                center[1] + s * q[0] + c * q[1],
            ]
        })
        .collect()
}

/// The obstacle's true shape as a polygon (circles covered as in [`circle_polygon`]).
pub(crate) fn obstacle_polygon(obstacle: &Obstacle) -> Polygon<f64> {
    match obstacle {
        Obstacle::Circle { center, radius_m } => circle_polygon(*center, *radius_m),
        Obstacle::Rectangle {
            center,
            size_m,
            angle_deg,
        } => polygon(&rectangle_corners(*center, *size_m, *angle_deg)),
        Obstacle::Polygon { points } => polygon(points),
    }
}

/// Offsets a polygon by `distance` (> 0 grows, < 0 shrinks) with rounded corners
/// whose chords never cut inside the true offset curve.
///
/// The offset is taken at R' = |distance| + tol/2 with arc segments short enough
/// that each chord stays at least |distance| + tol/4 from its centre: the result covers
/// the exact offset region (grown) or lies inside it (shrunk), within tol.
fn offset(shape: &Polygon<f64>, distance: f64) -> MultiPolygon<f64> {
    let r = distance.abs();
    if r == 0.0 {
        return MultiPolygon::new(vec![shape.clone()]);
    }
    let r_out = r + 0.5 * CHORD_TOLERANCE_M;
    let r_chord = r + 0.25 * CHORD_TOLERANCE_M;
    // A chord spanning angle t on a circle of radius r_out is r_out cos(t/2) from the
    // centre; keep t <= 2 acos(r_chord / r_out). i_overlay takes the join as
    // (segment length / radius) = 2 sin(t/2) < t; 0.9 leaves room for its rounding.
    let max_turn = 2.0 * (r_chord / r_out).acos();
    let join = 0.9 * 2.0 * (0.5 * max_turn).sin();
    let style = BufferStyle::new(distance.signum() * r_out).line_join(LineJoin::Round(join));
    shape.buffer_with_style(style)
}

/// The obstacle grown by `inflation` (its Minkowski sum with that disk), covering it.
pub(crate) fn inflated_obstacle(obstacle: &Obstacle, inflation: f64) -> MultiPolygon<f64> {
    match obstacle {
        Obstacle::Circle { center, radius_m } => {
            MultiPolygon::new(vec![circle_polygon(*center, radius_m + inflation)])
        }
        _ => offset(&obstacle_polygon(obstacle), inflation),
    }
}

fn union_all(parts: impl Iterator<Item = MultiPolygon<f64>>) -> MultiPolygon<f64> {
    parts.fold(MultiPolygon::new(vec![]), |acc, p| acc.union(&p))
}

/// Arena minus the union of the true obstacles.
pub(crate) fn free_space(scene: &Scene) -> MultiPolygon<f64> {
    let arena = MultiPolygon::new(vec![polygon(&scene.arena)]);
    let obstacles = union_all(
        scene
            .obstacles
            .iter()
            .map(|o| MultiPolygon::new(vec![obstacle_polygon(o)])),
    );
    arena.difference(&obstacles)
}

/// Arena shrunk minus the obstacles grown, both by the scene's inflation.
pub(crate) fn config_space(scene: &Scene) -> MultiPolygon<f64> {
    let inflation = scene.inflation_m();
    let arena = offset(&polygon(&scene.arena), -inflation);
    let obstacles = union_all(
        scene
            .obstacles
            .iter()
            .map(|o| inflated_obstacle(o, inflation)),
    );
    arena.difference(&obstacles)
}

/// Axis-aligned bounds (min, max) of a point set.
pub(crate) fn bounds(points: &[Point2]) -> (Point2, Point2) {
    points.iter().fold(
        ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]),
        |(lo, hi), p| {
            (
                [lo[0].min(p[0]), lo[1].min(p[1])],
                [hi[0].max(p[0]), hi[1].max(p[1])],
            )
        },
    )
}

/// The parameter `t ∈ [0, 1]` of the point of the segment `a b` closest to `p`
/// (`a + t (b − a)`; 0 for a segment of zero length).
pub(crate) fn segment_parameter(p: Point2, a: Point2, b: Point2) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    if len2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

fn segment_distance(p: Point2, a: Point2, b: Point2) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let t = segment_parameter(p, a, b);
    (p[0] - a[0] - t * dx).hypot(p[1] - a[1] - t * dy)
}

/// Signed distance to a simple polygon's boundary: negative inside, positive outside.
pub(crate) fn polygon_signed_distance(p: Point2, points: &[Point2]) -> f64 {
    let n = points.len();
    let mut distance = f64::INFINITY;
    let mut inside = false;
    for i in 0..n {
        let a = points[i];
        let b = points[(i + 1) % n];
        distance = distance.min(segment_distance(p, a, b));
        // Crossing number: does the edge straddle the horizontal line through p,
        // crossing it right of p?
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]);
            if x > p[0] {
                inside = !inside;
            }
        }
    }
    if inside {
        -distance
    } else {
        distance
    }
}

/// Exact signed distance to one true obstacle: negative inside.
pub(crate) fn obstacle_signed_distance(obstacle: &Obstacle, p: Point2) -> f64 {
    match obstacle {
        Obstacle::Circle { center, radius_m } => {
            (p[0] - center[0]).hypot(p[1] - center[1]) - radius_m
        }
        Obstacle::Rectangle {
            center,
            size_m,
            angle_deg,
        } => {
            let (s, c) = angle_deg.to_radians().sin_cos();
            let (dx, dy) = (p[0] - center[0], p[1] - center[1]);
            // Into the rectangle's frame, folded into the first quadrant.
            let qx = (c * dx + s * dy).abs() - 0.5 * size_m[0];
            let qy = (-s * dx + c * dy).abs() - 0.5 * size_m[1];
            qx.max(0.0).hypot(qy.max(0.0)) + qx.max(qy).min(0.0)
        }
        Obstacle::Polygon { points } => polygon_signed_distance(p, points),
    }
}

/// Clearance to the true geometry: min of the distance inside the arena wall and the
/// distance to every obstacle; exact in free space, negative outside it.
pub(crate) fn clearance(scene: &Scene, p: Point2) -> f64 {
    scene
        .obstacles
        .iter()
        .map(|o| obstacle_signed_distance(o, p))
        .fold(-polygon_signed_distance(p, &scene.arena), f64::min)
}

#[cfg(test)]
mod tests {
    //! The polygonized shapes must cover the true ones by at most the chord tolerance,
    //! and the clearance must be the exact distance: both are checked against the
    //! closed-form distance on boundaries sampled densely.

    use super::*;
    use crate::scene::ClearanceMap;

    fn shipped() -> Vec<Scene> {
        crate::scene::SHIPPED_SCENES
            .iter()
            .map(|n| Scene::shipped(n).expect("ships").expect("valid"))
            .collect()
    }

    /// Points every `step` metres along every ring of `space`.
    fn boundary_samples(space: &MultiPolygon<f64>, step: f64) -> Vec<Point2> {
        let mut out = Vec::new();
        for poly in &space.0 {
            for ring in std::iter::once(poly.exterior()).chain(poly.interiors()) {
                for line in ring.lines() {
                    let len = (line.end.x - line.start.x).hypot(line.end.y - line.start.y);
                    let n = (len / step).ceil().max(1.0) as usize;
                    for j in 0..n {
                        let t = j as f64 / n as f64;
                        out.push([
                            line.start.x + t * (line.end.x - line.start.x),
                            line.start.y + t * (line.end.y - line.start.y),
                        ]);
                    }
                }
            }
        }
        out
    }

    #[test]
    fn config_space_boundary_keeps_the_inflation_within_the_chord_tolerance() {
        for scene in shipped() {
            let r = scene.inflation_m();
            for p in boundary_samples(&scene.config_space(), 2e-3) {
                let c = scene.clearance_m(p);
                assert!(c >= r - 1e-9, "{}: {p:?} clearance {c} < {r}", scene.name);
                assert!(
                    c <= r + CHORD_TOLERANCE_M,
                    "{}: {p:?} clearance {c} > {r} + tol",
                    scene.name
                );
            }
        }
    }

    #[test]
    fn free_space_boundary_lies_on_the_true_walls_within_the_chord_tolerance() {
        for scene in shipped() {
            for p in boundary_samples(&scene.free_space(), 2e-3) {
                let c = scene.clearance_m(p);
                // The boolean operations snap to a grid of about a nanometre.
                assert!(c >= -1e-8, "{}: {p:?} at {c}", scene.name);
                assert!(
                    c <= CHORD_TOLERANCE_M + 1e-8,
                    "{}: {p:?} at {c}",
                    scene.name
                );
            }
        }
    }

    #[test]
    fn circle_polygon_covers_the_disk_within_the_tolerance() {
        for r in [0.01, 0.1524, 0.25, 2.0] {
            let poly = circle_polygon([0.3, -0.2], r);
            for c in poly.exterior().coords() {
                let d = (c.x - 0.3).hypot(c.y + 0.2);
                assert!(
                    d > r && d <= r + CHORD_TOLERANCE_M,
                    "vertex at {d} for r = {r}"
                );
            }
            for line in poly.exterior().lines() {
                let mid = [
                    0.5 * (line.start.x + line.end.x),
                    0.5 * (line.start.y + line.end.y),
                ];
                assert!((mid[0] - 0.3).hypot(mid[1] + 0.2) >= r);
            }
        }
    }

    #[test]
    fn rectangle_distance_matches_closed_form() {
        let rect = Obstacle::Rectangle {
            center: [1.0, 2.0],
            size_m: [0.4, 0.2],
            angle_deg: 90.0,
        };
        // Rotated by 90°: spans x in [0.9, 1.1], y in [1.8, 2.2].
        let cases = [
            ([1.0, 2.0], -0.1),
            ([1.3, 2.0], 0.2),
            ([1.0, 2.5], 0.3),
            ([1.4, 2.6], 0.5),
            ([1.05, 2.15], -0.05),
        ];
        for (p, want) in cases {
            let got = obstacle_signed_distance(&rect, p);
            assert!((got - want).abs() < 1e-12, "{p:?}: {got} vs {want}");
        }
    }

    #[test]
    fn polygon_distance_is_negative_inside_a_concave_polygon() {
        // An L: the notch point (0.75, 0.75) is outside, 0.25 from both inner edges;
        // (1.5, 1.5) is nearest to the inner corner's far ends.
        let l = [
            [0.0, 0.0],
            [1.0, 0.0],
            [1.0, 0.5],
            [0.5, 0.5],
            [0.5, 1.0],
            [0.0, 1.0],
        ];
        assert!((polygon_signed_distance([0.75, 0.75], &l) - 0.25).abs() < 1e-12);
        assert!((polygon_signed_distance([1.5, 1.5], &l) - 0.5f64.hypot(1.0)).abs() < 1e-12);
        assert!((polygon_signed_distance([0.25, 0.25], &l) + 0.25).abs() < 1e-12);
        assert!((polygon_signed_distance([0.75, 0.25], &l) + 0.25).abs() < 1e-12);
        assert!((polygon_signed_distance([2.0, 0.0], &l) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn clearance_is_the_nearest_of_walls_and_obstacles() {
        let mut scene = shipped().remove(0);
        scene.obstacles = vec![Obstacle::Circle {
            center: [0.0, 0.0],
            radius_m: 0.5,
        }];
        // Arena x in [-2, 2], y in [-1.5, 1.5].
        assert!((scene.clearance_m([1.0, 0.0]) - 0.5).abs() < 1e-12);
        assert!((scene.clearance_m([1.8, 0.0]) - 0.2).abs() < 1e-12);
        assert!((scene.clearance_m([0.0, 0.0]) + 0.5).abs() < 1e-12);
        assert!((scene.clearance_m([2.5, 0.0]) + 0.5).abs() < 1e-12);
    }
}
