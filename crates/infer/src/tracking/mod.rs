//! Mixture particle filter with the generator as implicit proposal (paper Section III-C,
//! equations 6-8; Vermaak, Doucet and Pérez 2003, "Maintaining multi-modality through mixture
//! tracking").
//!
//! The posterior is a mixture `f(x_k | z^k) = Σ_n π_{n,k} f_n(x_k | z^k)` whose components are
//! weighted particle sets. Each particle carries its own history window (the generator's
//! condition); the prior update of every particle of every component is ONE batched
//! [`Proposal::propagate`] call, which for the generator is one
//! [`crate::rollout::ActionSampler::sample_actions`] call. Because the generator has no density,
//! the importance weight is the measurement likelihood alone.
//!
//! Modules:
//! - [`filter`]: [`MixtureFilter`], its options, initial beliefs, estimates and futures.
//! - [`proposal`]: the [`Proposal`] trait and its adapters: the generator
//!   ([`GeneratorProposal`]), the true Lotka-Volterra dynamics with process noise
//!   ([`LvOracleProposal`]) and a naive constant-velocity model ([`ConstantVelocityProposal`]);
//!   optional extra [`ProcessNoise`] on the generator.
//! - [`measurement`]: the [`MeasurementModel`] trait, [`Measurement`] (possibly partial) and
//!   the Gaussian model on any subset of state components ([`GaussianMeasurement`]).
//! - [`resampling`]: systematic (default), stratified, residual and multinomial offspring counts.
//! - [`clustering`]: k-means re-clustering with merge and split rules and a component cap.
//!
//! Use (one filter per tracked scene; `crates/studies/tests/tracking.rs` has the same as a compiled test):
//!
//! ```text
//! let model = load_model(dir, Some("lotka-volterra"))?;                 // once, shared
//! let proposal = Arc::new(GeneratorProposal::new(Arc::new(model.predictor), Arc::from(model.system))?);
//! let measurement = Arc::new(GaussianMeasurement::isotropic(2, vec![0, 1], 0.05)?);
//! let belief = InitialBelief::history(window, vec![0.05, 0.05]);      // or ::stationary(first z, ...)
//! let mut filter = MixtureFilter::new(proposal.clone(), measurement.clone(), &belief,
//!                                     FilterOptions::new(100, seed))?;
//! let report = filter.step(Some(&Measurement::from_optional(&[Some(x), None])), None)?;
//! report.estimate.components[0].{weight, mean, covariance, ess};
//! let futures = filter.sample_futures(100, 50, &mut rng)?;            // [K, horizon, S]
//! ```
//!
//! Invariants:
//! - This module never touches the network layer: nothing here imports candle, `gantrack_learn` or
//!   this crate's `inference` kernels;
//!   the generator is seen only through `ActionSampler` and `DynamicSystem` (checked by a test).
//! - Weights live in log space; within a component they are normalised (log-sum-exp 0), and
//!   the mixture weights sum to one.
//! - Input that a caller (e.g. the server) controls never panics: it is validated and rejected
//!   with a [`TrackingError`], and a failed call leaves the filter unchanged.

pub mod clustering;
pub mod filter;
pub mod measurement;
pub mod proposal;
pub mod resampling;

pub use clustering::ClusteringOptions;
pub use filter::{
    ComponentEstimate, Estimate, FilterOptions, Futures, Hypothesis, InitialBelief, MeasurementOutcome, MixtureFilter,
    ParticleSnapshot, StepReport,
};
pub use measurement::{GaussianMeasurement, Measurement, MeasurementModel};
pub use proposal::{ConstantVelocityProposal, Exterior, GeneratorProposal, LvOracleProposal, ProcessNoise, Proposal};
pub use resampling::ResamplingScheme;

use crate::rollout::RolloutError;

/// Errors of the tracking module. Every variant names what was wrong; a call that returns an
/// error leaves the filter exactly as it was.
#[derive(Debug, thiserror::Error)]
pub enum TrackingError {
    /// Filter options that cannot work (zero particles, threshold outside [0, 1], ...).
    #[error("invalid filter options: {0}")]
    InvalidOptions(String),
    /// An initial belief of the wrong shape, with non-finite values or without mass.
    #[error("invalid initial belief: {0}")]
    InvalidBelief(String),
    /// A measurement of the wrong shape, with NaN/infinite values or a bad covariance.
    #[error("invalid measurement: {0}")]
    InvalidMeasurement(String),
    /// Exterior information of the wrong shape or with non-finite values.
    #[error("invalid exterior information: {0}")]
    InvalidExterior(String),
    /// Weights that cannot be resampled (empty, NaN, negative, or no mass at all).
    #[error("invalid weights: {0}")]
    InvalidWeights(String),
    /// A proposal, measurement model or clustering setting that does not fit the filter.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// Every particle of every component was propagated to a non-finite state.
    #[error("the proposal produced non-finite states for all {0} particles")]
    ProposalDiverged(usize),
    /// The generator (or another action sampler) failed.
    #[error(transparent)]
    Rollout(#[from] RolloutError),
}

#[cfg(test)]
mod tests {
    /// The filter must see the generator only through `ActionSampler`: not even
    /// this crate's inference kernels (candle and the training crate are kept
    /// out of the whole crate by its manifest; `tests/dependency_graph.rs`).
    #[test]
    fn tracking_never_imports_the_network_layer() {
        let sources = [
            ("mod.rs", include_str!("mod.rs")),
            ("filter.rs", include_str!("filter.rs")),
            ("proposal.rs", include_str!("proposal.rs")),
            ("measurement.rs", include_str!("measurement.rs")),
            ("resampling.rs", include_str!("resampling.rs")),
            ("clustering.rs", include_str!("clustering.rs")),
        ];
        // Built from pieces so that this test's own source does not match.
        let forbidden = [
            ["candle", "_core"].concat(),
            ["candle", "_nn"].concat(),
            ["gantrack", "_learn"].concat(),
            ["crate::", "inference"].concat(),
            ["crate::", "kernels"].concat(),
        ];
        for (name, text) in sources {
            for word in &forbidden {
                let hit = text.lines().filter(|l| !l.trim_start().starts_with("//")).any(|l| {
                    l.match_indices(word.as_str()).any(|(i, _)| {
                        // A word must not match as the prefix of a longer identifier.
                        let after = l[i + word.len()..].chars().next();
                        !matches!(after, Some(c) if c.is_alphanumeric() || c == '_')
                    })
                });
                assert!(!hit, "crates/infer/src/tracking/{name} mentions {word}");
            }
        }
    }
}
