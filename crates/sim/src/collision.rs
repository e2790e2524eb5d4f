//! Narrow-phase collision as Chipmunk 7 does it (`cpCollision.c`): GJK to the closest edge of
//! the Minkowski difference, EPA once the shapes overlap, and support-edge clipping for up to
//! two contacts. The scene needs circle–polygon (pusher against the T) and segment–polygon
//! (walls against the T). Under deep penetration EPA picks the nearest feature, which may be
//! on the far side of a thin piece; the port keeps that behaviour because the data has it.

use crate::vec2::{Transform, Vec2, clamp, fmax};

const MAX_GJK_ITERATIONS: usize = 30;
const MAX_EPA_ITERATIONS: usize = 30;
const HASH_COEF: u64 = 3_344_921_057;

/// Chipmunk's `CP_HASH_PAIR` on 64-bit hash values.
pub(crate) fn hash_pair(a: u64, b: u64) -> u64 {
    a.wrapping_mul(HASH_COEF) ^ b.wrapping_mul(HASH_COEF)
}

/// An axis-aligned bounding box.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct Bb {
    l: f64,
    b: f64,
    r: f64,
    t: f64,
}

impl Bb {
    pub(crate) fn intersects(&self, o: &Bb) -> bool {
        self.l <= o.r && o.l <= self.r && self.b <= o.t && o.b <= self.t
    }

    fn center(&self) -> Vec2 {
        Vec2::new(self.l, self.b).lerp(Vec2::new(self.r, self.t), 0.5)
    }
}

/// A polygon edge's plane: its end vertex `v0` and the outward normal of the edge that ends
/// there.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Plane {
    pub(crate) v0: Vec2,
    pub(crate) n: Vec2,
}

/// A shape's local definition and its world-space cache.
#[derive(Clone, Debug)]
pub(crate) enum Geometry {
    Circle { local: Vec2, radius: f64, center: Vec2 },
    Segment { local: [Vec2; 3], radius: f64, a: Vec2, b: Vec2, n: Vec2 },
    Poly { local: Vec<Plane>, planes: Vec<Plane> },
}

/// A collision shape on a body.
#[derive(Clone, Debug)]
pub(crate) struct Shape {
    pub(crate) body: usize,
    pub(crate) hashid: u64,
    pub(crate) geometry: Geometry,
    pub(crate) bb: Bb,
}

/// Chipmunk's quick hull (`cpConvexHull`, tolerance 0): counter-clockwise, starting at the
/// lowest-x vertex. The vertex order decides contact hashes and support ties, so it is ported
/// rather than replaced by any hull.
pub(crate) fn convex_hull(verts: &[Vec2]) -> Vec<Vec2> {
    let mut result = verts.to_vec();
    let (mut start, mut end) = (0, 0);
    let (mut min, mut max) = (verts[0], verts[0]);
    for (i, &v) in verts.iter().enumerate().skip(1) {
        if v.x < min.x || (v.x == min.x && v.y < min.y) {
            min = v;
            start = i;
        } else if v.x > max.x || (v.x == max.x && v.y > max.y) {
            max = v;
            end = i;
        }
    }
    if start == end {
        result.truncate(1);
        return result;
    }
    result.swap(0, start);
    result.swap(1, if end == 0 { start } else { end });
    let (a, b) = (result[0], result[1]);
    let mut out = vec![Vec2::ZERO; verts.len()];
    out[0] = a;
    let mut work = result[2..].to_vec();
    let count = hull_reduce(&mut work, a, b, a, &mut out[1..]) + 1;
    out.truncate(count);
    out
}

fn hull_partition(verts: &mut [Vec2], a: Vec2, b: Vec2) -> usize {
    if verts.is_empty() {
        return 0;
    }
    let (mut max, mut pivot) = (0.0, 0);
    let delta = b - a;
    let mut head = 0usize;
    let mut tail = verts.len() as isize - 1;
    while head as isize <= tail {
        let value = (verts[head] - a).cross(delta);
        if value > 0.0 {
            if value > max {
                max = value;
                pivot = head;
            }
            head += 1;
        } else {
            verts.swap(head, tail as usize);
            tail -= 1;
        }
    }
    if pivot != 0 {
        verts.swap(0, pivot);
    }
    head
}

fn hull_reduce(verts: &mut [Vec2], a: Vec2, pivot: Vec2, b: Vec2, result: &mut [Vec2]) -> usize {
    if verts.is_empty() {
        result[0] = pivot;
        return 1;
    }
    let left = hull_partition(verts, a, pivot);
    let first = verts[0];
    let mut index =
        if left >= 1 { hull_reduce(&mut verts[1..left], a, first, pivot, result) } else { 0 };
    result[index] = pivot;
    index += 1;
    let right = hull_partition(&mut verts[left..], pivot, b);
    if right >= 1 {
        let next = verts[left];
        index
            + hull_reduce(&mut verts[left + 1..left + right], pivot, next, b, &mut result[index..])
    } else {
        index
    }
}

impl Shape {
    pub(crate) fn circle(body: usize, hashid: u64, center: Vec2, radius: f64) -> Self {
        Self {
            body,
            hashid,
            geometry: Geometry::Circle { local: center, radius, center },
            bb: Bb::default(),
        }
    }

    pub(crate) fn segment(body: usize, hashid: u64, a: Vec2, b: Vec2, radius: f64) -> Self {
        let n = (b - a).normalize().rperp();
        Self {
            body,
            hashid,
            geometry: Geometry::Segment { local: [a, b, n], radius, a, b, n },
            bb: Bb::default(),
        }
    }

    /// A polygon of radius 0 from `verts` (any order; the hull is taken).
    pub(crate) fn poly(body: usize, hashid: u64, verts: &[Vec2]) -> Self {
        let hull = convex_hull(verts);
        let count = hull.len();
        let local: Vec<Plane> = (0..count)
            .map(|i| {
                let (a, b) = (hull[(i + count - 1) % count], hull[i]);
                Plane { v0: b, n: (b - a).rperp().normalize() }
            })
            .collect();
        Self {
            body,
            hashid,
            geometry: Geometry::Poly { planes: local.clone(), local },
            bb: Bb::default(),
        }
    }

    /// The local vertices in hull order.
    pub(crate) fn local_vertices(&self) -> Vec<Vec2> {
        match &self.geometry {
            Geometry::Poly { local, .. } => local.iter().map(|p| p.v0).collect(),
            _ => Vec::new(),
        }
    }

    fn kind(&self) -> u8 {
        match self.geometry {
            Geometry::Circle { .. } => 0,
            Geometry::Segment { .. } => 1,
            Geometry::Poly { .. } => 2,
        }
    }

    /// Recomputes the world-space data and the bounding box under the body's transform.
    pub(crate) fn cache(&mut self, t: &Transform) {
        self.bb = match &mut self.geometry {
            Geometry::Circle { local, radius, center } => {
                *center = t.point(*local);
                Bb {
                    l: center.x - *radius,
                    b: center.y - *radius,
                    r: center.x + *radius,
                    t: center.y + *radius,
                }
            }
            Geometry::Segment { local, radius, a, b, n } => {
                *a = t.point(local[0]);
                *b = t.point(local[1]);
                *n = t.vect(local[2]);
                let (l, r) = if a.x < b.x { (a.x, b.x) } else { (b.x, a.x) };
                let (lo, hi) = if a.y < b.y { (a.y, b.y) } else { (b.y, a.y) };
                Bb { l: l - *radius, b: lo - *radius, r: r + *radius, t: hi + *radius }
            }
            Geometry::Poly { local, planes } => {
                let (mut l, mut r, mut b, mut top) =
                    (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
                for (dst, src) in planes.iter_mut().zip(local.iter()) {
                    let v = t.point(src.v0);
                    *dst = Plane { v0: v, n: t.vect(src.n) };
                    l = l.min(v.x);
                    r = r.max(v.x);
                    b = b.min(v.y);
                    top = top.max(v.y);
                }
                Bb { l, b, r, t: top }
            }
        };
    }
}

#[derive(Clone, Copy, Debug)]
struct SupportPoint {
    p: Vec2,
    index: u32,
}

fn poly_support_index(planes: &[Plane], n: Vec2) -> usize {
    let (mut max, mut index) = (f64::NEG_INFINITY, 0);
    for (i, plane) in planes.iter().enumerate() {
        let d = plane.v0.dot(n);
        if d > max {
            max = d;
            index = i;
        }
    }
    index
}

fn support_point(shape: &Shape, n: Vec2) -> SupportPoint {
    match &shape.geometry {
        Geometry::Circle { center, .. } => SupportPoint { p: *center, index: 0 },
        Geometry::Segment { a, b, .. } => {
            if a.dot(n) > b.dot(n) {
                SupportPoint { p: *a, index: 0 }
            } else {
                SupportPoint { p: *b, index: 1 }
            }
        }
        Geometry::Poly { planes, .. } => {
            let i = poly_support_index(planes, n);
            SupportPoint { p: planes[i].v0, index: i as u32 }
        }
    }
}

/// The support point with a cached index (GJK's warm start).
fn shape_point(shape: &Shape, i: u32) -> SupportPoint {
    match &shape.geometry {
        Geometry::Circle { center, .. } => SupportPoint { p: *center, index: 0 },
        Geometry::Segment { a, b, .. } => {
            SupportPoint { p: if i == 0 { *a } else { *b }, index: i }
        }
        Geometry::Poly { planes, .. } => {
            let index = if (i as usize) < planes.len() { i } else { 0 };
            SupportPoint { p: planes[index as usize].v0, index }
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct MinkowskiPoint {
    a: Vec2,
    b: Vec2,
    ab: Vec2,
    id: u32,
}

impl MinkowskiPoint {
    fn new(a: SupportPoint, b: SupportPoint) -> Self {
        Self { a: a.p, b: b.p, ab: b.p - a.p, id: (a.index & 0xFF) << 8 | (b.index & 0xFF) }
    }
}

struct Context<'s> {
    shape1: &'s Shape,
    shape2: &'s Shape,
}

impl Context<'_> {
    fn support(&self, n: Vec2) -> MinkowskiPoint {
        MinkowskiPoint::new(support_point(self.shape1, -n), support_point(self.shape2, n))
    }
}

/// `t ∈ [−1, 1]` of the point of `a(1 − t)/2 + b(1 + t)/2` closest to the origin.
fn closest_t(a: Vec2, b: Vec2) -> f64 {
    let delta = b - a;
    -clamp(delta.dot(a + b) / delta.length_sq(), -1.0, 1.0)
}

fn lerp_t(a: Vec2, b: Vec2, t: f64) -> Vec2 {
    let ht = 0.5 * t;
    a * (0.5 - ht) + b * (0.5 + ht)
}

fn closest_dist(v0: Vec2, v1: Vec2) -> f64 {
    lerp_t(v0, v1, closest_t(v0, v1)).length_sq()
}

fn check_area(v1: Vec2, v2: Vec2) -> bool {
    v1.x * v2.y > v1.y * v2.x
}

#[derive(Clone, Copy, Debug)]
struct ClosestPoints {
    a: Vec2,
    b: Vec2,
    n: Vec2,
    d: f64,
    id: u32,
}

fn closest_points(v0: MinkowskiPoint, v1: MinkowskiPoint) -> ClosestPoints {
    let t = closest_t(v0.ab, v1.ab);
    let p = lerp_t(v0.ab, v1.ab, t);
    let pa = lerp_t(v0.a, v1.a, t);
    let pb = lerp_t(v0.b, v1.b, t);
    let id = (v0.id & 0xFFFF) << 16 | (v1.id & 0xFFFF);
    let n = (v1.ab - v0.ab).rperp().normalize();
    let d = n.dot(p);
    if d <= 0.0 || (-1.0 < t && t < 1.0) {
        ClosestPoints { a: pa, b: pb, n, d, id }
    } else {
        // Vertex–vertex: the separating axis is not an edge normal of the difference.
        let d2 = p.length();
        ClosestPoints { a: pa, b: pb, n: p * (1.0 / (d2 + f64::MIN_POSITIVE)), d: d2, id }
    }
}

fn epa(ctx: &Context, hull: Vec<MinkowskiPoint>, iteration: usize) -> ClosestPoints {
    let count = hull.len();
    let (mut mini, mut min_dist) = (0, f64::INFINITY);
    let mut i = count - 1;
    for j in 0..count {
        let d = closest_dist(hull[i].ab, hull[j].ab);
        if d < min_dist {
            min_dist = d;
            mini = i;
        }
        i = j;
    }
    let (v0, v1) = (hull[mini], hull[(mini + 1) % count]);
    let p = ctx.support((v1.ab - v0.ab).perp());
    if check_area(v1.ab - v0.ab, (p.ab - v0.ab) + (p.ab - v1.ab)) && iteration < MAX_EPA_ITERATIONS
    {
        let mut next = Vec::with_capacity(count + 1);
        next.push(p);
        for i in 0..count {
            let index = (mini + 1 + i) % count;
            let h0 = next[next.len() - 1].ab;
            let h1 = hull[index].ab;
            let h2 = if i + 1 < count { hull[(index + 1) % count] } else { p }.ab;
            if check_area(h2 - h0, (h1 - h0) + (h1 - h2)) {
                next.push(hull[index]);
            }
        }
        epa(ctx, next, iteration + 1)
    } else {
        closest_points(v0, v1)
    }
}

fn gjk_recurse(
    ctx: &Context,
    v0: MinkowskiPoint,
    v1: MinkowskiPoint,
    iteration: usize,
) -> ClosestPoints {
    if iteration > MAX_GJK_ITERATIONS {
        return closest_points(v0, v1);
    }
    let delta = v1.ab - v0.ab;
    if check_area(delta, v0.ab + v1.ab) {
        // The origin is behind the axis: flip and try again.
        return gjk_recurse(ctx, v1, v0, iteration);
    }
    let t = closest_t(v0.ab, v1.ab);
    let n = if -1.0 < t && t < 1.0 { delta.perp() } else { -lerp_t(v0.ab, v1.ab, t) };
    let p = ctx.support(n);
    if check_area(v1.ab - p.ab, v1.ab + p.ab) && check_area(v0.ab + p.ab, v0.ab - p.ab) {
        // The triangle v0, p, v1 holds the origin: the shapes overlap.
        epa(ctx, vec![v0, p, v1], 1)
    } else if p.ab.dot(n) <= fmax(v0.ab.dot(n), v1.ab.dot(n)) {
        closest_points(v0, v1)
    } else if closest_dist(v0.ab, p.ab) < closest_dist(p.ab, v1.ab) {
        gjk_recurse(ctx, v0, p, iteration + 1)
    } else {
        gjk_recurse(ctx, p, v1, iteration + 1)
    }
}

fn gjk(ctx: &Context, id: &mut u32) -> ClosestPoints {
    let (v0, v1) = if *id != 0 {
        (
            MinkowskiPoint::new(
                shape_point(ctx.shape1, (*id >> 24) & 0xFF),
                shape_point(ctx.shape2, (*id >> 16) & 0xFF),
            ),
            MinkowskiPoint::new(
                shape_point(ctx.shape1, (*id >> 8) & 0xFF),
                shape_point(ctx.shape2, *id & 0xFF),
            ),
        )
    } else {
        let axis = (ctx.shape1.bb.center() - ctx.shape2.bb.center()).perp();
        (ctx.support(axis), ctx.support(-axis))
    };
    let points = gjk_recurse(ctx, v0, v1, 1);
    *id = points.id;
    points
}

/// A contact point: offsets from the bodies' centres of gravity and the solver's state.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Contact {
    pub(crate) r1: Vec2,
    pub(crate) r2: Vec2,
    pub(crate) hash: u64,
    pub(crate) n_mass: f64,
    pub(crate) bias: f64,
    pub(crate) j_bias: f64,
    pub(crate) jn_acc: f64,
    pub(crate) jt_acc: f64,
    pub(crate) bounce: f64,
}

/// The result of colliding two shapes, `a` having the lower shape type.
pub(crate) struct CollisionInfo {
    pub(crate) a: usize,
    pub(crate) b: usize,
    pub(crate) n: Vec2,
    pub(crate) contacts: Vec<Contact>,
}

#[derive(Clone, Copy)]
struct EdgePoint {
    p: Vec2,
    hash: u64,
}

#[derive(Clone, Copy)]
struct Edge {
    a: EdgePoint,
    b: EdgePoint,
    r: f64,
}

fn support_edge_for_poly(shape: &Shape, planes: &[Plane], n: Vec2) -> Edge {
    let count = planes.len();
    let i1 = poly_support_index(planes, n);
    let i0 = (i1 + count - 1) % count;
    let i2 = (i1 + 1) % count;
    let point = |i: usize| EdgePoint { p: planes[i].v0, hash: hash_pair(shape.hashid, i as u64) };
    if n.dot(planes[i1].n) > n.dot(planes[i2].n) {
        Edge { a: point(i0), b: point(i1), r: 0.0 }
    } else {
        Edge { a: point(i1), b: point(i2), r: 0.0 }
    }
}

fn support_edge_for_segment(shape: &Shape, a: Vec2, b: Vec2, tn: Vec2, r: f64, n: Vec2) -> Edge {
    let (ha, hb) = (hash_pair(shape.hashid, 0), hash_pair(shape.hashid, 1));
    if tn.dot(n) > 0.0 {
        Edge { a: EdgePoint { p: a, hash: ha }, b: EdgePoint { p: b, hash: hb }, r }
    } else {
        Edge { a: EdgePoint { p: b, hash: hb }, b: EdgePoint { p: a, hash: ha }, r }
    }
}

fn contact_points(e1: Edge, e2: Edge, points: ClosestPoints, info: &mut CollisionInfo) {
    let mindist = e1.r + e2.r;
    if points.d > mindist {
        return;
    }
    let n = points.n;
    info.n = n;
    let (d_e1_a, d_e1_b) = (e1.a.p.cross(n), e1.b.p.cross(n));
    let (d_e2_a, d_e2_b) = (e2.a.p.cross(n), e2.b.p.cross(n));
    let e1_denom = 1.0 / (d_e1_b - d_e1_a);
    let e2_denom = 1.0 / (d_e2_b - d_e2_a);
    let clamp01 = |f: f64| clamp(f, 0.0, 1.0);
    let mut push = |t1: f64, t2: f64, hash: u64| {
        let p1 = n * e1.r + e1.a.p.lerp(e1.b.p, clamp01(t1));
        let p2 = n * -e2.r + e2.a.p.lerp(e2.b.p, clamp01(t2));
        if (p2 - p1).dot(n) <= 0.0 {
            info.contacts.push(Contact { r1: p1, r2: p2, hash, ..Contact::default() });
        }
    };
    push(
        (d_e2_b - d_e1_a) * e1_denom,
        (d_e1_a - d_e2_a) * e2_denom,
        hash_pair(e1.a.hash, e2.b.hash),
    );
    push(
        (d_e2_a - d_e1_a) * e1_denom,
        (d_e1_b - d_e2_a) * e2_denom,
        hash_pair(e1.b.hash, e2.a.hash),
    );
}

/// Collides two shapes (`cpCollide`); `id` carries GJK's starting simplex between steps.
pub(crate) fn collide(
    shapes: &[Shape],
    first: usize,
    second: usize,
    id: &mut u32,
) -> CollisionInfo {
    let (a, b) = if shapes[first].kind() > shapes[second].kind() {
        (second, first)
    } else {
        (first, second)
    };
    let mut info = CollisionInfo { a, b, n: Vec2::ZERO, contacts: Vec::with_capacity(2) };
    let ctx = Context { shape1: &shapes[a], shape2: &shapes[b] };
    match (&shapes[a].geometry, &shapes[b].geometry) {
        (Geometry::Circle { radius, .. }, Geometry::Poly { .. }) => {
            let points = gjk(&ctx, id);
            if points.d <= *radius {
                let n = points.n;
                info.n = n;
                info.contacts.push(Contact {
                    r1: points.a + n * *radius,
                    r2: points.b + n * 0.0,
                    hash: 0,
                    ..Contact::default()
                });
            }
        }
        (Geometry::Segment { a: ta, b: tb, n: tn, radius, .. }, Geometry::Poly { planes, .. }) => {
            let points = gjk(&ctx, id);
            // Segments here have no neighbour tangents, so no end cap is rejected.
            if points.d - radius - 0.0 <= 0.0 {
                let e1 = support_edge_for_segment(&shapes[a], *ta, *tb, *tn, *radius, points.n);
                let e2 = support_edge_for_poly(&shapes[b], planes, -points.n);
                contact_points(e1, e2, points, &mut info);
            }
        }
        _ => unreachable!("the Push-T scene collides discs and segments with polygons only"),
    }
    info
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_is_counter_clockwise_from_the_lowest_x_vertex_with_outward_normals() {
        let shape = Shape::poly(
            0,
            1,
            &[
                Vec2::new(-60.0, 0.0),
                Vec2::new(60.0, 0.0),
                Vec2::new(60.0, 30.0),
                Vec2::new(-60.0, 30.0),
            ],
        );
        let verts = shape.local_vertices();
        assert_eq!(
            verts,
            vec![
                Vec2::new(-60.0, 0.0),
                Vec2::new(60.0, 0.0),
                Vec2::new(60.0, 30.0),
                Vec2::new(-60.0, 30.0)
            ]
        );
        let shuffled = Shape::poly(
            0,
            1,
            &[
                Vec2::new(60.0, 30.0),
                Vec2::new(-60.0, 30.0),
                Vec2::new(60.0, 0.0),
                Vec2::new(-60.0, 0.0),
            ],
        );
        assert_eq!(
            shuffled.local_vertices(),
            verts,
            "the hull does not depend on the input order here"
        );
        let Geometry::Poly { local, .. } = &shape.geometry else { unreachable!() };
        let centroid = Vec2::new(0.0, 15.0);
        for plane in local {
            assert!(plane.n.dot(plane.v0 - centroid) > 0.0, "{plane:?} points outward");
        }
    }

    #[test]
    fn disc_against_box_gives_one_contact_at_the_right_depth_even_when_deep() {
        let mut shapes = vec![
            Shape::circle(0, 1, Vec2::ZERO, 15.0),
            Shape::poly(
                1,
                2,
                &[
                    Vec2::new(-60.0, 0.0),
                    Vec2::new(60.0, 0.0),
                    Vec2::new(60.0, 30.0),
                    Vec2::new(-60.0, 30.0),
                ],
            ),
        ];
        shapes[1].cache(&Transform::IDENTITY);
        for (y, depth, normal_y) in
            [(-14.0, 1.0, 1.0), (-20.0, f64::NAN, 0.0), (10.0, 25.0, 1.0), (20.0, 25.0, -1.0)]
        {
            shapes[0].cache(&Transform::rigid(Vec2::new(3.0, y), 0.0, Vec2::ZERO));
            let mut id = 0;
            let info = collide(&shapes, 0, 1, &mut id);
            if depth.is_nan() {
                assert!(info.contacts.is_empty(), "no contact at y = {y}");
                continue;
            }
            assert_eq!(info.contacts.len(), 1, "y = {y}");
            let c = info.contacts[0];
            assert!(((c.r2 - c.r1).dot(info.n) + depth).abs() < 1e-9, "y = {y}: {:?}", info.n);
            // Past the mid-line of the 30 px bar the nearest face is the far one.
            assert!((info.n.y - normal_y).abs() < 1e-12, "y = {y}: normal {:?}", info.n);
        }
    }

    #[test]
    fn segment_against_box_clips_two_contacts() {
        let mut shapes = vec![
            Shape::segment(0, 1, Vec2::new(-100.0, 0.0), Vec2::new(100.0, 0.0), 2.0),
            Shape::poly(
                1,
                2,
                &[
                    Vec2::new(-60.0, 0.0),
                    Vec2::new(60.0, 0.0),
                    Vec2::new(60.0, 30.0),
                    Vec2::new(-60.0, 30.0),
                ],
            ),
        ];
        shapes[0].cache(&Transform::IDENTITY);
        shapes[1].cache(&Transform::rigid(Vec2::new(0.0, 16.0), 0.0, Vec2::new(0.0, 15.0)));
        let mut id = 0;
        let info = collide(&shapes, 1, 0, &mut id);
        assert_eq!((info.a, info.b), (0, 1), "the lower shape type comes first");
        assert_eq!(info.contacts.len(), 2);
        for c in &info.contacts {
            assert!(
                ((c.r2 - c.r1).dot(info.n) + 1.0).abs() < 1e-12,
                "1 px inside the 2 px capsule"
            );
        }
        assert_ne!(info.contacts[0].hash, info.contacts[1].hash);
    }
}
