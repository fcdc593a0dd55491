//! Training of the SparkVLA selector. So far this crate holds the objective, the
//! paper's Algorithm 3 ([`loss::selector_loss`]).

pub mod loss;
