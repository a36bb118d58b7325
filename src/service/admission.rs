//! The overload policy: new scenes are admitted while the compute they reserve fits the
//! worker pool, and refused with RESOURCE_EXHAUSTED (HTTP 429) beyond it, so that the scenes
//! already tracked keep their latency instead of every scene's latency growing with the queue.
//!
//! Each scene reserves its modelled load, in worker-seconds per second: the expected message
//! rate (`--admission-update-hz`) times the modelled CPU time of one filter update,
//!
//! `t_update = cost_scale x (UPDATE_OVERHEAD_S + particles x flops_per_particle / WORKER_FLOPS)`,
//!
//! `flops_per_particle` being the generator's matrix products for re-running the model's
//! window (`GeneratorWeights::flops_per_row`; 2.97 MFLOP for the highway model). The pool
//! admits up to `workers x --admission-utilisation` worker-seconds per second.
//!
//! The constants come from the service load measurement of 2026-12-13 on a quiet 2-core
//! Xeon (`docs/results/service-load.md`): 0.6 ms of per-update work outside the generator
//! (validation, measurement update, estimate, gRPC), and 80 GFLOP/s per worker chosen so that
//! the model reproduces the largest sustained N there (highway, 100 particles: 4.3 ms per
//! update, 34 scenes admitted at 10 Hz on 2 workers against 35 sustained with p99 < 100 ms;
//! Lotka-Volterra: 2.3 ms, 63 admitted against 70 sustained). Two constants fitted to two
//! measurements: on another CPU, or with the bf16 path, scale them with
//! `--admission-cost-scale` (below 1 on a faster machine) after measuring with
//! `examples/loadtest` (README, "Capacity and overload").

use super::config::Admission as AdmissionConfig;

/// Per-update CPU time outside the generator's products, seconds.
pub const UPDATE_OVERHEAD_S: f64 = 0.6e-3;
/// Generator FLOP/s one worker sustains in a filter update.
pub const WORKER_FLOPS: f64 = 80e9;

/// The admission budget of one server.
#[derive(Debug, Clone, PartialEq)]
pub struct Admission {
    update_hz: f64,
    cost_scale: f64,
    capacity: f64,
}

impl Admission {
    /// The budget of `workers` workers under `config`.
    pub fn new(config: &AdmissionConfig, workers: usize) -> Self {
        Self {
            update_hz: config.admission_update_hz,
            cost_scale: config.admission_cost_scale,
            capacity: workers as f64 * config.admission_utilisation,
        }
    }

    /// Whether the compute budget applies (`--admission-update-hz 0` turns it off).
    pub fn enabled(&self) -> bool {
        self.update_hz > 0.0
    }

    /// Messages per second per scene the budget provisions for.
    pub fn update_hz(&self) -> f64 {
        self.update_hz
    }

    /// Worker-seconds per second the pool admits.
    pub fn capacity(&self) -> f64 {
        self.capacity
    }

    /// Modelled CPU seconds of one filter update of `particles` particles.
    pub fn update_seconds(&self, flops_per_particle: u64, particles: usize) -> f64 {
        self.cost_scale * (UPDATE_OVERHEAD_S + particles as f64 * flops_per_particle as f64 / WORKER_FLOPS)
    }

    /// The load a scene reserves, worker-seconds per second (0 when the budget is off).
    pub fn scene_load(&self, flops_per_particle: u64, particles: usize) -> f64 {
        if self.enabled() { self.update_hz * self.update_seconds(flops_per_particle, particles) } else { 0.0 }
    }

    /// Whether `load` more fits beside `in_use`.
    pub fn fits(&self, in_use: f64, load: f64) -> bool {
        !self.enabled() || in_use + load <= self.capacity + 1e-9
    }

    /// How many scenes of this size fit into an empty server (for logs and docs).
    pub fn scenes_that_fit(&self, flops_per_particle: u64, particles: usize) -> Option<usize> {
        let load = self.scene_load(flops_per_particle, particles);
        (self.enabled() && load > 0.0).then(|| ((self.capacity + 1e-9) / load).floor() as usize)
    }
}

/// Load as integer micro-units (worker-microseconds per second), for an atomic sum.
pub fn to_micros(load: f64) -> u64 {
    (load * 1e6).ceil() as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn admission(hz: f64, workers: usize) -> Admission {
        let config =
            AdmissionConfig { admission_update_hz: hz, admission_utilisation: 0.75, admission_cost_scale: 1.0 };
        Admission::new(&config, workers)
    }

    /// The defaults reproduce the measured capacities they were fitted to (see the module docs).
    #[test]
    fn the_defaults_admit_what_was_measured_to_be_sustained() {
        let a = admission(10.0, 2);
        // Highway: 2.97 MFLOP per particle; Lotka-Volterra (input 18, LSTM 128, head 64 x 4): 1.40.
        assert_eq!(a.scenes_that_fit(2_970_000, 100), Some(34));
        assert_eq!(a.scenes_that_fit(1_400_000, 100), Some(63));
        // Twice the particles, about half the scenes; twice the workers, twice the scenes.
        assert_eq!(a.scenes_that_fit(2_970_000, 200), Some(18));
        assert_eq!(admission(10.0, 4).scenes_that_fit(2_970_000, 100), Some(69));
        let off = admission(0.0, 2);
        assert!(!off.enabled() && off.fits(1e9, 1e9) && off.scenes_that_fit(2_970_000, 100).is_none());
        assert!(a.fits(1.0, 0.5) && !a.fits(1.2, 0.31));
    }
}
