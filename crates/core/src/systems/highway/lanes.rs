//! A road's lanes along its reference line, and which lane a car is in.
//!
//! # Road frame
//! Positions are road coordinates: `s` (m) along a reference line in the travel
//! direction, `d` (m) across it, **increasing to the right** (the NGSIM `Local_X`
//! convention), so lane 1 is the leftmost lane and has the smallest `d`.
//!
//! # Lane geometry
//! [`LaneGeometry`] is a list of stations along `s`; each station gives the lane
//! boundaries `d_0 < d_1 < ... < d_n` across the road there (lane `k` lies
//! between `d_{k-1}` and `d_k`). Between two stations with the same number of
//! lanes the boundaries are interpolated linearly in `s`; where the number
//! changes (a lane begins or ends) the earlier station holds up to the next one.
//! Before the first and after the last station the nearest one holds, so a
//! single station is a road of constant cross-section.
//!
//! # Causal lane debouncing
//! Lane indices jitter when a car drives near a boundary. [`LaneDebouncer`] turns
//! the raw lane of each observation into a **confirmed** lane from past and
//! present observations only: a car keeps its confirmed lane until it has been
//! observed in one other lane (or with an unknown lane) continuously for at least
//! the hold time; the first observation is confirmed at once. At 10 Hz the
//! default hold [`DEFAULT_LANE_HOLD_S`] (0.4 s) means 5 consecutive samples, the
//! data README's debounce; at the 5 Hz model grid it means 3.

use serde::{Deserialize, Serialize};

/// Default hold time of [`LaneDebouncer`], s: 5 consecutive samples at 10 Hz.
pub const DEFAULT_LANE_HOLD_S: f64 = 0.4;
/// Most lanes a geometry may have.
pub const MAX_LANES: usize = 16;
/// Most stations a geometry may have.
pub const MAX_STATIONS: usize = 4096;

/// Why a lane geometry is unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LaneGeometryError {
    /// No station.
    #[error("a lane geometry needs at least one station")]
    Empty,
    /// More stations than [`MAX_STATIONS`].
    #[error("{0} stations exceed the limit of {MAX_STATIONS}")]
    TooManyStations(usize),
    /// A station's `s` is not finite or does not increase.
    #[error("station {station}: s = {s_m} must be finite and greater than the previous station's")]
    BadStation {
        /// Index of the station.
        station: usize,
        /// Its `s`.
        s_m: f64,
    },
    /// A station has fewer than two or more than `MAX_LANES + 1` boundaries.
    #[error("station {station}: {count} lane boundaries (need 2..={}, i.e. 1..={MAX_LANES} lanes)", MAX_LANES + 1)]
    BadLaneCount {
        /// Index of the station.
        station: usize,
        /// Boundaries given.
        count: usize,
    },
    /// A boundary is not finite or the boundaries do not strictly increase.
    #[error("station {station}: boundary {boundary} ({d_m}) must be finite and greater than the one before")]
    BadBoundary {
        /// Index of the station.
        station: usize,
        /// Index of the boundary.
        boundary: usize,
        /// Its value.
        d_m: f64,
    },
}

/// The lane boundaries across the road at one `s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LaneStation {
    /// Position along the reference line, m.
    pub s_m: f64,
    /// Lane boundaries `d_0 < ... < d_n` (m, increasing to the right): lane `k`
    /// (1-based) lies between `d_{k-1}` and `d_k`.
    pub boundaries_d_m: Vec<f64>,
}

/// A road's lanes along its reference line (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "Vec<LaneStation>", into = "Vec<LaneStation>")]
pub struct LaneGeometry {
    stations: Vec<LaneStation>,
}

impl TryFrom<Vec<LaneStation>> for LaneGeometry {
    type Error = LaneGeometryError;

    fn try_from(stations: Vec<LaneStation>) -> Result<Self, Self::Error> {
        Self::new(stations)
    }
}

impl From<LaneGeometry> for Vec<LaneStation> {
    fn from(g: LaneGeometry) -> Self {
        g.stations
    }
}

impl LaneGeometry {
    /// A geometry from stations sorted by `s` (checked: see [`LaneGeometryError`]).
    pub fn new(stations: Vec<LaneStation>) -> Result<Self, LaneGeometryError> {
        if stations.is_empty() {
            return Err(LaneGeometryError::Empty);
        }
        if stations.len() > MAX_STATIONS {
            return Err(LaneGeometryError::TooManyStations(stations.len()));
        }
        for (i, st) in stations.iter().enumerate() {
            if !st.s_m.is_finite() || (i > 0 && st.s_m <= stations[i - 1].s_m) {
                return Err(LaneGeometryError::BadStation { station: i, s_m: st.s_m });
            }
            let count = st.boundaries_d_m.len();
            if !(2..=MAX_LANES + 1).contains(&count) {
                return Err(LaneGeometryError::BadLaneCount { station: i, count });
            }
            for (b, &d) in st.boundaries_d_m.iter().enumerate() {
                if !d.is_finite() || (b > 0 && d <= st.boundaries_d_m[b - 1]) {
                    return Err(LaneGeometryError::BadBoundary { station: i, boundary: b, d_m: d });
                }
            }
        }
        Ok(Self { stations })
    }

    /// A road of constant cross-section: `lanes` lanes of `width_m`, the left
    /// edge of lane 1 at `left_edge_d_m`.
    pub fn uniform(lanes: usize, width_m: f64, left_edge_d_m: f64) -> Result<Self, LaneGeometryError> {
        let boundaries_d_m = (0..=lanes).map(|k| left_edge_d_m + k as f64 * width_m).collect();
        Self::new(vec![LaneStation { s_m: 0.0, boundaries_d_m }])
    }

    /// The stations.
    pub fn stations(&self) -> &[LaneStation] {
        &self.stations
    }

    /// The lane boundaries at `s` (see the module docs for the interpolation).
    pub fn boundaries_at(&self, s_m: f64) -> Vec<f64> {
        let st = &self.stations;
        let next = st.partition_point(|x| x.s_m <= s_m);
        if next == 0 {
            return st[0].boundaries_d_m.clone();
        }
        let (a, rest) = (&st[next - 1], &st[next..]);
        match rest.first() {
            Some(b) if b.boundaries_d_m.len() == a.boundaries_d_m.len() => {
                let f = (s_m - a.s_m) / (b.s_m - a.s_m);
                a.boundaries_d_m.iter().zip(&b.boundaries_d_m).map(|(x, y)| x + f * (y - x)).collect()
            }
            _ => a.boundaries_d_m.clone(),
        }
    }

    /// Number of lanes at `s`.
    pub fn lane_count(&self, s_m: f64) -> usize {
        self.boundaries_at(s_m).len() - 1
    }

    /// The lane (1-based) that contains `(s, d)`, `None` off the road.
    pub fn lane_at(&self, s_m: f64, d_m: f64) -> Option<u8> {
        let b = self.boundaries_at(s_m);
        if !(d_m >= b[0] && d_m < b[b.len() - 1]) {
            return None;
        }
        let k = b.partition_point(|&x| x <= d_m);
        u8::try_from(k).ok()
    }

    /// The centre line `d` of `lane` (1-based) at `s`, `None` if the road has no such lane there.
    pub fn lane_centre(&self, lane: u8, s_m: f64) -> Option<f64> {
        let b = self.boundaries_at(s_m);
        let k = usize::from(lane);
        (k >= 1 && k < b.len()).then(|| 0.5 * (b[k - 1] + b[k]))
    }

    /// How far `d` lies outside the road at `s` (0 on it), m.
    pub fn distance_off_road(&self, s_m: f64, d_m: f64) -> f64 {
        let b = self.boundaries_at(s_m);
        (b[0] - d_m).max(d_m - b[b.len() - 1]).max(0.0)
    }
}

/// Causal lane debouncing (see the module docs): feed observations in time
/// order with [`LaneDebouncer::push`]; it answers the confirmed lane.
#[derive(Debug, Clone, PartialEq)]
pub struct LaneDebouncer {
    hold_s: f64,
    confirmed: Option<Option<u8>>,
    /// A lane other than the confirmed one and the time it was first seen in this run.
    candidate: Option<(Option<u8>, f64)>,
}

impl LaneDebouncer {
    /// A debouncer that confirms a new lane once it has held for `hold_s` seconds
    /// (non-finite or negative values act as 0: raw lanes).
    pub fn new(hold_s: f64) -> Self {
        let hold_s = if hold_s.is_finite() && hold_s > 0.0 { hold_s } else { 0.0 };
        Self { hold_s, confirmed: None, candidate: None }
    }

    /// The hold time equivalent to `samples` consecutive samples `period_s` apart.
    pub fn hold_for_samples(samples: usize, period_s: f64) -> f64 {
        samples.saturating_sub(1) as f64 * period_s
    }

    /// The raw lane `raw` observed at `time_s` (not before the previous
    /// observation); returns the confirmed lane after it.
    pub fn push(&mut self, time_s: f64, raw: Option<u8>) -> Option<u8> {
        let confirmed = match self.confirmed {
            None => raw,
            Some(c) if c == raw => {
                self.candidate = None;
                c
            }
            Some(c) => {
                let since = match self.candidate {
                    Some((lane, since)) if lane == raw => since,
                    _ => time_s,
                };
                // A millisecond of slack absorbs sample times that are not exact multiples.
                if time_s - since + 1e-3 >= self.hold_s {
                    self.candidate = None;
                    raw
                } else {
                    self.candidate = Some((raw, since));
                    c
                }
            }
        };
        self.confirmed = Some(confirmed);
        confirmed
    }

    /// The confirmed lane (`None` before the first observation or while unknown).
    pub fn lane(&self) -> Option<u8> {
        self.confirmed.flatten()
    }
}

/// The confirmed lane of every observation of one track: `(time_s, raw lane)`
/// in time order through one [`LaneDebouncer`].
pub fn causal_lanes(observations: impl IntoIterator<Item = (f64, Option<u8>)>, hold_s: f64) -> Vec<Option<u8>> {
    let mut debouncer = LaneDebouncer::new(hold_s);
    observations.into_iter().map(|(t, lane)| debouncer.push(t, lane)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn at(lanes: &[Option<u8>], period: f64, hold: f64) -> Vec<Option<u8>> {
        causal_lanes(lanes.iter().enumerate().map(|(i, &l)| (i as f64 * period, l)), hold)
    }

    #[test]
    fn debouncing_confirms_a_lane_only_after_it_held() {
        let l = |n: usize, lane: u8| vec![Some(lane); n];
        // 2 (3) -> 1 (10) -> 2 (3, jitter) -> 1 (6) -> unknown (2) -> 2 (5)
        let raw: Vec<Option<u8>> = [l(3, 2), l(10, 1), l(3, 2), l(6, 1), vec![None; 2], l(5, 2)].concat();
        let hold = LaneDebouncer::hold_for_samples(5, 0.1);
        assert!((hold - 0.4).abs() < 1e-12);
        let out = at(&raw, 0.1, hold);
        // The first lane is confirmed at once; lane 1 after its 5th sample (index 7);
        // the 3-sample jitter and the 2 unknowns never; lane 2 at its 5th sample.
        let expected: Vec<Option<u8>> = [l(7, 2), l(21, 1), l(1, 2)].concat();
        assert_eq!(out, expected);
        // A hold of 0 gives the raw lanes.
        assert_eq!(at(&raw, 0.1, 0.0), raw);
        // The same rule on a 5 Hz grid: 3 samples hold 0.4 s.
        assert_eq!(at(&[Some(1), Some(2), Some(2), Some(2)], 0.2, 0.4), vec![Some(1), Some(1), Some(1), Some(2)]);
    }

    #[test]
    fn the_past_alone_decides() {
        // Appending observations never changes an earlier answer.
        let raw: Vec<Option<u8>> = (0..40).map(|i| Some(1 + ((i * 7) % 11 > 6) as u8)).collect();
        let full = at(&raw, 0.1, 0.4);
        for n in 1..raw.len() {
            assert_eq!(at(&raw[..n], 0.1, 0.4), full[..n].to_vec());
        }
    }

    #[test]
    fn geometry_finds_lanes_and_centres() {
        let g = LaneGeometry::new(vec![
            LaneStation { s_m: 0.0, boundaries_d_m: vec![0.0, 3.5, 7.0] },
            LaneStation { s_m: 100.0, boundaries_d_m: vec![0.0, 3.7, 7.4] },
            LaneStation { s_m: 200.0, boundaries_d_m: vec![0.0, 3.7, 7.4, 11.0] },
        ])
        .unwrap();
        assert_eq!(g.lane_at(50.0, 1.0), Some(1));
        assert_eq!(g.lane_at(50.0, 3.55), Some(1));
        assert_eq!(g.lane_at(50.0, 3.65), Some(2));
        assert_eq!(g.lane_at(50.0, -0.1), None);
        assert_eq!(g.lane_at(150.0, 9.0), None);
        assert_eq!(g.lane_at(250.0, 9.0), Some(3));
        assert_eq!(g.lane_count(-10.0), 2);
        assert_eq!(g.lane_count(199.0), 2);
        assert_eq!(g.lane_count(1e6), 3);
        assert!((g.lane_centre(2, 50.0).unwrap() - 0.5 * (3.6 + 7.2)).abs() < 1e-12);
        assert_eq!(g.lane_centre(3, 50.0), None);
        assert_eq!(g.lane_centre(0, 50.0), None);
        assert!((g.distance_off_road(0.0, 8.0) - 1.0).abs() < 1e-12);
        assert_eq!(g.distance_off_road(0.0, 2.0), 0.0);
        let u = LaneGeometry::uniform(3, 3.7, 0.0).unwrap();
        assert_eq!(u.lane_at(1e4, 7.5), Some(3));
        // Serde round trip through the checked constructor.
        let json = serde_json::to_string(&g).unwrap();
        assert_eq!(serde_json::from_str::<LaneGeometry>(&json).unwrap(), g);
        assert!(serde_json::from_str::<LaneGeometry>("[]").is_err());
    }

    #[test]
    fn bad_geometries_are_refused() {
        let st = |s: f64, b: Vec<f64>| LaneStation { s_m: s, boundaries_d_m: b };
        assert_eq!(LaneGeometry::new(vec![]), Err(LaneGeometryError::Empty));
        assert!(matches!(
            LaneGeometry::new(vec![st(0.0, vec![0.0, 1.0]), st(0.0, vec![0.0, 1.0])]),
            Err(LaneGeometryError::BadStation { station: 1, .. })
        ));
        assert!(matches!(LaneGeometry::new(vec![st(0.0, vec![0.0])]), Err(LaneGeometryError::BadLaneCount { .. })));
        assert!(matches!(
            LaneGeometry::new(vec![st(0.0, vec![0.0, 3.0, 3.0])]),
            Err(LaneGeometryError::BadBoundary { boundary: 2, .. })
        ));
        assert!(matches!(
            LaneGeometry::new(vec![st(f64::NAN, vec![0.0, 3.0])]),
            Err(LaneGeometryError::BadStation { .. })
        ));
        assert!(LaneGeometry::new(vec![st(0.0, vec![0.0, f64::INFINITY])]).is_err());
    }

    proptest! {
        /// Every point on the road is in exactly the lane whose boundaries enclose it.
        #[test]
        fn lane_at_agrees_with_the_boundaries(widths in proptest::collection::vec(2.5..4.5f64, 1..7), s in -50.0..50.0f64, u in 0.0..1.0f64) {
            let mut b = vec![-1.0];
            for w in &widths {
                let last = b[b.len() - 1];
                b.push(last + w);
            }
            let g = LaneGeometry::new(vec![LaneStation { s_m: 0.0, boundaries_d_m: b.clone() }]).unwrap();
            let d = b[0] + u * (b[b.len() - 1] - b[0]) * 0.999;
            let lane = g.lane_at(s, d).unwrap() as usize;
            prop_assert!(b[lane - 1] <= d && d < b[lane]);
            let c = g.lane_centre(lane as u8, s).unwrap();
            prop_assert_eq!(g.lane_at(s, c), Some(lane as u8));
        }
    }
}
