//! Pieces shared by the bench binaries: the options every bench takes, the
//! round-robin timing loop, the summary of a case's times, and a timing-only
//! system.
//!
//! Each bench binary compiles this module and uses a subset of it.
#![allow(dead_code)]

use std::time::Instant;

use gantrack_core::systems::DynamicSystem;

/// Sets environment variables a bench needs (one gemm thread; candle's exact
/// double backprop).
///
/// # Safety
/// `set_var` is sound only while no other thread reads or writes the
/// environment: call this as the first statement of `main`, before any thread
/// (rayon pool, runtime) exists.
pub unsafe fn set_env_first(vars: &[(&str, &str)]) {
    for (name, value) in vars {
        // SAFETY: the caller promises no other thread exists yet (see above).
        unsafe { std::env::set_var(name, value) };
    }
}

/// The command line every bench takes: `--reps N`, `--warmup N`,
/// `--only SUBSTRING` (cases whose name contains it), `--json FILE` (write
/// the medians), and the bench's own `--name value` options.
pub struct BenchArgs {
    args: Vec<String>,
    /// Measured rounds.
    pub reps: usize,
    /// Unmeasured rounds first.
    pub warmup: usize,
    /// Only the cases whose name contains this.
    pub only: Option<String>,
    /// Where to write the medians as JSON.
    pub json: Option<String>,
}

impl BenchArgs {
    /// Reads the process arguments, with these defaults for `--reps` and `--warmup`.
    pub fn parse(default_reps: usize, default_warmup: usize) -> Self {
        let args: Vec<String> = std::env::args().collect();
        let mut parsed = Self { args, reps: default_reps, warmup: default_warmup, only: None, json: None };
        parsed.reps = parsed.value("--reps").and_then(|v| v.parse().ok()).unwrap_or(default_reps);
        parsed.warmup = parsed.value("--warmup").and_then(|v| v.parse().ok()).unwrap_or(default_warmup);
        parsed.only = parsed.value("--only");
        parsed.json = parsed.value("--json");
        parsed
    }

    /// The value after `name`, if given.
    pub fn value(&self, name: &str) -> Option<String> {
        self.args.iter().position(|a| a == name).and_then(|i| self.args.get(i + 1)).cloned()
    }

    /// Whether a case of this name runs (`--only`).
    pub fn selects(&self, case: &str) -> bool {
        self.only.as_deref().is_none_or(|only| case.contains(only))
    }
}

/// Runs every case once per round, `warmup` unmeasured rounds then `reps`
/// measured ones, round-robin so that machine load hits the cases alike.
/// `run` runs one case and returns what it measured (given the start
/// instant); the result holds, per case, its measured rounds' values.
pub fn round_robin<C, M>(cases: &mut [C], args: &BenchArgs, mut run: impl FnMut(&mut C, Instant) -> M) -> Vec<Vec<M>> {
    let mut measured: Vec<Vec<M>> = (0..cases.len()).map(|_| Vec::with_capacity(args.reps)).collect();
    for round in 0..args.warmup + args.reps {
        for (case, out) in cases.iter_mut().zip(&mut measured) {
            let value = run(case, Instant::now());
            if round >= args.warmup {
                out.push(value);
            }
        }
    }
    measured
}

/// Milliseconds since `start`.
pub fn elapsed_ms(start: Instant) -> f64 {
    start.elapsed().as_secs_f64() * 1e3
}

/// Linear-interpolated quantile `p` of sorted values (at least one).
pub fn quantile(sorted: &[f64], p: f64) -> f64 {
    let pos = p * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// Median, quartiles and minimum of a case's times (ms).
pub struct Spread {
    /// Median.
    pub median: f64,
    /// First quartile.
    pub p25: f64,
    /// Third quartile.
    pub p75: f64,
    /// Minimum.
    pub min: f64,
    /// Measured rounds.
    pub reps: usize,
}

impl Spread {
    /// The spread of `times` (sorted here; at least one).
    pub fn of(times: &mut [f64]) -> Self {
        times.sort_by(f64::total_cmp);
        Self {
            median: quantile(times, 0.5),
            p25: quantile(times, 0.25),
            p75: quantile(times, 0.75),
            min: times[0],
            reps: times.len(),
        }
    }

    /// The JSON record of a case: `median_ms`, `p25_ms`, `p75_ms`, `min_ms`,
    /// `reps`, then `extra` fields.
    pub fn json(&self, extra: &[(&str, serde_json::Value)]) -> serde_json::Value {
        let mut record = serde_json::json!({
            "median_ms": self.median, "p25_ms": self.p25, "p75_ms": self.p75, "min_ms": self.min, "reps": self.reps,
        });
        if let Some(map) = record.as_object_mut() {
            for (name, value) in extra {
                map.insert((*name).to_string(), value.clone());
            }
        }
        record
    }
}

/// Writes the per-case records to `--json FILE`, if given (a failure is reported, not fatal).
pub fn write_json(args: &BenchArgs, records: serde_json::Map<String, serde_json::Value>) {
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&records).unwrap_or_default();
        if let Err(e) = std::fs::write(path, text) {
            eprintln!("cannot write {path}: {e}");
        }
    }
}

/// The network sizes the benches time, as the PyTorch reference does: toy and vehicle.
pub struct Size {
    /// Case name prefix.
    pub name: &'static str,
    /// State components.
    pub state: usize,
    /// Action components.
    pub action: usize,
    /// Noise dimension.
    pub noise: usize,
}

/// Toy (state 2, action 2, noise 16) and vehicle (state 12, action 7, noise 128).
pub const SIZES: [Size; 2] =
    [Size { name: "toy", state: 2, action: 2, noise: 16 }, Size { name: "vehicle", state: 12, action: 7, noise: 128 }];

/// Adds the action to the first `action_dim` state components: a system for
/// timing only, as the PyTorch reference does for the vehicle sizes.
pub struct AddToFirst {
    pub state_dim: usize,
    pub action_dim: usize,
}

impl DynamicSystem for AddToFirst {
    fn name(&self) -> &str {
        "bench-additive"
    }
    fn state_dim(&self) -> usize {
        self.state_dim
    }
    fn action_dim(&self) -> usize {
        self.action_dim
    }
    fn sample_period(&self) -> f64 {
        1.0
    }
    fn apply_action(&self, state: &[f32], action: &[f32], next: &mut [f32]) {
        next.copy_from_slice(state);
        for (n, a) in next.iter_mut().zip(action) {
            *n += a;
        }
    }
}
