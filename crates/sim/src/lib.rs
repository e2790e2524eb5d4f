//! A native Push-T simulator faithful to gym-pusht 0.1.8 on pymunk 6.11.1 (Chipmunk 7.0.3):
//! the few algorithms the scene uses, ported in f64 with the reference's step order, contact
//! generation, bias impulses, warm starting and contact persistence (shared
//! docs/pusht_env.md). Also the coverage reward, the dataset's keypoints and frames.

mod collision;
mod coverage;
mod error;
mod pusht;
mod render;
mod replay;
mod space;
mod trajectory;
mod vec2;

pub use error::SimError;
pub use pusht::{
    AGENT_RADIUS, DT, GOAL_POSE, K_P, K_V, KEYPOINTS, PushT, SUBSTEPS, SUCCESS_COVERAGE, State,
    Step, Velocities,
};
pub use render::{Frame, write_gif};
pub use replay::{EpisodeReplay, replay};
pub use trajectory::{Teleport, Trajectory, read_trajectories, teacher_forced_errors};
pub use vec2::Vec2;
