//! Times on a model's time grid: predicted times that come out as exact grid
//! multiples, and the range of timestamps the service accepts.
//!
//! `start + k * dt` in binary floating point drifts off the decimal grid
//! (`0.45 + 3 * 0.05 = 0.6000000000000001`). [`grid_times`] computes the times in
//! integer units of the finest decimal place of `start` and `dt` (both short
//! decimals in practice), so each time is the double nearest to the exact decimal
//! (`0.6`); where that is impossible (a start with 17 significant digits) it
//! falls back to the plain sum.

use super::error::ServiceError;

/// Timestamps may be at most this many model time steps from 0. Beyond it a
/// double cannot tell a time step apart to a thousandth (its spacing at
/// 4.5e12 steps is about 1/1000 of a step), and predicted times lose the grid.
pub const MAX_TIME_STEPS: f64 = 4.5e12;

/// Checks that a timestamp is finite and within [`MAX_TIME_STEPS`] steps of 0.
pub fn check_timestamp(field: &str, t: f64, time_step: f64) -> Result<(), ServiceError> {
    if !t.is_finite() {
        return Err(ServiceError::invalid(field, format!("{t} is not finite")));
    }
    let limit = time_step * MAX_TIME_STEPS;
    if t.abs() > limit {
        return Err(ServiceError::invalid(
            field,
            format!(
                "{t:e} is out of range: at most {limit:e} in absolute value ({MAX_TIME_STEPS:e} time steps of {time_step}); beyond that a double cannot resolve the model's time grid"
            ),
        ));
    }
    Ok(())
}

/// Digits after the decimal point of the shortest representation of `x` that
/// reads back as `x` (Rust's `Display` for `f64` writes no exponent).
fn decimals(x: f64) -> usize {
    let text = x.to_string();
    text.find('.').map_or(0, |i| text.len() - i - 1)
}

/// The times `start + k * dt` for `k = 1..=n`, exact on the decimal grid (see
/// the module docs).
pub fn grid_times(start: f64, dt: f64, n: usize) -> Vec<f64> {
    let plain = || (1..=n).map(|k| start + k as f64 * dt).collect();
    let places = decimals(start).max(decimals(dt));
    if places > 15 || !start.is_finite() || !dt.is_finite() {
        return plain();
    }
    let scale = 10f64.powi(places as i32);
    let (units, step) = ((start * scale).round(), (dt * scale).round());
    const EXACT: f64 = 9_007_199_254_740_992.0; // 2^53: integers up to here are exact
    if units / scale != start || step / scale != dt || units.abs() + n as f64 * step.abs() >= EXACT {
        return plain();
    }
    (1..=n).map(|k| (units + k as f64 * step) / scale).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::error::ErrorKind;

    #[test]
    fn grid_times_are_exact_decimals() {
        // The case: the plain sum gives 0.6000000000000001.
        assert_ne!(0.45 + 3.0 * 0.05, 0.6);
        let t = grid_times(0.45, 0.05, 10);
        assert_eq!(t[2], 0.6);
        assert_eq!(
            t.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(" "),
            "0.5 0.55 0.6 0.65 0.7 0.75 0.8 0.85 0.9 0.95"
        );
        // Every step of a long horizon is the exact decimal, also for other grids and starts.
        for (start, dt) in [(0.0, 0.05), (12.3, 0.2), (1_718_000_000.1, 0.1), (-0.35, 0.05), (7.0, 0.25)] {
            for (k, v) in grid_times(start, dt, 200).iter().enumerate() {
                let places = decimals(start).max(decimals(dt));
                let expected: f64 = format!("{:.*}", places, start + (k + 1) as f64 * dt).parse().unwrap();
                assert_eq!(*v, expected, "start {start} dt {dt} step {}", k + 1);
                assert!(decimals(*v) <= places, "{v}");
            }
        }
        // A start that is not a short decimal keeps the plain sum.
        let odd = 0.1 + 0.2;
        assert_eq!(grid_times(odd, 0.05, 2), vec![odd + 0.05, odd + 0.1]);
    }

    #[test]
    fn absurd_timestamps_are_refused() {
        assert!(check_timestamp("timestamp", 1_718_000_000.0, 0.05).is_ok());
        assert!(check_timestamp("timestamp", -5.0, 0.05).is_ok());
        for bad in [1e308, -1e300, f64::INFINITY, f64::NAN, 0.05 * MAX_TIME_STEPS * 1.01] {
            let e = check_timestamp("measurement.timestamp", bad, 0.05).unwrap_err();
            assert_eq!((e.kind, e.field.as_str()), (ErrorKind::InvalidArgument, "measurement.timestamp"), "{bad}");
            assert!(e.message.len() < 200, "{}", e.message);
        }
    }
}
