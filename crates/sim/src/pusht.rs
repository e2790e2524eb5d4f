//! The Push-T scene of gym-pusht 0.1.8 (shared docs/pusht_env.md): a 512 × 512 world with four
//! capsule walls, a kinematic disc pusher driven by a PD law before each of 10 substeps per
//! action, and the two-piece T (mass 1, moment 3000, centre of gravity (0, 45)).

use crate::collision::Shape;
use crate::coverage::{convex_area, convex_intersection_area};
use crate::space::{Body, BodyKind, Space};
use crate::vec2::{Transform, Vec2};

/// Seconds per substep.
pub const DT: f64 = 0.01;
/// Substeps per action (10 Hz control).
pub const SUBSTEPS: usize = 10;
/// PD gains of the pusher.
pub const K_P: f64 = 100.0;
/// Velocity gain.
pub const K_V: f64 = 20.0;
/// Pusher radius (px).
pub const AGENT_RADIUS: f64 = 15.0;
/// `reward = clip(coverage / SUCCESS_COVERAGE, 0, 1)`; an episode succeeds at reward ≥ 0.95.
pub const SUCCESS_COVERAGE: f64 = 0.95;
/// The goal pose of the T: origin (256, 256), angle π/4.
pub const GOAL_POSE: [f64; 3] = [256.0, 256.0, std::f64::consts::FRAC_PI_4];

/// The T's pieces in gym-pusht's vertex lists (the hull reorders them).
const BAR: [(f64, f64); 4] = [(-60.0, 30.0), (60.0, 30.0), (60.0, 0.0), (-60.0, 0.0)];
const STEM: [(f64, f64); 4] = [(-15.0, 30.0), (-15.0, 120.0), (15.0, 120.0), (15.0, 30.0)];
const WALLS: [((f64, f64), (f64, f64)); 4] = [
    ((5.0, 506.0), (5.0, 5.0)),
    ((5.0, 5.0), (506.0, 5.0)),
    ((506.0, 5.0), (506.0, 506.0)),
    ((5.0, 506.0), (506.0, 506.0)),
];
const WALL_RADIUS: f64 = 2.0;
/// The free interior between the walls' inner faces.
const INNER: (f64, f64) = (7.0, 504.0);

/// The dataset's 9 block keypoints in the T's local frame (recovered from the data; shared
/// docs/pusht_env.md §5).
pub const KEYPOINTS: [(f64, f64); 9] = [
    (9.2698, 90.0410),
    (-60.9835, -1.1867),
    (60.9128, -1.3934),
    (-0.2705, 25.5436),
    (-14.0649, 122.8159),
    (39.0027, 32.8574),
    (-39.9664, 32.7297),
    (-16.8243, 62.8632),
    (23.5415, -1.7003),
];

/// The four walls' centre lines (capsules of radius 2).
pub(crate) fn wall_segments() -> [(Vec2, Vec2); 4] {
    WALLS.map(|((ax, ay), (bx, by))| (Vec2::new(ax, ay), Vec2::new(bx, by)))
}

fn points(list: &[(f64, f64)]) -> Vec<Vec2> {
    list.iter().map(|&(x, y)| Vec2::new(x, y)).collect()
}

/// `cpCentroidForPoly`.
fn centroid(verts: &[Vec2]) -> Vec2 {
    let (mut sum, mut vsum) = (0.0, Vec2::ZERO);
    for i in 0..verts.len() {
        let (v1, v2) = (verts[i], verts[(i + 1) % verts.len()]);
        let cross = v1.cross(v2);
        sum += cross;
        vsum = vsum + (v1 + v2) * cross;
    }
    vsum * (1.0 / (3.0 * sum))
}

/// `cpMomentForPoly` about the local origin.
fn moment_for_poly(mass: f64, verts: &[Vec2]) -> f64 {
    let (mut sum1, mut sum2) = (0.0, 0.0);
    for i in 0..verts.len() {
        let (v1, v2) = (verts[i], verts[(i + 1) % verts.len()]);
        let a = v2.cross(v1);
        let b = v1.dot(v1) + v1.dot(v2) + v2.dot(v2);
        sum1 += a * b;
        sum2 += a;
    }
    (mass * sum1) / (6.0 * sum2)
}

/// `[agent x, agent y, block origin x, block origin y, block angle]` (angle in `[0, 2π)` when
/// reported).
pub type State = [f64; 5];

/// `[agent vx, agent vy, block vx, block vy, block ω]`.
pub type Velocities = [f64; 5];

/// What one action produced.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// The state after the action.
    pub state: State,
    /// Area of the T inside the goal T over the goal's area.
    pub coverage: f64,
    /// `clip(coverage / 0.95, 0, 1)`.
    pub reward: f64,
}

/// The simulator.
#[derive(Clone, Debug)]
pub struct PushT {
    space: Space,
    agent: usize,
    block: usize,
    pieces: [usize; 2],
    goal: Transform,
    goal_area: f64,
}

impl PushT {
    /// A fresh world with the pusher and the T exactly at `state` (the T's origin at
    /// `state[2..4]`, angle `state[4]`), all velocities 0, after gym-pusht's settling substep.
    pub fn new(state: State) -> Self {
        let mut env = Self::setup();
        env.set_state(state, [0.0; 5]);
        env.space.step(DT);
        env
    }

    /// gym-pusht's `_setup`: the walls, the pusher at (256, 400), the T at (256, 300), angle 0.
    fn setup() -> Self {
        let mut space = Space::new(0.0);
        let walls = space.add_body(Body::new(BodyKind::Static, f64::INFINITY, f64::INFINITY));
        let wall_shapes: Vec<usize> = WALLS
            .iter()
            .map(|&((ax, ay), (bx, by))| {
                space.add_shape(|id| {
                    Shape::segment(walls, id, Vec2::new(ax, ay), Vec2::new(bx, by), WALL_RADIUS)
                })
            })
            .collect();
        let mut agent_body = Body::new(BodyKind::Kinematic, f64::INFINITY, f64::INFINITY);
        agent_body.set_position(Vec2::new(256.0, 400.0));
        let agent = space.add_body(agent_body);
        let disc = space.add_shape(|id| Shape::circle(agent, id, Vec2::ZERO, AGENT_RADIUS));
        let (bar, stem) = (points(&BAR), points(&STEM));
        let moment = moment_for_poly(1.0, &bar) + moment_for_poly(1.0, &bar);
        let mut block_body = Body::new(BodyKind::Dynamic, 1.0, moment);
        let cog = centroid(&Shape::poly(0, 0, &bar).local_vertices())
            + centroid(&Shape::poly(0, 0, &stem).local_vertices());
        block_body.set_center_of_gravity(Vec2::new(cog.x / 2.0, cog.y / 2.0));
        block_body.set_position(Vec2::new(256.0, 300.0));
        block_body.set_angle(0.0);
        let block = space.add_body(block_body);
        let pieces = [
            space.add_shape(|id| Shape::poly(block, id, &bar)),
            space.add_shape(|id| Shape::poly(block, id, &stem)),
        ];
        // Solve order: the pusher's pairs, then each piece against the walls. Chipmunk's order
        // comes from its bounding-box tree and can put the stem's pair first; that matters only
        // when the disc starts deep in both pieces (episode 186 of the replay data).
        let mut pairs = vec![(disc, pieces[0]), (disc, pieces[1])];
        for &piece in &pieces {
            pairs.extend(wall_shapes.iter().map(|&w| (piece, w)));
        }
        space.set_pairs(pairs);
        let mut goal_body = Body::new(BodyKind::Dynamic, 1.0, 1.0);
        goal_body.set_position(Vec2::new(GOAL_POSE[0], GOAL_POSE[1]));
        goal_body.set_angle(GOAL_POSE[2]);
        let goal = goal_body.transform;
        let mut env = Self { space, agent, block, pieces, goal, goal_area: 0.0 };
        env.goal_area = env.goal_polygons().iter().map(|p| convex_area(p)).sum();
        env
    }

    /// Overwrites the poses and velocities in place, keeping what the world remembers between
    /// steps (contact impulses for warm starting, bias velocities): a teacher-forced step
    /// starts from the reference's state with the simulator's own history.
    pub fn set_state(&mut self, state: State, velocities: Velocities) {
        let agent = &mut self.space.bodies[self.agent];
        agent.set_position(Vec2::new(state[0], state[1]));
        agent.v = Vec2::new(velocities[0], velocities[1]);
        let block = &mut self.space.bodies[self.block];
        // Angle first, then position: the origin lands exactly where asked.
        block.set_angle(state[4]);
        block.set_position(Vec2::new(state[2], state[3]));
        block.v = Vec2::new(velocities[2], velocities[3]);
        block.w = velocities[4];
        for shape in &mut self.space.shapes {
            shape.cache(&self.space.bodies[shape.body].transform);
        }
    }

    /// The disturbance of the closed-loop protocol: translates the T's origin by `delta`,
    /// clipped so that the whole T stays inside `[7, 504]²` (the walls' inner faces), with its
    /// angle kept and its velocities zeroed. Returns the origin it ends at.
    pub fn disturb(&mut self, delta: [f64; 2]) -> [f64; 2] {
        let origin = self.space.bodies[self.block].position();
        let vertices: Vec<Vec2> = self.block_polygons().into_iter().flatten().collect();
        let bound = |offsets: &mut dyn Iterator<Item = f64>| {
            offsets.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)))
        };
        let (x_lo, x_hi) = bound(&mut vertices.iter().map(|v| v.x - origin.x));
        let (y_lo, y_hi) = bound(&mut vertices.iter().map(|v| v.y - origin.y));
        let x = (origin.x + delta[0]).clamp(INNER.0 - x_lo, INNER.1 - x_hi);
        let y = (origin.y + delta[1]).clamp(INNER.0 - y_lo, INNER.1 - y_hi);
        self.place_block([x, y]);
        [x, y]
    }

    /// Puts the T's origin at `xy` (angle kept) at rest: how a recorded disturbance is replayed.
    pub fn place_block(&mut self, xy: [f64; 2]) {
        let block = &mut self.space.bodies[self.block];
        block.set_position(Vec2::new(xy[0], xy[1]));
        block.v = Vec2::ZERO;
        block.w = 0.0;
        for &piece in &self.pieces {
            self.space.shapes[piece].cache(&self.space.bodies[self.block].transform);
        }
    }

    /// Executes one action: the PD law then a substep, 10 times.
    pub fn step(&mut self, action: [f64; 2]) -> Step {
        for _ in 0..SUBSTEPS {
            let agent = &mut self.space.bodies[self.agent];
            let position = agent.position();
            let ax = K_P * (action[0] - position.x) + K_V * (0.0 - agent.v.x);
            let ay = K_P * (action[1] - position.y) + K_V * (0.0 - agent.v.y);
            agent.v = Vec2::new(agent.v.x + ax * DT, agent.v.y + ay * DT);
            self.space.step(DT);
        }
        let coverage = self.coverage();
        Step {
            state: self.state(),
            coverage,
            reward: (coverage / SUCCESS_COVERAGE).clamp(0.0, 1.0),
        }
    }

    /// The observation: pusher position, T origin and angle wrapped to `[0, 2π)`.
    pub fn state(&self) -> State {
        let agent = self.space.bodies[self.agent].position();
        let body = &self.space.bodies[self.block];
        let block = body.position();
        [agent.x, agent.y, block.x, block.y, body.a.rem_euclid(2.0 * std::f64::consts::PI)]
    }

    /// The velocities (the block's is the last substep's post-solve velocity).
    pub fn velocities(&self) -> Velocities {
        let (agent, block) = (&self.space.bodies[self.agent], &self.space.bodies[self.block]);
        [agent.v.x, agent.v.y, block.v.x, block.v.y, block.w]
    }

    /// The T's two pieces in world coordinates (hull order, counter-clockwise).
    pub fn block_polygons(&self) -> [Vec<Vec2>; 2] {
        let t = self.space.bodies[self.block].transform;
        self.pieces.map(|p| {
            self.space.shapes[p].local_vertices().into_iter().map(|v| t.point(v)).collect()
        })
    }

    /// The goal T's pieces in world coordinates.
    pub fn goal_polygons(&self) -> [Vec<Vec2>; 2] {
        self.pieces.map(|p| {
            self.space.shapes[p].local_vertices().into_iter().map(|v| self.goal.point(v)).collect()
        })
    }

    /// The 9 keypoints in world coordinates.
    pub fn keypoints(&self) -> [[f64; 2]; 9] {
        let t = self.space.bodies[self.block].transform;
        KEYPOINTS.map(|(x, y)| {
            let p = t.point(Vec2::new(x, y));
            [p.x, p.y]
        })
    }

    /// Area of T ∩ goal T over the goal area: the four convex piece pairs (the pieces share
    /// only an edge, so the sum is the union's intersection).
    pub fn coverage(&self) -> f64 {
        let (block, goal) = (self.block_polygons(), self.goal_polygons());
        let mut area = 0.0;
        for g in &goal {
            for b in &block {
                area += convex_intersection_area(g, b);
            }
        }
        area / self.goal_area
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_t_has_the_reference_mass_properties_and_pose_conventions() {
        assert_eq!(moment_for_poly(1.0, &points(&BAR)) * 2.0, 3000.0);
        let env = PushT::new([100.0, 100.0, 300.0, 200.0, 1.0]);
        let s = env.state();
        assert!(
            (s[2] - 300.0).abs() < 1e-12
                && (s[3] - 200.0).abs() < 1e-12
                && (s[4] - 1.0).abs() < 1e-15,
            "{s:?}"
        );
        let body = &env.space.bodies[env.block];
        assert_eq!(body.cog, Vec2::new(0.0, 45.0));
        // The goal pose covers itself exactly.
        let goal = PushT::new([50.0, 50.0, GOAL_POSE[0], GOAL_POSE[1], GOAL_POSE[2]]);
        assert!((goal.coverage() - 1.0).abs() < 1e-12, "{}", goal.coverage());
        assert!((goal.goal_area - 6300.0).abs() < 1e-9);
    }

    #[test]
    fn the_pusher_passes_through_walls_and_a_free_t_does_not_move() {
        let mut env = PushT::new([256.0, 100.0, 256.0, 300.0, 0.0]);
        for _ in 0..20 {
            env.step([-50.0, 100.0]);
        }
        let s = env.state();
        assert!(s[0] < 0.0, "the kinematic pusher ignores walls: {s:?}");
        assert_eq!(&s[2..], &[256.0, 300.0, 0.0], "nothing touched the T");
    }

    #[test]
    fn disturbances_keep_the_whole_t_inside_the_walls() {
        let mut env = PushT::new([100.0, 100.0, 256.0, 300.0, 0.5]);
        let at = env.disturb([3.0, -4.0]);
        assert!((at[0] - 259.0).abs() < 1e-9 && (at[1] - 296.0).abs() < 1e-9, "{at:?}");
        let at = env.disturb([1000.0, 1000.0]);
        let vertices: Vec<Vec2> = env.block_polygons().into_iter().flatten().collect();
        let max_x = vertices.iter().map(|v| v.x).fold(f64::MIN, f64::max);
        let max_y = vertices.iter().map(|v| v.y).fold(f64::MIN, f64::max);
        assert!(
            (max_x - 504.0).abs() < 1e-9 && (max_y - 504.0).abs() < 1e-9,
            "{at:?}: {max_x} {max_y}"
        );
        assert_eq!(env.velocities()[2..], [0.0; 3]);
        assert_eq!(env.state()[4], 0.5);
    }

    #[test]
    fn pushing_the_bar_moves_the_t_along_the_push() {
        // The bar's outer edge is local y = 0: push from above (smaller y) straight down.
        let mut env = PushT::new([256.0, 250.0, 256.0, 300.0, 0.0]);
        let mut last = env.step([256.0, 250.0]).state;
        for _ in 0..10 {
            last = env.step([256.0, 330.0]).state;
        }
        assert!(last[3] > 305.0, "the T was pushed down: {last:?}");
        assert!(
            (last[2] - 256.0).abs() < 1e-6
                && last[4].min(2.0 * std::f64::consts::PI - last[4]) < 1e-6,
            "a centred push does not turn it: {last:?}"
        );
        assert!(last[1] - last[3] < -AGENT_RADIUS + 1.0, "the pusher stays at the bar: {last:?}");
    }
}
