//! Bodies, contact persistence and the step of Chipmunk 7 (`cpSpaceStep`, `cpArbiter.c`,
//! `cpBody.c`) for one scene: integrate positions (velocity plus bias velocity), detect at the
//! new poses, pre-step the arbiters (Baumgarte bias beyond the slop), integrate velocities
//! (damping 0 zeroes dynamic bodies), warm-start from the last step's impulses, then run the
//! sequential-impulse iterations with separate bias impulses.

use std::collections::HashMap;

use crate::collision::{Contact, Shape, collide};
use crate::vec2::{Transform, Vec2, fmax, fmin};

/// What moves a body.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum BodyKind {
    /// Moved by contacts.
    Dynamic,
    /// Moved by its velocity only; infinite mass.
    Kinematic,
    /// Never moves.
    Static,
}

/// A rigid body. `p` is the world position of the centre of gravity, as in Chipmunk 7.
#[derive(Clone, Debug)]
pub(crate) struct Body {
    pub(crate) kind: BodyKind,
    m_inv: f64,
    i_inv: f64,
    pub(crate) cog: Vec2,
    pub(crate) p: Vec2,
    pub(crate) v: Vec2,
    v_bias: Vec2,
    pub(crate) a: f64,
    pub(crate) w: f64,
    w_bias: f64,
    pub(crate) transform: Transform,
}

impl Body {
    pub(crate) fn new(kind: BodyKind, mass: f64, moment: f64) -> Self {
        let (m_inv, i_inv) = match kind {
            BodyKind::Dynamic => (1.0 / mass, 1.0 / moment),
            _ => (0.0, 0.0),
        };
        Self {
            kind,
            m_inv,
            i_inv,
            cog: Vec2::ZERO,
            p: Vec2::ZERO,
            v: Vec2::ZERO,
            v_bias: Vec2::ZERO,
            a: 0.0,
            w: 0.0,
            w_bias: 0.0,
            transform: Transform::IDENTITY,
        }
    }

    fn set_transform(&mut self) {
        self.transform = Transform::rigid(self.p, self.a, self.cog);
    }

    /// `cpBodySetPosition`: moves the body so that its local origin lands on `position`.
    pub(crate) fn set_position(&mut self, position: Vec2) {
        self.p = self.transform.vect(self.cog) + position;
        self.set_transform();
    }

    /// `cpBodySetAngle`: rotates about the centre of gravity.
    pub(crate) fn set_angle(&mut self, angle: f64) {
        self.a = angle;
        self.set_transform();
    }

    /// `cpBodySetCenterOfGravity`: the world position of the centre is kept as it is.
    pub(crate) fn set_center_of_gravity(&mut self, cog: Vec2) {
        self.cog = cog;
    }

    /// The world position of the local origin.
    pub(crate) fn position(&self) -> Vec2 {
        self.transform.point(Vec2::ZERO)
    }

    fn update_position(&mut self, dt: f64) {
        self.p = self.p + (self.v + self.v_bias) * dt;
        self.a += (self.w + self.w_bias) * dt;
        self.set_transform();
        self.v_bias = Vec2::ZERO;
        self.w_bias = 0.0;
    }

    fn update_velocity(&mut self, damping: f64, dt: f64) {
        // No gravity and no forces in this scene.
        self.v = self.v * damping + (Vec2::ZERO + Vec2::ZERO * self.m_inv) * dt;
        self.w = self.w * damping + 0.0 * self.i_inv * dt;
    }

    fn apply_impulse(&mut self, j: Vec2, r: Vec2) {
        self.v = self.v + j * self.m_inv;
        self.w += self.i_inv * r.cross(j);
    }

    fn apply_bias_impulse(&mut self, j: Vec2, r: Vec2) {
        self.v_bias = self.v_bias + j * self.m_inv;
        self.w_bias += self.i_inv * r.cross(j);
    }

    fn k_scalar(&self, r: Vec2, n: Vec2) -> f64 {
        let rcn = r.cross(n);
        self.m_inv + self.i_inv * rcn * rcn
    }

    fn infinite_mass(&self) -> bool {
        self.kind != BodyKind::Dynamic
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum ArbiterState {
    FirstCollision,
    Normal,
    Cached,
}

/// The persistent contact record of a shape pair.
#[derive(Clone, Debug)]
struct Arbiter {
    a: usize,
    b: usize,
    n: Vec2,
    contacts: Vec<Contact>,
    stamp: u64,
    state: ArbiterState,
}

/// Chipmunk's defaults, which pymunk keeps and gym-pusht does not change (besides damping 0).
const ITERATIONS: usize = 10;
const COLLISION_SLOP: f64 = 0.1;
const COLLISION_PERSISTENCE: u64 = 3;

/// A space of bodies and shapes.
#[derive(Clone, Debug)]
pub(crate) struct Space {
    pub(crate) bodies: Vec<Body>,
    pub(crate) shapes: Vec<Shape>,
    /// Shape pairs tested each step, in the order their arbiters are solved.
    pairs: Vec<(usize, usize)>,
    /// GJK's cached simplex per pair.
    ids: HashMap<(usize, usize), u32>,
    cached: HashMap<(usize, usize), Arbiter>,
    active: Vec<(usize, usize)>,
    stamp: u64,
    curr_dt: f64,
    collision_bias: f64,
    damping: f64,
}

impl Space {
    pub(crate) fn new(damping: f64) -> Self {
        Self {
            bodies: Vec::new(),
            shapes: Vec::new(),
            pairs: Vec::new(),
            ids: HashMap::new(),
            cached: HashMap::new(),
            active: Vec::new(),
            stamp: 0,
            curr_dt: 0.0,
            collision_bias: (1.0f64 - 0.1).powf(60.0),
            damping,
        }
    }

    /// Adds a body; returns its index.
    pub(crate) fn add_body(&mut self, body: Body) -> usize {
        self.bodies.push(body);
        self.bodies.len() - 1
    }

    /// Adds a shape; hash ids count up from 0 in insertion order, as in a fresh cpSpace.
    pub(crate) fn add_shape(&mut self, make: impl FnOnce(u64) -> Shape) -> usize {
        let mut shape = make(self.shapes.len() as u64);
        shape.cache(&self.bodies[shape.body].transform);
        self.shapes.push(shape);
        self.shapes.len() - 1
    }

    /// The pairs collided each step, in solve order.
    pub(crate) fn set_pairs(&mut self, pairs: Vec<(usize, usize)>) {
        self.pairs = pairs;
    }

    /// One `cpSpaceStep(dt)`.
    pub(crate) fn step(&mut self, dt: f64) {
        self.stamp += 1;
        let prev_dt = self.curr_dt;
        self.curr_dt = dt;
        for key in &self.active {
            if let Some(arb) = self.cached.get_mut(key) {
                arb.state = ArbiterState::Normal;
            }
        }
        self.active.clear();

        for body in self.bodies.iter_mut().filter(|b| b.kind != BodyKind::Static) {
            body.update_position(dt);
        }
        for shape in &mut self.shapes {
            let body = &self.bodies[shape.body];
            if body.kind != BodyKind::Static {
                shape.cache(&body.transform);
            }
        }
        for &(first, second) in &self.pairs {
            let (sa, sb) = (&self.shapes[first], &self.shapes[second]);
            if !sa.bb.intersects(&sb.bb) || sa.body == sb.body {
                continue;
            }
            if self.bodies[sa.body].infinite_mass() && self.bodies[sb.body].infinite_mass() {
                continue;
            }
            let key = (first.min(second), first.max(second));
            let id = self.ids.entry(key).or_insert(0);
            let info = collide(&self.shapes, first, second, id);
            if info.contacts.is_empty() {
                continue;
            }
            let arb = self.cached.entry(key).or_insert_with(|| Arbiter {
                a: info.a,
                b: info.b,
                n: Vec2::ZERO,
                contacts: Vec::new(),
                stamp: 0,
                state: ArbiterState::FirstCollision,
            });
            let (pa, pb) =
                (self.bodies[self.shapes[info.a].body].p, self.bodies[self.shapes[info.b].body].p);
            let mut contacts = info.contacts;
            for con in &mut contacts {
                con.r1 = con.r1 - pa;
                con.r2 = con.r2 - pb;
                con.jn_acc = 0.0;
                con.jt_acc = 0.0;
                // The last old contact with the same hash lends its accumulated impulses, even
                // to an arbiter coming back from the cache.
                for old in &arb.contacts {
                    if con.hash == old.hash {
                        con.jn_acc = old.jn_acc;
                        con.jt_acc = old.jt_acc;
                    }
                }
            }
            arb.a = info.a;
            arb.b = info.b;
            arb.contacts = contacts;
            arb.n = info.n;
            if arb.state == ArbiterState::Cached {
                arb.state = ArbiterState::FirstCollision;
            }
            arb.stamp = self.stamp;
            self.active.push(key);
        }
        let stamp = self.stamp;
        self.cached.retain(|_, arb| {
            let ticks = stamp - arb.stamp;
            if ticks >= 1 && arb.state != ArbiterState::Cached {
                arb.state = ArbiterState::Cached;
            }
            ticks < COLLISION_PERSISTENCE
        });

        let bias_coef = 1.0 - self.collision_bias.powf(dt);
        for key in &self.active {
            let arb = self.cached.get_mut(key).expect("active arbiters are cached");
            let (ba, bb) =
                (&self.bodies[self.shapes[arb.a].body], &self.bodies[self.shapes[arb.b].body]);
            let n = arb.n;
            let body_delta = bb.p - ba.p;
            for con in &mut arb.contacts {
                con.n_mass = 1.0 / (ba.k_scalar(con.r1, n) + bb.k_scalar(con.r2, n));
                let dist = ((con.r2 - con.r1) + body_delta).dot(n);
                con.bias = -bias_coef * fmin(0.0, dist + COLLISION_SLOP) / dt;
                con.j_bias = 0.0;
                // Elasticity 0: the bounce target is 0 times the approach speed.
                con.bounce = relative_velocity(ba, bb, con.r1, con.r2).dot(n) * 0.0;
            }
        }
        let damping = self.damping.powf(dt);
        for body in self.bodies.iter_mut().filter(|b| b.kind == BodyKind::Dynamic) {
            body.update_velocity(damping, dt);
        }
        let dt_coef = if prev_dt == 0.0 { 0.0 } else { dt / prev_dt };
        for key in &self.active {
            let arb = &self.cached[key];
            if arb.state == ArbiterState::FirstCollision {
                continue;
            }
            let (ia, ib) = (self.shapes[arb.a].body, self.shapes[arb.b].body);
            for con in &arb.contacts {
                let j = arb.n.rotate(Vec2::new(con.jn_acc, con.jt_acc)) * dt_coef;
                apply_impulses(&mut self.bodies, ia, ib, con.r1, con.r2, j);
            }
        }
        for _ in 0..ITERATIONS {
            for key in &self.active {
                let arb = self.cached.get_mut(key).expect("active arbiters are cached");
                let (ia, ib) = (self.shapes[arb.a].body, self.shapes[arb.b].body);
                let n = arb.n;
                for con in &mut arb.contacts {
                    let (a, b) = (&self.bodies[ia], &self.bodies[ib]);
                    let vb1 = a.v_bias + con.r1.perp() * a.w_bias;
                    let vb2 = b.v_bias + con.r2.perp() * b.w_bias;
                    let vr = relative_velocity(a, b, con.r1, con.r2) + Vec2::ZERO;
                    let vbn = (vb2 - vb1).dot(n);
                    let vrn = vr.dot(n);
                    let jbn = (con.bias - vbn) * con.n_mass;
                    let jbn_old = con.j_bias;
                    con.j_bias = fmax(jbn_old + jbn, 0.0);
                    let jn = -(con.bounce + vrn) * con.n_mass;
                    let jn_old = con.jn_acc;
                    con.jn_acc = fmax(jn_old + jn, 0.0);
                    // Friction 0: the tangential impulse is clamped to [−0, 0].
                    let jt_old = con.jt_acc;
                    con.jt_acc = 0.0;
                    let bias_j = n * (con.j_bias - jbn_old);
                    apply_bias_impulses(&mut self.bodies, ia, ib, con.r1, con.r2, bias_j);
                    let j = n.rotate(Vec2::new(con.jn_acc - jn_old, con.jt_acc - jt_old));
                    apply_impulses(&mut self.bodies, ia, ib, con.r1, con.r2, j);
                }
            }
        }
    }
}

fn relative_velocity(a: &Body, b: &Body, r1: Vec2, r2: Vec2) -> Vec2 {
    let v1 = a.v + r1.perp() * a.w;
    let v2 = b.v + r2.perp() * b.w;
    v2 - v1
}

fn apply_impulses(bodies: &mut [Body], a: usize, b: usize, r1: Vec2, r2: Vec2, j: Vec2) {
    bodies[a].apply_impulse(-j, r1);
    bodies[b].apply_impulse(j, r2);
}

fn apply_bias_impulses(bodies: &mut [Body], a: usize, b: usize, r1: Vec2, r2: Vec2, j: Vec2) {
    bodies[a].apply_bias_impulse(-j, r1);
    bodies[b].apply_bias_impulse(j, r2);
}
