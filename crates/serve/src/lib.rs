//! `msfm serve`: a trained policy behind HTTP/JSON. `GET /health`, `GET /info` (the observation
//! schema, action format, horizon, sampler) and `POST /act` (observations in, decoded actions
//! out, with each plan's off-manifold measure and the planning time). Requests that arrive
//! together are planned in one batch by a single planner thread (`planner`); bad requests are
//! refused with the field at fault (`request`) before they reach it.

mod bench;
mod client;
mod error;
mod info;
mod planner;
mod request;
mod server;

pub use bench::{LoadReport, load, probe_body};
pub use client::{Reply, send};
pub use error::ServeError;
pub use info::{Info, SolverInfo};
pub use planner::Plan;
pub use request::{ActRequest, RequestError, Row, Schema, parse};
pub use server::{ServeOptions, Server, shutdown_signal};
