//! How detections at any rate map onto the model's time grid.
//!
//! The grid starts at the first frame's time `t0` and steps by the model's
//! `dt` (0.2 s for the highway model): `t_k = t0 + k dt`. A frame at time `t`
//! belongs to **cell** `k = ceil((t - t0) / dt - ε)` with `ε` =
//! [`GRID_JITTER`] (so cell `k` holds the times in `(t_{k-1} + ε dt, t_k + ε dt]`).
//! A cell is **closed**, and grid step `k` processed, as soon as a frame on
//! the grid point (within `ε dt` of `t_k`) or any later frame arrives; so at
//! 10 Hz every second frame closes a cell at once, and an off-grid frame waits
//! in its open cell for at most one step. When a cell closes, each vehicle's
//! **latest** detection in it is moved to `t_k` with its speed (the given one,
//! else its tracked speed): `s + v (t_k - t)`, `d` unchanged. Cells with no
//! frame at all are missing frames: the filters predict through them.

/// A frame within this fraction of a step of a grid point counts as on it.
pub const GRID_JITTER: f64 = 0.1;

/// Where a frame falls on the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placement {
    /// Its cell.
    pub cell: i64,
    /// Whether it is on the cell's grid point (it closes the cell).
    pub on_grid: bool,
}

/// The grid of one scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    /// `t0`.
    pub origin: f64,
    /// `dt`.
    pub step: f64,
}

impl Grid {
    /// The cell of time `t`.
    pub fn place(&self, t: f64) -> Placement {
        let x = (t - self.origin) / self.step;
        let cell = (x - GRID_JITTER).ceil();
        let on_grid = (x - cell).abs() <= GRID_JITTER;
        Placement { cell: cell as i64, on_grid }
    }

    /// `t_k`.
    pub fn time(&self, cell: i64) -> f64 {
        self.origin + cell as f64 * self.step
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ten_hertz_frames_close_every_second_cell() {
        let g = Grid { origin: 5.0, step: 0.2 };
        let places: Vec<Placement> = (0..6).map(|i| g.place(5.0 + 0.1 * i as f64)).collect();
        let cells: Vec<i64> = places.iter().map(|p| p.cell).collect();
        assert_eq!(cells, [0, 1, 1, 2, 2, 3]);
        let on: Vec<bool> = places.iter().map(|p| p.on_grid).collect();
        assert_eq!(on, [true, false, true, false, true, false]);
        // Jitter within a tenth of a step stays on the grid point.
        assert_eq!(g.place(5.0 + 0.2 + 0.015), Placement { cell: 1, on_grid: true });
        assert_eq!(g.place(5.0 + 0.2 - 0.015), Placement { cell: 1, on_grid: true });
        // 3 Hz: every frame off the grid but the first.
        assert_eq!(g.place(5.0 + 1.0 / 3.0), Placement { cell: 2, on_grid: false });
        assert!((g.time(3) - 5.6).abs() < 1e-12);
    }
}
