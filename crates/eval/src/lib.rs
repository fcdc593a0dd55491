//! The robocerebra-mini MuJoCo suite and closed-loop evaluation (DESIGN §7).
//!
//! - [`scene`], [`sim`]: the tabletop, its physics at 20 Hz control and both cameras.
//! - [`task`]: task families, ordered subtasks with commands and goal predicates, cases.
//! - [`condition`]: the six evaluation conditions and their perturbations.
//! - [`skill`], [`executor`]: waypoint controllers (the scripted expert) and the chunk
//!   proposer the selector picks prefixes of ([`executor::Executor`] for others).
//! - [`collect`]: demonstrations and rollouts recorded as LeRobot datasets.
//! - [`policy`], [`closed_loop`]: the trained planner and selector in the loop of the
//!   supplement's Algorithm 2, and the baselines in the same harness.
//! - [`results`], [`report`], [`run`]: `results.jsonl`, metrics, reports, `eval sim`.

pub mod closed_loop;
pub mod collect;
pub mod condition;
pub mod config;
pub mod error;
pub mod executor;
pub mod policy;
pub mod report;
pub mod results;
pub mod rng;
pub mod run;
pub mod scene;
pub mod sim;
pub mod skill;
pub mod task;
pub mod workers;

pub use error::{EvalError, Result};
