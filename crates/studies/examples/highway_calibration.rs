//! Compares the simulator's default traffic with the 22 real US-101 CommonRoad
//! windows and prints a markdown table, plus the simulator's speed.
//!
//! `cargo run --release --example highway_calibration [CSV] [DURATION_S] [SEEDS]`
//! (defaults: the shared CSV, 600 s recorded per run, 3 seeds). With the
//! environment variable `SIM_CONFIG_JSON` set to a JSON `SimulatorConfig`, that
//! config replaces the defaults (its seed and duration are overridden), which
//! is how parameter scans are run without recompiling; `--print-config` prints
//! the default config as JSON.

use std::time::Instant;

use anyhow::Context;
use gantrack_highway::calibration::{CalibrationOptions, comparison_table, traffic_statistics};
use gantrack_highway::commonroad::load_commonroad_csv;
use gantrack_highway::simulator::{SimulatorConfig, simulate};

fn main() -> anyhow::Result<()> {
    if std::env::args().any(|a| a == "--print-config") {
        println!("{}", serde_json::to_string_pretty(&SimulatorConfig::default())?);
        return Ok(());
    }
    let base = match std::env::var("SIM_CONFIG_JSON") {
        Ok(json) => serde_json::from_str(&json).context("SIM_CONFIG_JSON")?,
        Err(_) => SimulatorConfig::default(),
    };
    let mut args = std::env::args().skip(1);
    let csv = args.next().unwrap_or_else(|| "/work/shared/data/ngsim/us101_commonroad_tracks.csv".into());
    let duration_s: f64 = args.next().map_or(Ok(600.0), |a| a.parse()).context("DURATION_S")?;
    let seeds: u64 = args.next().map_or(Ok(3), |a| a.parse()).context("SEEDS")?;

    let real = load_commonroad_csv(&csv).with_context(|| format!("loading {csv}"))?;
    let options = CalibrationOptions::default();
    let real_stats = traffic_statistics(&real, &options);

    let mut simulated = Vec::new();
    let mut cpu_s = 0.0;
    let mut vehicle_hours = 0.0;
    for seed in 0..seeds {
        let config = SimulatorConfig { seed, duration_s, ..base.clone() };
        let start = Instant::now();
        let output = simulate(&config)?;
        cpu_s += start.elapsed().as_secs_f64();
        vehicle_hours += output.stats.simulated_vehicle_hours;
        eprintln!(
            "seed {seed}: {} tracks, {} inserted, {} arrivals dropped, {} lane changes started, {} overlaps, min gap {:.2} m",
            output.recording.tracks.len(),
            output.stats.vehicles_inserted,
            output.stats.arrivals_dropped,
            output.stats.lane_changes_started,
            output.stats.overlaps,
            output.stats.min_gap_m
        );
        simulated.push(output.recording);
    }
    let sim_stats = traffic_statistics(&simulated, &options);
    println!("{}", comparison_table(&sim_stats, &real_stats));
    println!(
        "simulator: {vehicle_hours:.1} simulated vehicle-hours (whole road, warm-up included) in {cpu_s:.2} s wall time = {:.1} vehicle-hours per second",
        vehicle_hours / cpu_s
    );
    Ok(())
}
