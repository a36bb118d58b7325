//! Evaluation: distribution statistics and the paper's studies.

pub mod stats;
pub mod tracking;
