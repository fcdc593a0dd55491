//! One module per top-level command.

pub mod bench;
pub mod bench_model;
pub mod dataset;
pub mod eval;
pub mod import;
pub mod labels;
pub mod train;
