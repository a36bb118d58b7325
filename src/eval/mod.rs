//! Evaluation: distribution statistics and the paper's studies.

pub mod lotka_volterra;
pub mod stats;
