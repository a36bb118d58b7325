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

use std::collections::BTreeMap;

use crate::service::error::ServiceError;
use crate::service::time::check_timestamp;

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

/// The latest detection (time, detection) of each agent in a grid cell, by id.
pub type CellDetections<D> = BTreeMap<String, (f64, D)>;

/// A scene's clock: the grid, the open cell and the checks on frame times
/// (shared by every kind of detection scene).
#[derive(Debug, Clone)]
pub struct Clock<D> {
    step: f64,
    grid: Option<Grid>,
    last_time: Option<f64>,
    last_closed: Option<i64>,
    open: Option<(i64, CellDetections<D>)>,
}

impl<D: Clone> Clock<D> {
    /// A clock for a model stepping every `step` s; the grid starts at the first frame.
    pub fn new(step: f64) -> Self {
        Self { step, grid: None, last_time: None, last_closed: None, open: None }
    }

    /// The grid (None before the first frame).
    pub fn grid(&self) -> Option<Grid> {
        self.grid
    }

    /// The latest processed grid step.
    pub fn last_closed(&self) -> Option<i64> {
        self.last_closed
    }

    /// Time of the latest processed grid step.
    pub fn grid_time(&self) -> Option<f64> {
        self.last_closed.zip(self.grid).map(|(k, g)| g.time(k))
    }

    /// Checks a frame time without changing anything: finite, after the previous frame,
    /// at most `max_gap` grid steps after the last processed one.
    pub fn check(&self, t: f64, max_gap: usize) -> Result<(), ServiceError> {
        check_timestamp("timestamp", t, self.step)?;
        if let Some(last) = self.last_time {
            if t == last {
                return Err(ServiceError::invalid("timestamp", format!("{t} repeats the previous frame's time")));
            }
            if t < last {
                return Err(ServiceError::invalid(
                    "timestamp",
                    format!("{t} is before the previous frame at {last}; time must not go backwards"),
                ));
            }
        }
        if let (Some(grid), Some(closed)) = (self.grid, self.last_closed) {
            let gap = grid.place(t).cell - closed;
            if gap > max_gap as i64 {
                return Err(ServiceError::invalid(
                    "timestamp",
                    format!("{t} is {gap} grid steps after the last one; at most {max_gap} may be skipped"),
                ));
            }
        }
        Ok(())
    }

    /// Takes a checked frame: returns the grid steps it closes, in order, each with the
    /// latest detection of every agent in its cell (empty for cells without a frame).
    pub fn advance(
        &mut self,
        t: f64,
        detections: impl IntoIterator<Item = (String, D)>,
    ) -> Vec<(i64, CellDetections<D>)> {
        let grid = *self.grid.get_or_insert(Grid { origin: t, step: self.step });
        self.last_time = Some(t);
        let place = grid.place(t);
        let mut closed = Vec::new();
        if let Some((cell, _)) = &self.open
            && *cell < place.cell
            && let Some(open) = self.open.take()
        {
            self.last_closed = Some(open.0);
            closed.push(open);
        }
        let next = self.last_closed.map_or(place.cell, |c| c + 1);
        for cell in next..place.cell {
            closed.push((cell, BTreeMap::new()));
            self.last_closed = Some(cell);
        }
        let open = self.open.get_or_insert_with(|| (place.cell, BTreeMap::new()));
        for (id, det) in detections {
            open.1.insert(id, (t, det));
        }
        if place.on_grid
            && let Some(open) = self.open.take()
        {
            self.last_closed = Some(open.0);
            closed.push(open);
        }
        closed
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
