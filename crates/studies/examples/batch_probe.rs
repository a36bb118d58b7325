//! Measures the generator's `sample_actions` cost per row at several batch sizes
//! (toy and vehicle sizes, random weights): does batching the filter updates of
//! several scenes into one generator call pay off? Prints ms per call and µs per row.

use std::time::Instant;

use gantrack_core::config::ModelConfig;
use gantrack_core::model::normaliser::Normaliser;
use gantrack_infer::inference::GeneratorWeights;
use gantrack_infer::rollout::{ActionSampler, Predictor};
use rand::SeedableRng;
use rand::rngs::StdRng;

fn main() -> anyhow::Result<()> {
    for (label, config) in
        [("toy (S=2, z=16)", ModelConfig::toy()), ("vehicle (S=22, A=7, z=128)", ModelConfig::vehicle(22, 7))]
    {
        let mut rng = StdRng::seed_from_u64(0);
        let weights = GeneratorWeights::init(&config, &mut rng)?;
        let p = Predictor::new(config.clone(), weights, Normaliser::identity(config.state_dim, config.action_dim))?;
        for rows in [100usize, 200, 400, 800, 1600] {
            let hist = vec![0.5f32; rows * config.history_len * config.state_dim];
            let mut out = vec![0.0f32; rows * config.action_dim];
            let reps = (4000 / rows).max(3);
            p.sample_actions(&hist, rows, &mut rng, &mut out)?;
            let mut times = Vec::new();
            for _ in 0..reps {
                let t = Instant::now();
                p.sample_actions(&hist, rows, &mut rng, &mut out)?;
                times.push(t.elapsed().as_secs_f64());
            }
            times.sort_by(f64::total_cmp);
            let median = times[times.len() / 2];
            println!(
                "{label}: {rows} rows: median {:.2} ms per call, {:.1} us per row",
                median * 1e3,
                median * 1e6 / rows as f64
            );
        }
    }
    Ok(())
}
