//! Reader for the CommonRoad-derived US-101 CSV in `shared/data/ngsim/`
//! (`us101_commonroad_tracks.csv`, one row per trajectory state, columns in the
//! data README), producing one [`Recording`] per CommonRoad scenario window.
//!
//! Every window has its own local x/y frame, so positions are converted to
//! road coordinates per window:
//! - **Lanelet reference (preferred).** When the window's source XML
//!   (`<scenario_id>.xml.gz` or `.xml`) is found, the left bound of the leftmost
//!   mainline lane (the lanelets of lane 1, chained through `successor` links) is
//!   the reference polyline. `s_m` is the arc length of the projection on it and
//!   `d_m` the signed distance to its right, i.e. the distance from the left road
//!   edge, so lane k's centre lies near `(k - 0.5) × lane width`.
//! - **Mean-heading fallback.** Without XML, `s = x cos θ + y sin θ` with θ the
//!   circular mean heading of the window, and the lateral offset is shifted so
//!   that lane k's samples sit around `(k - 0.5) ×` [`FALLBACK_LANE_WIDTH_M`].
//!
//! Rows are rectangle centres already (no front/centre conversion). The speed
//! is projected on the road tangent (longitudinal speed); acceleration is kept.
//!
//! The CSV labels rows on an isolated on-ramp lanelet (no lateral neighbours)
//! as lane 1, because its lane index counted `adjacentLeft` hops only. With the
//! XML available and [`LoadOptions::correct_ramp_lanes`] set (default), such
//! rows get the lane of the lanelet the ramp leads into (6, the auxiliary
//! lane), which is where their `d_m` puts them. Blank lane indices stay `None`.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::io::Read;
use std::path::{Path, PathBuf};

use super::track::{Recording, TrackError, TrackPoint, VehicleTrack};

/// CommonRoad NGSIM scenarios are sampled at 10 Hz.
pub const COMMONROAD_SAMPLE_PERIOD_S: f64 = 0.1;

/// Lane width assumed by the mean-heading fallback (US-101 lanes measure
/// 3.2-3.7 m in the lanelet data).
pub const FALLBACK_LANE_WIDTH_M: f64 = 3.5;

/// Name of the XML directory next to the CSV in `shared/data/ngsim/`.
pub const DEFAULT_XML_DIR_NAME: &str = "us101_commonroad_xml";

/// Errors of the CommonRoad reader.
#[derive(Debug, thiserror::Error)]
pub enum CommonRoadError {
    /// The file could not be opened or read.
    #[error("{path}: {source}")]
    Io {
        /// File concerned.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The CSV is malformed (wrong field count, bad quoting ...).
    #[error("{path}: {source}")]
    Csv {
        /// File concerned.
        path: PathBuf,
        /// Underlying error (carries the line).
        #[source]
        source: csv::Error,
    },
    /// A required column is absent from the header.
    #[error("{path}: missing column `{column}`")]
    MissingColumn {
        /// File concerned.
        path: PathBuf,
        /// The column name.
        column: &'static str,
    },
    /// A field does not parse.
    #[error("{path}:{line}: column `{column}`: cannot parse {value:?}")]
    Field {
        /// File concerned.
        path: PathBuf,
        /// 1-based line number.
        line: u64,
        /// Column name.
        column: &'static str,
        /// Field text.
        value: String,
    },
    /// The same (scenario, vehicle, time step) appears twice.
    #[error("{path}:{line}: scenario {scenario}, vehicle {vehicle_id}: time step {time_step} repeated")]
    DuplicateStep {
        /// File concerned.
        path: PathBuf,
        /// 1-based line number of the repeat.
        line: u64,
        /// Scenario id.
        scenario: String,
        /// Obstacle id.
        vehicle_id: u64,
        /// Repeated step.
        time_step: i64,
    },
    /// The scenario XML exists but can not be used.
    #[error("{path}: {message}")]
    Xml {
        /// File concerned.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The converted recording breaks a track invariant (e.g. non-finite values).
    #[error("scenario {scenario}: {source}")]
    Track {
        /// Scenario id.
        scenario: String,
        /// Underlying error.
        #[source]
        source: TrackError,
    },
}

/// Where to look for the scenario XML files.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum XmlSource {
    /// `us101_commonroad_xml/` next to the CSV, if it exists.
    #[default]
    BesideCsv,
    /// This directory.
    Dir(PathBuf),
    /// Do not use XML: mean-heading fallback for every window.
    Disabled,
}

/// Options of [`load_commonroad_windows`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadOptions {
    /// Where the lanelet geometry comes from.
    pub xml: XmlSource,
    /// Relabel rows on isolated ramp lanelets with the lane they lead into
    /// (needs the XML). Default `true`.
    pub correct_ramp_lanes: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self { xml: XmlSource::BesideCsv, correct_ramp_lanes: true }
    }
}

/// How a window's road coordinates were obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum RoadFrameMethod {
    /// Projection on the left bound of lane 1 from the scenario XML.
    LaneletLeftBound,
    /// Projection on the mean heading (no XML found).
    MeanHeading,
}

/// One CommonRoad window converted to road coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct CommonRoadWindow {
    /// The tracks; `name` is the scenario id.
    pub recording: Recording,
    /// How `s_m`/`d_m` were computed.
    pub method: RoadFrameMethod,
    /// Rows whose lane was relabelled from an isolated ramp lanelet.
    pub ramp_lane_corrections: usize,
    /// Largest distance between the lane-1 left bound and its fitted curve, m
    /// (`None` for the mean-heading fallback).
    pub reference_fit_residual_m: Option<f64>,
}

/// A smooth road reference line in a window's local frame: a cubic
/// `w = f(u)` fitted by least squares to a polyline, in the frame of the
/// polyline's chord (`u` along the chord, `w` to its right).
///
/// Why not the raw polyline: the lanelet bounds carry sub-metre kinks (points
/// 0.3 m apart with different directions), and projecting vehicles 15 m away
/// on a kinked line turns each kink into a jump of up to a metre in `s`.
#[derive(Debug, Clone, PartialEq)]
pub struct RoadReference {
    origin: [f64; 2],
    chord_heading_rad: f64,
    /// Scale of `u` used for conditioning the fit.
    u_scale_m: f64,
    /// Coefficients of `f` in the scaled variable `u / u_scale_m`.
    coefficients: [f64; 4],
    /// `u` of the last polyline point.
    u_end_m: f64,
    max_residual_m: f64,
}

/// A point expressed relative to a [`RoadReference`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Arc length from the first polyline point (extrapolated beyond the ends).
    pub s_m: f64,
    /// Signed distance, positive to the right of the travel direction.
    pub d_m: f64,
    /// Heading of the reference at the projection, radians.
    pub heading_rad: f64,
}

/// Nodes and weights of 8-point Gauss-Legendre quadrature on [-1, 1].
const GAUSS_LEGENDRE_8: [(f64, f64); 8] = [
    (-0.960_289_856_497_536_2, 0.101_228_536_290_376_26),
    (-0.796_666_477_413_626_7, 0.222_381_034_453_374_48),
    (-0.525_532_409_916_329, 0.313_706_645_877_887_3),
    (-0.183_434_642_495_649_8, 0.362_683_783_378_362),
    (0.183_434_642_495_649_8, 0.362_683_783_378_362),
    (0.525_532_409_916_329, 0.313_706_645_877_887_3),
    (0.796_666_477_413_626_7, 0.222_381_034_453_374_48),
    (0.960_289_856_497_536_2, 0.101_228_536_290_376_26),
];

impl RoadReference {
    /// Fits a reference to points in travel order. `None` if the points are
    /// fewer than two, not finite, or span less than 1 m.
    pub fn from_polyline(points: &[[f64; 2]]) -> Option<Self> {
        if points.len() < 2 || points.iter().any(|p| !(p[0].is_finite() && p[1].is_finite())) {
            return None;
        }
        let first = points[0];
        let last = points[points.len() - 1];
        let chord = (last[0] - first[0]).hypot(last[1] - first[1]);
        if chord < 1.0 {
            return None;
        }
        let chord_heading_rad = (last[1] - first[1]).atan2(last[0] - first[0]);
        let mut reference = Self {
            origin: first,
            chord_heading_rad,
            u_scale_m: chord,
            coefficients: [0.0; 4],
            u_end_m: chord,
            max_residual_m: 0.0,
        };
        let local: Vec<(f64, f64)> = points.iter().map(|p| reference.to_chord_frame(p[0], p[1])).collect();
        // Fewer distinct points than coefficients: lower the degree.
        let degree = (points.len() - 1).min(3);
        let rows = local.len();
        let design = nalgebra::DMatrix::from_fn(rows, degree + 1, |r, c| (local[r].0 / chord).powi(c as i32));
        let target = nalgebra::DVector::from_iterator(rows, local.iter().map(|p| p.1));
        let solution = design.svd(true, true).solve(&target, 1e-12).ok()?;
        for (k, c) in solution.iter().enumerate() {
            reference.coefficients[k] = *c;
        }
        if reference.coefficients.iter().any(|c| !c.is_finite()) {
            return None;
        }
        reference.max_residual_m = local.iter().map(|(u, w)| (w - reference.f(*u)).abs()).fold(0.0, f64::max);
        Some(reference)
    }

    fn to_chord_frame(&self, x: f64, y: f64) -> (f64, f64) {
        let (sin_h, cos_h) = self.chord_heading_rad.sin_cos();
        let (dx, dy) = (x - self.origin[0], y - self.origin[1]);
        (dx * cos_h + dy * sin_h, dx * sin_h - dy * cos_h)
    }

    fn f(&self, u: f64) -> f64 {
        let x = u / self.u_scale_m;
        let c = &self.coefficients;
        c[0] + x * (c[1] + x * (c[2] + x * c[3]))
    }

    fn df(&self, u: f64) -> f64 {
        let x = u / self.u_scale_m;
        let c = &self.coefficients;
        (c[1] + x * (2.0 * c[2] + x * 3.0 * c[3])) / self.u_scale_m
    }

    fn d2f(&self, u: f64) -> f64 {
        let x = u / self.u_scale_m;
        let c = &self.coefficients;
        (2.0 * c[2] + 6.0 * c[3] * x) / (self.u_scale_m * self.u_scale_m)
    }

    /// Arc length of the fitted curve from `u = 0` to `u`.
    fn arc_length(&self, u: f64) -> f64 {
        let half = 0.5 * u;
        GAUSS_LEGENDRE_8
            .iter()
            .map(|(node, weight)| {
                let slope = self.df(half * (1.0 + node));
                weight * (1.0 + slope * slope).sqrt()
            })
            .sum::<f64>()
            * half
    }

    /// Arc length of the reference between its first and last polyline points.
    pub fn length_m(&self) -> f64 {
        self.arc_length(self.u_end_m)
    }

    /// Largest distance between a polyline point and the fitted curve, m.
    pub fn max_fit_residual_m(&self) -> f64 {
        self.max_residual_m
    }

    /// Projects (x, y) orthogonally on the fitted curve (Newton on the
    /// distance; the road is nearly straight so it converges in a few steps).
    pub fn project(&self, x: f64, y: f64) -> Projection {
        let (up, wp) = self.to_chord_frame(x, y);
        let mut u = up;
        for _ in 0..8 {
            let (f, df, d2f) = (self.f(u), self.df(u), self.d2f(u));
            let gradient = (u - up) + (f - wp) * df;
            let curvature = 1.0 + df * df + (f - wp) * d2f;
            if curvature.abs() < 1e-9 {
                break;
            }
            let step = gradient / curvature;
            u -= step;
            if step.abs() < 1e-9 {
                break;
            }
        }
        let slope = self.df(u);
        let norm = (1.0 + slope * slope).sqrt();
        // Right normal of the tangent (1, f') in a frame whose second axis already points right.
        let d_m = ((up - u) * -slope + (wp - self.f(u))) / norm;
        Projection { s_m: self.arc_length(u), d_m, heading_rad: self.chord_heading_rad - slope.atan() }
    }
}

/// The parts of a CommonRoad lanelet network this reader needs.
#[derive(Debug, Clone, PartialEq)]
pub struct LaneletNetwork {
    lanelets: BTreeMap<u64, Lanelet>,
}

#[derive(Debug, Clone, PartialEq)]
struct Lanelet {
    left_bound: Vec<[f64; 2]>,
    adjacent_left: Option<u64>,
    adjacent_right: Option<u64>,
    successors: Vec<u64>,
    predecessors: Vec<u64>,
}

impl LaneletNetwork {
    /// Parses the `<lanelet>` elements of a CommonRoad XML document. Only
    /// same-direction adjacencies are kept.
    pub fn from_xml_str(xml: &str) -> Result<Self, String> {
        let doc = roxmltree::Document::parse(xml).map_err(|e| e.to_string())?;
        let mut lanelets = BTreeMap::new();
        for node in doc.root_element().children().filter(|n| n.has_tag_name("lanelet")) {
            let id = parse_id(node.attribute("id"))
                .ok_or_else(|| format!("lanelet without a numeric id at byte {}", node.range().start))?;
            let left = node
                .children()
                .find(|n| n.has_tag_name("leftBound"))
                .ok_or_else(|| format!("lanelet {id}: no leftBound"))?;
            let left_bound = parse_points(left).map_err(|e| format!("lanelet {id}: {e}"))?;
            let adjacent = |tag: &str| {
                node.children()
                    .find(|n| n.has_tag_name(tag))
                    .filter(|n| n.attribute("drivingDir") == Some("same"))
                    .and_then(|n| parse_id(n.attribute("ref")))
            };
            let links = |tag: &str| -> Vec<u64> {
                node.children().filter(|n| n.has_tag_name(tag)).filter_map(|n| parse_id(n.attribute("ref"))).collect()
            };
            lanelets.insert(
                id,
                Lanelet {
                    left_bound,
                    adjacent_left: adjacent("adjacentLeft"),
                    adjacent_right: adjacent("adjacentRight"),
                    successors: links("successor"),
                    predecessors: links("predecessor"),
                },
            );
        }
        if lanelets.is_empty() {
            return Err("no lanelet elements".into());
        }
        Ok(Self { lanelets })
    }

    /// Lane number of every lanelet: 1 + the count of same-direction
    /// `adjacentLeft` hops; an isolated lanelet (no lateral neighbour, e.g. an
    /// on-ramp) takes the lane of a successor or predecessor that has one.
    pub fn lane_numbers(&self) -> BTreeMap<u64, u8> {
        let mut lanes = BTreeMap::new();
        for &id in self.lanelets.keys() {
            let mut hops = 0u8;
            let mut current = id;
            // Bounded walk: a malformed file with an adjacency cycle stops here.
            while let Some(left) = self.lanelets.get(&current).and_then(|l| l.adjacent_left) {
                hops = hops.saturating_add(1);
                current = left;
                if hops as usize > self.lanelets.len() {
                    break;
                }
            }
            lanes.insert(id, hops.saturating_add(1));
        }
        for (&id, l) in &self.lanelets {
            if self.is_isolated(id) {
                let inherited = l
                    .successors
                    .iter()
                    .chain(&l.predecessors)
                    .filter(|n| !self.is_isolated(**n))
                    .find_map(|n| lanes.get(n).copied());
                if let Some(lane) = inherited {
                    lanes.insert(id, lane);
                }
            }
        }
        lanes
    }

    /// Whether a lanelet has no same-direction lateral neighbour.
    pub fn is_isolated(&self, id: u64) -> bool {
        self.lanelets.get(&id).is_some_and(|l| l.adjacent_left.is_none() && l.adjacent_right.is_none())
    }

    /// The left road edge: the left bounds of the longest successor chain of
    /// non-isolated lane-1 lanelets, concatenated.
    pub fn left_edge(&self) -> Option<RoadReference> {
        let lanes = self.lane_numbers();
        let is_lane1 = |id: &u64| lanes.get(id) == Some(&1) && !self.is_isolated(*id);
        let mut best: Option<RoadReference> = None;
        for (id, l) in &self.lanelets {
            if !is_lane1(id) || l.predecessors.iter().any(is_lane1) {
                continue;
            }
            let mut points = Vec::new();
            let mut current = Some(*id);
            let mut steps = 0;
            while let Some(cid) = current {
                let Some(lanelet) = self.lanelets.get(&cid) else {
                    break;
                };
                points.extend_from_slice(&lanelet.left_bound);
                current = lanelet.successors.iter().copied().find(is_lane1);
                steps += 1;
                if steps > self.lanelets.len() {
                    break;
                }
            }
            if let Some(reference) = RoadReference::from_polyline(&points)
                && best.as_ref().is_none_or(|b| reference.length_m() > b.length_m())
            {
                best = Some(reference);
            }
        }
        best
    }
}

fn parse_id(text: Option<&str>) -> Option<u64> {
    text.and_then(|t| t.trim().parse().ok())
}

fn parse_points(bound: roxmltree::Node<'_, '_>) -> Result<Vec<[f64; 2]>, String> {
    let mut points = Vec::new();
    for p in bound.children().filter(|n| n.has_tag_name("point")) {
        let coord = |tag: &str| -> Result<f64, String> {
            p.children()
                .find(|n| n.has_tag_name(tag))
                .and_then(|n| n.text())
                .and_then(|t| t.trim().parse::<f64>().ok())
                .filter(|v| v.is_finite())
                .ok_or_else(|| format!("point without a numeric <{tag}>"))
        };
        points.push([coord("x")?, coord("y")?]);
    }
    Ok(points)
}

/// Reads a scenario XML (gzip if the name ends in `.gz`).
fn read_lanelet_network(path: &Path) -> Result<LaneletNetwork, CommonRoadError> {
    let io = |source| CommonRoadError::Io { path: path.to_path_buf(), source };
    let file = std::fs::File::open(path).map_err(io)?;
    let mut text = String::new();
    if path.extension().is_some_and(|e| e == "gz") {
        flate2::read::GzDecoder::new(file).read_to_string(&mut text).map_err(io)?;
    } else {
        std::io::BufReader::new(file).read_to_string(&mut text).map_err(io)?;
    }
    LaneletNetwork::from_xml_str(&text).map_err(|message| CommonRoadError::Xml { path: path.to_path_buf(), message })
}

fn find_xml(dir: &Path, scenario: &str) -> Option<PathBuf> {
    [format!("{scenario}.xml.gz"), format!("{scenario}.xml")]
        .into_iter()
        .map(|name| dir.join(name))
        .find(|p| p.is_file())
}

/// One parsed CSV row, still in the window's local frame.
#[derive(Debug, Clone)]
struct Row {
    vehicle_id: u64,
    time_step: i64,
    x: f64,
    y: f64,
    heading: f64,
    speed: f64,
    accel: f64,
    length: f64,
    width: f64,
    lanelet: Option<u64>,
    lane: Option<u8>,
}

const COLUMNS: [&str; 12] = [
    "scenario_id",
    "vehicle_id",
    "time_step",
    "x_m",
    "y_m",
    "heading_rad",
    "speed_mps",
    "accel_mps2",
    "length_m",
    "width_m",
    "lanelet_ids",
    "lane_index",
];

/// Loads the CSV with default options (XML beside the CSV when present, ramp
/// lanes corrected) and returns one recording per scenario, in order of first
/// appearance.
pub fn load_commonroad_csv(path: impl AsRef<Path>) -> Result<Vec<Recording>, CommonRoadError> {
    Ok(load_commonroad_windows(path, &LoadOptions::default())?.into_iter().map(|w| w.recording).collect())
}

/// Loads the CSV and reports, per window, how its road frame was obtained.
pub fn load_commonroad_windows(
    path: impl AsRef<Path>,
    options: &LoadOptions,
) -> Result<Vec<CommonRoadWindow>, CommonRoadError> {
    let path = path.as_ref();
    let scenarios = read_rows(path)?;
    let xml_dir = match &options.xml {
        XmlSource::BesideCsv => path.parent().map(|p| p.join(DEFAULT_XML_DIR_NAME)).filter(|p| p.is_dir()),
        XmlSource::Dir(dir) => Some(dir.clone()),
        XmlSource::Disabled => None,
    };
    let mut windows = Vec::with_capacity(scenarios.len());
    for (scenario, rows) in scenarios {
        let network = match xml_dir.as_deref().and_then(|d| find_xml(d, &scenario)) {
            Some(xml_path) => Some((read_lanelet_network(&xml_path)?, xml_path)),
            None => None,
        };
        let window = match network {
            Some((network, xml_path)) => {
                let reference = network.left_edge().ok_or_else(|| CommonRoadError::Xml {
                    path: xml_path.clone(),
                    message: "no usable lane-1 left bound".into(),
                })?;
                let ramp_lanes: HashMap<u64, u8> = if options.correct_ramp_lanes {
                    let lanes = network.lane_numbers();
                    lanes.into_iter().filter(|(id, _)| network.is_isolated(*id)).collect()
                } else {
                    HashMap::new()
                };
                convert_with_reference(&scenario, rows, &reference, &ramp_lanes)
            }
            None => convert_with_mean_heading(&scenario, rows),
        };
        window.recording.validate().map_err(|source| CommonRoadError::Track { scenario: scenario.clone(), source })?;
        windows.push(window);
    }
    Ok(windows)
}

/// Parses all rows, grouped by scenario in order of first appearance.
fn read_rows(path: &Path) -> Result<Vec<(String, Vec<Row>)>, CommonRoadError> {
    let file = std::fs::File::open(path).map_err(|source| CommonRoadError::Io { path: path.to_path_buf(), source })?;
    let csv_error = |source| CommonRoadError::Csv { path: path.to_path_buf(), source };
    let mut reader = csv::ReaderBuilder::new().has_headers(true).from_reader(std::io::BufReader::new(file));
    let headers = reader.headers().map_err(csv_error)?.clone();
    let mut index = [0usize; COLUMNS.len()];
    for (slot, column) in index.iter_mut().zip(COLUMNS) {
        *slot = headers
            .iter()
            .position(|h| h.trim() == column)
            .ok_or_else(|| CommonRoadError::MissingColumn { path: path.to_path_buf(), column })?;
    }
    let mut order: Vec<String> = Vec::new();
    // Per scenario: its rows and the (vehicle, step) pairs seen, to catch repeats.
    type Group = (Vec<Row>, HashSet<(u64, i64)>);
    let mut groups: HashMap<String, Group> = HashMap::new();
    let mut record = csv::StringRecord::new();
    while reader.read_record(&mut record).map_err(csv_error)? {
        let line = record.position().map_or(0, |p| p.line());
        let field = |k: usize| record.get(index[k]).unwrap_or("").trim();
        let bad = |k: usize| CommonRoadError::Field {
            path: path.to_path_buf(),
            line,
            column: COLUMNS[k],
            value: field(k).to_string(),
        };
        let number = |k: usize| -> Result<f64, CommonRoadError> {
            field(k).parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| bad(k))
        };
        let integer = |k: usize| -> Result<i64, CommonRoadError> { field(k).parse::<i64>().map_err(|_| bad(k)) };
        let optional = |k: usize| -> Result<Option<u64>, CommonRoadError> {
            // `lanelet_ids` may list several ids separated by ';' or spaces: keep the first.
            match field(k).split([';', ' ', '|']).find(|t| !t.is_empty()) {
                None => Ok(None),
                Some(t) => t.parse::<u64>().map(Some).map_err(|_| bad(k)),
            }
        };
        let scenario = field(0).to_string();
        if scenario.is_empty() {
            return Err(bad(0));
        }
        let lane = match optional(11)? {
            None => None,
            Some(l) => Some(u8::try_from(l).map_err(|_| bad(11))?),
        };
        let length = number(8)?;
        let width = number(9)?;
        if length <= 0.0 {
            return Err(bad(8));
        }
        if width <= 0.0 {
            return Err(bad(9));
        }
        let vehicle_id = u64::try_from(integer(1)?).map_err(|_| bad(1))?;
        let row = Row {
            vehicle_id,
            time_step: integer(2)?,
            x: number(3)?,
            y: number(4)?,
            heading: number(5)?,
            speed: number(6)?,
            accel: number(7)?,
            length,
            width,
            lanelet: optional(10)?,
            lane,
        };
        if !groups.contains_key(&scenario) {
            order.push(scenario.clone());
        }
        let (rows, seen) = groups.entry(scenario.clone()).or_default();
        if !seen.insert((row.vehicle_id, row.time_step)) {
            return Err(CommonRoadError::DuplicateStep {
                path: path.to_path_buf(),
                line,
                scenario,
                vehicle_id: row.vehicle_id,
                time_step: row.time_step,
            });
        }
        rows.push(row);
    }
    let mut result = Vec::with_capacity(order.len());
    for scenario in order {
        let rows = groups.remove(&scenario).map(|(rows, _)| rows).unwrap_or_default();
        result.push((scenario, rows));
    }
    Ok(result)
}

/// Groups rows into tracks given a function mapping a row to a point.
fn build_recording(scenario: &str, rows: &[Row], mut to_point: impl FnMut(&Row) -> TrackPoint) -> Recording {
    let mut by_vehicle: BTreeMap<u64, VehicleTrack> = BTreeMap::new();
    for row in rows {
        let track = by_vehicle.entry(row.vehicle_id).or_insert_with(|| VehicleTrack {
            vehicle_id: row.vehicle_id,
            length_m: row.length,
            width_m: row.width,
            points: Vec::new(),
        });
        track.points.push(to_point(row));
    }
    let mut recording = Recording {
        name: scenario.to_string(),
        sample_period_s: COMMONROAD_SAMPLE_PERIOD_S,
        tracks: by_vehicle.into_values().collect(),
    };
    recording.sort();
    recording
}

fn convert_with_reference(
    scenario: &str,
    rows: Vec<Row>,
    reference: &RoadReference,
    ramp_lanes: &HashMap<u64, u8>,
) -> CommonRoadWindow {
    let mut corrections = 0;
    let recording = build_recording(scenario, &rows, |row| {
        let projection = reference.project(row.x, row.y);
        let lane = match row.lanelet.and_then(|id| ramp_lanes.get(&id)) {
            Some(&ramp_lane) if row.lane != Some(ramp_lane) => {
                corrections += 1;
                Some(ramp_lane)
            }
            _ => row.lane,
        };
        TrackPoint {
            frame: row.time_step,
            s_m: projection.s_m,
            d_m: projection.d_m,
            lane,
            speed_mps: row.speed * (row.heading - projection.heading_rad).cos(),
            accel_mps2: row.accel,
        }
    });
    CommonRoadWindow {
        recording,
        method: RoadFrameMethod::LaneletLeftBound,
        ramp_lane_corrections: corrections,
        reference_fit_residual_m: Some(reference.max_fit_residual_m()),
    }
}

fn convert_with_mean_heading(scenario: &str, rows: Vec<Row>) -> CommonRoadWindow {
    let (sin_sum, cos_sum) = rows.iter().fold((0.0, 0.0), |(s, c), r| (s + r.heading.sin(), c + r.heading.cos()));
    let theta = sin_sum.atan2(cos_sum);
    let (sin_t, cos_t) = theta.sin_cos();
    // Lateral offset to the right of the travel direction, before shifting.
    let right = |r: &Row| r.x * sin_t - r.y * cos_t;
    let mut offsets: Vec<f64> = rows
        .iter()
        .filter_map(|r| r.lane.map(|lane| right(r) - (f64::from(lane) - 0.5) * FALLBACK_LANE_WIDTH_M))
        .collect();
    let shift = median(&mut offsets).unwrap_or(0.0);
    let recording = build_recording(scenario, &rows, |row| TrackPoint {
        frame: row.time_step,
        s_m: row.x * cos_t + row.y * sin_t,
        d_m: right(row) - shift,
        lane: row.lane,
        speed_mps: row.speed * (row.heading - theta).cos(),
        accel_mps2: row.accel,
    });
    CommonRoadWindow {
        recording,
        method: RoadFrameMethod::MeanHeading,
        ramp_lane_corrections: 0,
        reference_fit_residual_m: None,
    }
}

fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    Some(values[values.len() / 2])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::{DEFAULT_MIN_LANE_RUN_FRAMES, MAINLINE_LANES};
    use std::io::Write;

    const REAL_CSV: &str = "/work/shared/data/ngsim/us101_commonroad_tracks.csv";

    /// Rotation used by the synthetic window (US-101 runs at about -0.7 rad).
    const THETA: f64 = -0.7;

    fn to_local(s: f64, d: f64) -> (f64, f64) {
        // Inverse of s = x cos + y sin, d = x sin - y cos, with the road's left edge
        // through the origin.
        let (st, ct) = THETA.sin_cos();
        (s * ct + d * st, s * st - d * ct)
    }

    fn lanelet_xml(id: u64, left_d: f64, s0: f64, s1: f64, extra: &str) -> String {
        let (x0, y0) = to_local(s0, left_d);
        let (x1, y1) = to_local(s1, left_d);
        let (rx0, ry0) = to_local(s0, left_d + 3.5);
        let (rx1, ry1) = to_local(s1, left_d + 3.5);
        format!(
            "<lanelet id=\"{id}\"><leftBound><point><x>{x0}</x><y>{y0}</y></point>\
             <point><x>{x1}</x><y>{y1}</y></point></leftBound><rightBound>\
             <point><x>{rx0}</x><y>{ry0}</y></point><point><x>{rx1}</x><y>{ry1}</y></point>\
             </rightBound>{extra}</lanelet>"
        )
    }

    /// Two mainline lanes split in two pieces each, plus a ramp (isolated) that
    /// leads into an auxiliary lane 3.
    fn synthetic_xml() -> String {
        let right = |r: u64| format!("<adjacentRight ref=\"{r}\" drivingDir=\"same\"/>");
        let left = |r: u64| format!("<adjacentLeft ref=\"{r}\" drivingDir=\"same\"/>");
        let succ = |r: u64| format!("<successor ref=\"{r}\"/>");
        let pred = |r: u64| format!("<predecessor ref=\"{r}\"/>");
        [
            "<?xml version=\"1.0\" ?><commonRoad benchmarkID=\"SYN-1\">".to_string(),
            lanelet_xml(10, 0.0, -50.0, 50.0, &(right(20) + &succ(11))),
            lanelet_xml(11, 0.0, 50.0, 150.0, &(right(21) + &pred(10))),
            lanelet_xml(20, 3.5, -50.0, 50.0, &(left(10) + &succ(21))),
            lanelet_xml(21, 3.5, 50.0, 150.0, &(left(11) + &right(31) + &pred(20))),
            lanelet_xml(30, 9.0, -50.0, 50.0, &succ(31)),
            lanelet_xml(31, 7.0, 50.0, 150.0, &(left(21) + &pred(30))),
            "</commonRoad>".to_string(),
        ]
        .concat()
    }

    const HEADER: &str = "scenario_id,vehicle_id,time_step,time_s,x_m,y_m,heading_rad,speed_mps,accel_mps2,length_m,width_m,type,lanelet_ids,lane_index\n";

    /// Vehicle 1 in lane 1 at d = 1.75 moving at 10 m/s, vehicle 2 in lane 2,
    /// vehicle 3 on the ramp (labelled lane 1 like the shared CSV does), one
    /// blank-lane row.
    fn synthetic_csv() -> String {
        let mut text = HEADER.to_string();
        for step in 0..5 {
            let t = f64::from(step) * 0.1;
            for (id, d, s0, lanelet, lane) in
                [(1, 1.75, 0.0, "10", "1"), (2, 5.25, 10.0, "20", "2"), (3, 10.0, -20.0, "30", "1")]
            {
                let (x, y) = to_local(s0 + 10.0 * t, d);
                let (lanelet, lane) = if id == 2 && step == 4 { ("", "") } else { (lanelet, lane) };
                text += &format!("SYN-1,{id},{step},{t},{x},{y},{THETA},10.0,0.5,4.5,1.8,car,{lanelet},{lane}\n");
            }
        }
        text
    }

    fn write_fixture(dir: &Path, with_xml: bool) -> PathBuf {
        std::fs::create_dir_all(dir.join(DEFAULT_XML_DIR_NAME)).ok();
        let csv_path = dir.join("tracks.csv");
        std::fs::write(&csv_path, synthetic_csv()).ok();
        let xml_path = dir.join(DEFAULT_XML_DIR_NAME).join("SYN-1.xml.gz");
        if with_xml {
            let file = std::fs::File::create(&xml_path).ok();
            if let Some(file) = file {
                let mut gz = flate2::write::GzEncoder::new(file, flate2::Compression::fast());
                gz.write_all(synthetic_xml().as_bytes()).ok();
                gz.finish().ok();
            }
        } else {
            std::fs::remove_file(&xml_path).ok();
        }
        csv_path
    }

    fn temp_dir(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("gantrack-commonroad-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).ok();
        dir
    }

    #[test]
    fn lane_numbers_count_left_hops_and_ramps_inherit() {
        let network = LaneletNetwork::from_xml_str(&synthetic_xml()).expect("synthetic XML parses");
        let lanes = network.lane_numbers();
        assert_eq!(lanes[&10], 1);
        assert_eq!(lanes[&21], 2);
        assert_eq!(lanes[&31], 3);
        assert_eq!(lanes[&30], 3, "isolated ramp takes its successor's lane");
        let edge = network.left_edge().expect("lane 1 chain");
        assert!((edge.length_m() - 200.0).abs() < 1e-6);
    }

    #[test]
    fn kinks_in_the_bound_do_not_make_s_jump() {
        // A straight bound with 5 cm zigzags every 0.3 m (like the lanelet data),
        // rotated to the US-101 heading.
        let kinked: Vec<[f64; 2]> = (0..700)
            .map(|k| {
                let s = f64::from(k) * 0.3;
                let d = if k % 2 == 0 { 0.05 } else { -0.05 };
                let (x, y) = to_local(s, d);
                [x, y]
            })
            .collect();
        let reference = RoadReference::from_polyline(&kinked).expect("fits");
        assert!(reference.max_fit_residual_m() < 0.06);
        let mut previous: Option<Projection> = None;
        for step in 0..150 {
            let (x, y) = to_local(10.0 + f64::from(step), 12.0);
            let p = reference.project(x, y);
            assert!((p.d_m - 12.0).abs() < 0.02, "d = {}", p.d_m);
            assert!((p.heading_rad - THETA).abs() < 1e-3);
            if let Some(q) = previous {
                assert!((p.s_m - q.s_m - 1.0).abs() < 1e-3, "ds = {}", p.s_m - q.s_m);
            }
            previous = Some(p);
        }
        // A gently curved bound: arc length and offsets stay exact to centimetres.
        let radius = 2000.0;
        let arc: Vec<[f64; 2]> = (0..=60)
            .map(|k| {
                let phi = f64::from(k) * 5.0 / radius;
                [radius * phi.sin(), radius * (1.0 - phi.cos())]
            })
            .collect();
        let curved = RoadReference::from_polyline(&arc).expect("fits");
        assert!((curved.length_m() - 300.0).abs() < 0.05, "{}", curved.length_m());
        // The curve bends left (towards +y); a point 10 m to its right at phi = 0.075.
        let phi: f64 = 0.075;
        let (x, y) = ((radius + 10.0) * phi.sin(), radius - (radius + 10.0) * phi.cos());
        let p = curved.project(x, y);
        assert!((p.d_m - 10.0).abs() < 0.05, "d = {}", p.d_m);
        assert!((p.s_m - radius * phi).abs() < 0.05, "s = {}", p.s_m);
    }

    #[test]
    fn synthetic_window_with_xml_gives_exact_road_coordinates() {
        let dir = temp_dir("xml");
        let csv_path = write_fixture(&dir, true);
        let windows = load_commonroad_windows(&csv_path, &LoadOptions::default()).expect("loads");
        assert_eq!(windows.len(), 1);
        let w = &windows[0];
        assert_eq!(w.method, RoadFrameMethod::LaneletLeftBound);
        assert_eq!(w.recording.name, "SYN-1");
        assert_eq!(w.recording.tracks.len(), 3);
        let v1 = w.recording.track(1).expect("vehicle 1");
        // Reference starts at s = -50 of the synthetic road.
        assert!((v1.points[2].s_m - (50.0 + 2.0)).abs() < 1e-6, "{:?}", v1.points[2]);
        assert!((v1.points[2].d_m - 1.75).abs() < 1e-6);
        assert!((v1.points[2].speed_mps - 10.0).abs() < 1e-9);
        let v2 = w.recording.track(2).expect("vehicle 2");
        assert!((v2.points[0].d_m - 5.25).abs() < 1e-6);
        assert_eq!(v2.points[0].lane, Some(2));
        assert_eq!(v2.points[4].lane, None, "blank lane stays None");
        let v3 = w.recording.track(3).expect("vehicle 3");
        assert!(v3.points.iter().all(|p| p.lane == Some(3)), "ramp rows relabelled");
        assert_eq!(w.ramp_lane_corrections, 5);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn synthetic_window_without_xml_uses_mean_heading() {
        let dir = temp_dir("noxml");
        let csv_path = write_fixture(&dir, false);
        let windows = load_commonroad_windows(&csv_path, &LoadOptions::default()).expect("loads");
        let w = &windows[0];
        assert_eq!(w.method, RoadFrameMethod::MeanHeading);
        let v1 = w.recording.track(1).expect("vehicle 1");
        let v2 = w.recording.track(2).expect("vehicle 2");
        // The lateral gap between vehicles is preserved exactly, and s advances 1 m a step.
        assert!((v2.points[0].d_m - v1.points[0].d_m - 3.5).abs() < 1e-9);
        assert!((v1.points[1].s_m - v1.points[0].s_m - 1.0).abs() < 1e-9);
        assert!(v1.points[0].d_m > 0.0 && v1.points[0].d_m < FALLBACK_LANE_WIDTH_M);
        // Ramp rows are not corrected without XML.
        assert_eq!(w.recording.track(3).map(|t| t.points[0].lane), Some(Some(1)));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn bad_rows_report_the_line() {
        let dir = temp_dir("bad");
        let path = dir.join("bad.csv");
        let text = format!(
            "{HEADER}S,1,0,0.0,1.0,2.0,0.0,10.0,0.0,4.5,1.8,car,5,1\nS,1,1,0.1,abc,2.0,0.0,10.0,0.0,4.5,1.8,car,5,1\n"
        );
        std::fs::write(&path, text).ok();
        let options = LoadOptions { xml: XmlSource::Disabled, ..LoadOptions::default() };
        match load_commonroad_windows(&path, &options) {
            Err(CommonRoadError::Field { line, column, .. }) => {
                assert_eq!(line, 3);
                assert_eq!(column, "x_m");
            }
            other => panic!("expected a field error, got {other:?}"),
        }
        let text = format!(
            "{HEADER}S,1,0,0.0,1.0,2.0,0.0,10.0,0.0,4.5,1.8,car,5,1\nS,1,0,0.0,1.0,2.0,0.0,10.0,0.0,4.5,1.8,car,5,1\n"
        );
        std::fs::write(&path, text).ok();
        assert!(matches!(
            load_commonroad_windows(&path, &options),
            Err(CommonRoadError::DuplicateStep { line: 3, time_step: 0, .. })
        ));
        std::fs::write(&path, "scenario_id,vehicle_id\nS,1\n").ok();
        assert!(matches!(load_commonroad_windows(&path, &options), Err(CommonRoadError::MissingColumn { .. })));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn real_file_is_consistent_with_lane_indices() {
        if !Path::new(REAL_CSV).is_file() {
            println!("note: {REAL_CSV} absent, skipping the real-data test");
            return;
        }
        let windows = load_commonroad_windows(REAL_CSV, &LoadOptions::default()).expect("real CSV loads");
        assert_eq!(windows.len(), 22);
        let tracks: usize = windows.iter().map(|w| w.recording.tracks.len()).sum();
        let rows: usize = windows.iter().map(|w| w.recording.num_points()).sum();
        assert_eq!(tracks, 792);
        assert_eq!(rows, 52_405);
        let blank = windows
            .iter()
            .flat_map(|w| &w.recording.tracks)
            .flat_map(|t| &t.points)
            .filter(|p| p.lane.is_none())
            .count();
        assert_eq!(blank, 2);
        // Lane-change counts of the data README (50 events / 42 vehicles debounced)
        // include two aux-lane merges that the ramp lanelet's "lane 1" label turns
        // into 1 -> 5 changes; with the ramp relabelled they drop out.
        let count = |windows: &[CommonRoadWindow]| {
            let per_track: Vec<usize> = windows
                .iter()
                .flat_map(|w| &w.recording.tracks)
                .map(|t| t.lane_changes(DEFAULT_MIN_LANE_RUN_FRAMES, MAINLINE_LANES).len())
                .collect();
            (per_track.iter().sum::<usize>(), per_track.iter().filter(|&&n| n > 0).count())
        };
        assert_eq!(count(&windows), (48, 40));
        let uncorrected = LoadOptions { correct_ramp_lanes: false, ..LoadOptions::default() };
        let raw_labels = load_commonroad_windows(REAL_CSV, &uncorrected).expect("loads");
        assert_eq!(count(&raw_labels), (50, 42));
        let (mut steps, mut off_by_3, mut off_by_1) = (0usize, 0usize, 0usize);
        for w in &windows {
            assert_eq!(w.method, RoadFrameMethod::LaneletLeftBound, "{}", w.recording.name);
            assert!(w.reference_fit_residual_m.is_some_and(|r| r < 0.5));
            // Every lane's samples lie inside its band [(k-1) w, k w] for a width of 3.2-3.8 m.
            for t in &w.recording.tracks {
                for p in &t.points {
                    if let Some(lane) = p.lane {
                        let k = f64::from(lane);
                        assert!(
                            p.d_m > (k - 1.0) * 3.2 - 0.6 && p.d_m < k * 3.8 + 0.6,
                            "{} vehicle {} frame {}: lane {lane} at d = {:.2}",
                            w.recording.name,
                            t.vehicle_id,
                            p.frame,
                            p.d_m
                        );
                    }
                }
                // s advances at about the reported speed.
                for pair in t.points.windows(2) {
                    let dt = (pair[1].frame - pair[0].frame) as f64 * 0.1;
                    let ds = pair[1].s_m - pair[0].s_m;
                    let v = 0.5 * (pair[0].speed_mps + pair[1].speed_mps);
                    steps += 1;
                    if (ds / dt - v).abs() > 3.0 {
                        off_by_3 += 1;
                    }
                    if (ds / dt - v).abs() > 1.0 {
                        off_by_1 += 1;
                    }
                }
            }
        }
        // The raw x/y themselves have 4 steps whose displacement disagrees with the
        // speed by more than 3 m/s (vehicles 488 of window 2 and 131 of window 11);
        // a kinked reference would add hundreds.
        assert!(off_by_3 <= 4, "{off_by_3} steps with |ds/dt - v| > 3 m/s");
        assert!((off_by_1 as f64) < 0.01 * steps as f64, "{off_by_1} of {steps} steps off by > 1 m/s");
    }
}
