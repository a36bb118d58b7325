//! From a model card's tracking defaults (and a scene's overrides) to the filter's settings:
//! the process noise the proposal adds, the state scales, roughening and the gate. The
//! service and the studies build their filters through [`TrackingSetup`], so a study of the
//! defaults measures exactly what a scene without options gets.

use super::TrackingError;
use super::clustering::ClusteringOptions;
use super::filter::{FilterOptions, Roughening};
use super::gating::{DEFAULT_GATE_LEVEL, DEFAULT_REACQUIRE_AFTER, GatingOptions};
use super::proposal::{ComponentNoise, ProcessNoise, StateScale};
use gantrack_core::model::tracking::{NoiseKind, TrackingDefaults};

/// Roughening constant used when a card has no tracking defaults (Gordon et al.'s 0.2).
pub const FALLBACK_ROUGHENING: f64 = 0.2;

/// The filter settings of one scene (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct TrackingSetup {
    /// Particles over all components.
    pub particles: usize,
    /// Extra process noise per state component.
    pub noise: Vec<ComponentNoise>,
    /// Roughening constant (0 = off).
    pub roughening: f64,
    /// Gate level (0 = no gate).
    pub gate_level: f64,
    /// Consecutive rejections before re-acquisition.
    pub reacquire_after: usize,
    /// The guided proposal (see `FilterOptions::guided`).
    pub guided: bool,
}

fn component_noise(kind: NoiseKind, std: f64) -> ComponentNoise {
    match kind {
        NoiseKind::Absolute => ComponentNoise::Additive(std as f32),
        NoiseKind::Relative => ComponentNoise::Relative(std as f32),
        NoiseKind::None => ComponentNoise::None,
    }
}

impl TrackingSetup {
    /// The card's defaults.
    pub fn from_defaults(defaults: &TrackingDefaults) -> Self {
        Self {
            particles: defaults.particles,
            noise: defaults.process_noise.iter().map(|c| component_noise(c.kind, c.std)).collect(),
            roughening: defaults.roughening,
            gate_level: defaults.gate_level,
            reacquire_after: defaults.reacquire_after,
            guided: defaults.guided,
        }
    }

    /// For a card without tracking defaults: no extra process noise (relative, as the scene
    /// option `process_noise` has always been), the standard gate and roughening.
    pub fn fallback(state_dim: usize, particles: usize) -> Self {
        Self {
            particles,
            noise: vec![ComponentNoise::Relative(0.0); state_dim],
            roughening: FALLBACK_ROUGHENING,
            gate_level: DEFAULT_GATE_LEVEL,
            reacquire_after: DEFAULT_REACQUIRE_AFTER,
            guided: false,
        }
    }

    /// From the card if it has defaults, else [`Self::fallback`].
    pub fn for_card(defaults: Option<&TrackingDefaults>, state_dim: usize, fallback_particles: usize) -> Self {
        defaults.map_or_else(|| Self::fallback(state_dim, fallback_particles), Self::from_defaults)
    }

    /// The same setup with other noise levels (one per component), keeping each component's
    /// kind (a component without noise stays without).
    pub fn with_noise_std(mut self, std: &[f64]) -> Self {
        self.noise = self.noise.iter().zip(std).map(|(c, q)| c.with_std(*q as f32)).collect();
        self
    }

    /// The process noise the proposal adds.
    pub fn process_noise(&self) -> ProcessNoise {
        ProcessNoise::PerComponent(self.noise.clone())
    }

    /// The scale of every state component (for roughening and re-acquisition).
    pub fn scales(&self) -> Vec<StateScale> {
        self.noise.iter().map(|c| c.scale()).collect()
    }

    /// The filter options: this setup plus a seed, clustering and the gate's channel groups
    /// (e.g. the state components of each agent).
    pub fn filter_options(
        &self,
        seed: u64,
        clustering: ClusteringOptions,
        groups: Vec<Vec<usize>>,
    ) -> Result<FilterOptions, TrackingError> {
        let options = FilterOptions {
            clustering,
            roughening: (self.roughening > 0.0).then_some(Roughening { constant: self.roughening }),
            gating: (self.gate_level > 0.0).then_some(GatingOptions {
                level: self.gate_level,
                groups,
                reacquire_after: self.reacquire_after,
            }),
            scales: self.scales(),
            guided: self.guided,
            ..FilterOptions::new(self.particles, seed)
        };
        options.validate()?;
        Ok(options)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::model::tracking::ComponentNoiseSpec;

    #[test]
    fn card_defaults_become_filter_options() {
        let defaults = TrackingDefaults {
            particles: 150,
            process_noise: vec![
                ComponentNoiseSpec { kind: NoiseKind::Relative, std: 0.03 },
                ComponentNoiseSpec { kind: NoiseKind::Absolute, std: 0.5 },
                ComponentNoiseSpec { kind: NoiseKind::None, std: 0.0 },
            ],
            roughening: 0.1,
            gate_level: 0.99,
            reacquire_after: 4,
            guided: false,
            fit: None,
        };
        let setup = TrackingSetup::for_card(Some(&defaults), 3, 100);
        assert_eq!(setup.scales(), vec![StateScale::Relative, StateScale::Absolute, StateScale::Fixed]);
        let o = setup.filter_options(7, ClusteringOptions::default(), vec![vec![0, 1], vec![2]]).unwrap();
        assert_eq!((o.particles, o.seed), (150, 7));
        assert_eq!(o.roughening, Some(Roughening { constant: 0.1 }));
        let g = o.gating.unwrap();
        assert_eq!((g.level, g.reacquire_after, g.groups.len()), (0.99, 4, 2));
        let over = setup.with_noise_std(&[0.1, 0.2, 0.3]);
        assert_eq!(
            over.noise,
            vec![ComponentNoise::Relative(0.1), ComponentNoise::Additive(0.2), ComponentNoise::None]
        );
        let fallback = TrackingSetup::for_card(None, 2, 100);
        assert_eq!(fallback.process_noise(), ProcessNoise::PerComponent(vec![ComponentNoise::Relative(0.0); 2]));
        assert_eq!(
            fallback.filter_options(0, ClusteringOptions::default(), vec![]).unwrap().gating.unwrap().level,
            DEFAULT_GATE_LEVEL
        );
        let off = TrackingSetup { gate_level: 0.0, roughening: 0.0, ..fallback };
        let o = off.filter_options(0, ClusteringOptions::default(), vec![]).unwrap();
        assert!(o.gating.is_none() && o.roughening.is_none());
    }
}
