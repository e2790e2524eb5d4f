//! 2-D vectors and rigid transforms with Chipmunk's exact operation order, so results agree
//! with the reference to the last bit where the algorithms agree.

use std::ops::{Add, Mul, Neg, Sub};

/// A 2-D vector (pixels).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Vec2 {
    /// x (right).
    pub x: f64,
    /// y (down on screen).
    pub y: f64,
}

impl Vec2 {
    /// The zero vector.
    pub const ZERO: Self = Self { x: 0.0, y: 0.0 };

    /// `(x, y)`.
    pub const fn new(x: f64, y: f64) -> Self {
        Self { x, y }
    }

    /// Dot product.
    pub fn dot(self, o: Self) -> f64 {
        self.x * o.x + self.y * o.y
    }

    /// The z of the 3-D cross product.
    pub fn cross(self, o: Self) -> f64 {
        self.x * o.y - self.y * o.x
    }

    /// Rotated +90°: `(−y, x)`.
    pub fn perp(self) -> Self {
        Self::new(-self.y, self.x)
    }

    /// Rotated −90°: `(y, −x)`.
    pub fn rperp(self) -> Self {
        Self::new(self.y, -self.x)
    }

    /// Squared length.
    pub fn length_sq(self) -> f64 {
        self.dot(self)
    }

    /// Length.
    pub fn length(self) -> f64 {
        self.dot(self).sqrt()
    }

    /// Unit vector; the tiny offset keeps a zero vector finite, as Chipmunk does.
    pub fn normalize(self) -> Self {
        self * (1.0 / (self.length() + f64::MIN_POSITIVE))
    }

    /// `self (1 − t) + o t`.
    pub fn lerp(self, o: Self, t: f64) -> Self {
        self * (1.0 - t) + o * t
    }

    /// Complex multiplication: `self` rotated by the angle of `o` (scaled by its length).
    pub fn rotate(self, o: Self) -> Self {
        Self::new(self.x * o.x - self.y * o.y, self.x * o.y + self.y * o.x)
    }

    /// `(cos a, sin a)`.
    pub fn for_angle(a: f64) -> Self {
        Self::new(a.cos(), a.sin())
    }
}

impl Add for Vec2 {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        Self::new(self.x + o.x, self.y + o.y)
    }
}

impl Sub for Vec2 {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y)
    }
}

impl Neg for Vec2 {
    type Output = Self;
    fn neg(self) -> Self {
        Self::new(-self.x, -self.y)
    }
}

impl Mul<f64> for Vec2 {
    type Output = Self;
    fn mul(self, s: f64) -> Self {
        Self::new(self.x * s, self.y * s)
    }
}

/// `max(a, b)` with C's comparison semantics (`a > b ? a : b`).
pub fn fmax(a: f64, b: f64) -> f64 {
    if a > b { a } else { b }
}

/// `min(a, b)` with C's comparison semantics (`a < b ? a : b`).
pub fn fmin(a: f64, b: f64) -> f64 {
    if a < b { a } else { b }
}

/// `min(max(f, low), high)`.
pub fn clamp(f: f64, low: f64, high: f64) -> f64 {
    fmin(fmax(f, low), high)
}

/// A rigid transform `p ↦ [a c; b d] p + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transform {
    a: f64,
    b: f64,
    c: f64,
    d: f64,
    tx: f64,
    ty: f64,
}

impl Transform {
    /// The identity.
    pub const IDENTITY: Self = Self { a: 1.0, b: 0.0, c: 0.0, d: 1.0, tx: 0.0, ty: 0.0 };

    /// Rotation by `angle` about the centre of gravity `cog` (local), placed at `p_cog`
    /// (world): local points map to `R(angle)(q − cog) + p_cog`.
    pub fn rigid(p_cog: Vec2, angle: f64, cog: Vec2) -> Self {
        let rot = Vec2::for_angle(angle);
        Self {
            a: rot.x,
            b: rot.y,
            c: -rot.y,
            d: rot.x,
            tx: p_cog.x - (cog.x * rot.x - cog.y * rot.y),
            ty: p_cog.y - (cog.x * rot.y + cog.y * rot.x),
        }
    }

    /// A point from local to world.
    pub fn point(&self, p: Vec2) -> Vec2 {
        Vec2::new(self.a * p.x + self.c * p.y + self.tx, self.b * p.x + self.d * p.y + self.ty)
    }

    /// A direction from local to world.
    pub fn vect(&self, v: Vec2) -> Vec2 {
        Vec2::new(self.a * v.x + self.c * v.y, self.b * v.x + self.d * v.y)
    }
}
