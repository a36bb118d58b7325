//! Reader and writer for the original NGSIM trajectory format (the
//! `trajectories-*.txt` files of US-101 and I-80).
//!
//! One line per vehicle and frame, 18 whitespace-separated columns:
//! `Vehicle_ID Frame_ID Total_Frames Global_Time Local_X Local_Y Global_X
//! Global_Y v_Length v_Width v_Class v_Vel v_Acc Lane_ID Preceding Following
//! Space_Headway Time_Headway`, in feet, ft/s, ft/s², `Global_Time` in ms since
//! the Unix epoch, 10 Hz. `Local_Y` is the **front** centre of the vehicle; the
//! reader converts to the centre (`s = Local_Y − length/2`, metres) and the
//! writer converts back. `Lane_ID = 0` maps to `None` and back.
//!
//! Reader errors carry the 1-based line number. With
//! [`ReadOptions::skip_bad_lines`] the reader skips bad lines and returns them
//! as [`Warning`]s instead of stopping at the first.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::io::{BufRead, BufWriter, Write};
use std::path::{Path, PathBuf};

use super::track::{Recording, TrackError, TrackPoint, VehicleTrack};

/// Feet to metres.
pub const FT_TO_M: f64 = 0.3048;

/// NGSIM sample period, seconds.
pub const NGSIM_SAMPLE_PERIOD_S: f64 = 0.1;

/// Number of columns in the original format.
pub const NGSIM_COLUMNS: usize = 18;

/// NGSIM's `Time_Headway` when there is no leader (or the follower stands still).
pub const NO_TIME_HEADWAY: f64 = 9999.99;

/// 2005-06-15 07:50:00 PDT (start of the first US-101 period), ms since the epoch.
pub const US101_START_GLOBAL_TIME_MS: i64 = 1_118_847_000_000;

const COLUMN_NAMES: [&str; NGSIM_COLUMNS] = [
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_Length",
    "v_Width",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "Preceding",
    "Following",
    "Space_Headway",
    "Time_Headway",
];

/// What is wrong with one input line.
#[derive(Debug, Clone, PartialEq)]
pub enum LineProblem {
    /// Not 18 columns.
    ColumnCount {
        /// Number of columns found.
        found: usize,
    },
    /// A field is not a (finite) number, or not an integer where one is needed.
    NotNumeric {
        /// Column name.
        column: &'static str,
        /// Field text.
        value: String,
    },
    /// Length or width is not positive.
    BadDimension {
        /// Column name.
        column: &'static str,
        /// Value in feet.
        value: f64,
    },
    /// A vehicle's frame is not greater than its previous frame.
    FrameNotIncreasing {
        /// Vehicle concerned.
        vehicle_id: u64,
        /// Its previous frame.
        previous: i64,
        /// The frame on this line.
        frame: i64,
    },
}

impl fmt::Display for LineProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ColumnCount { found } => {
                write!(f, "expected {NGSIM_COLUMNS} columns, found {found}")
            }
            Self::NotNumeric { column, value } => {
                write!(f, "column {column}: not a valid number: {value:?}")
            }
            Self::BadDimension { column, value } => {
                write!(f, "column {column}: must be positive, got {value}")
            }
            Self::FrameNotIncreasing { vehicle_id, previous, frame } => {
                if frame == previous {
                    write!(f, "vehicle {vehicle_id}: frame {frame} duplicated")
                } else {
                    write!(f, "vehicle {vehicle_id}: frame {frame} goes back from {previous}")
                }
            }
        }
    }
}

/// A skipped line (only with [`ReadOptions::skip_bad_lines`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Warning {
    /// 1-based line number.
    pub line: u64,
    /// Why it was skipped.
    pub problem: LineProblem,
}

impl fmt::Display for Warning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "line {}: {}", self.line, self.problem)
    }
}

/// Errors of the NGSIM reader and writer.
#[derive(Debug, thiserror::Error)]
pub enum NgsimError {
    /// File could not be opened, read or written.
    #[error("{path}: {source}")]
    Io {
        /// File concerned (empty for in-memory readers/writers).
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A bad line, when not skipping.
    #[error("line {line}: {problem}")]
    Line {
        /// 1-based line number.
        line: u64,
        /// What is wrong.
        problem: LineProblem,
    },
    /// The recording handed to the writer breaks a track invariant.
    #[error("invalid recording: {0}")]
    InvalidRecording(#[from] TrackError),
}

/// Reader options.
#[derive(Debug, Clone, PartialEq)]
pub struct ReadOptions {
    /// Skip bad lines and report them as warnings instead of failing.
    pub skip_bad_lines: bool,
    /// Sample period stored in the recording (NGSIM: 0.1 s).
    pub sample_period_s: f64,
}

impl Default for ReadOptions {
    fn default() -> Self {
        Self { skip_bad_lines: false, sample_period_s: NGSIM_SAMPLE_PERIOD_S }
    }
}

/// Writer options: how to fill the columns the track representation lacks.
#[derive(Debug, Clone, PartialEq)]
pub struct WriteOptions {
    /// `Global_Time` of frame 0, ms since the epoch.
    pub global_time_of_frame_zero_ms: i64,
    /// `Global_X`/`Global_Y` (feet) of the road origin (`Local_X = Local_Y = 0`).
    /// Default: a point of the magnitude of the US-101 state-plane coordinates.
    pub global_origin_ft: [f64; 2],
    /// Direction of travel in the global frame, radians from +x.
    pub global_heading_rad: f64,
}

impl Default for WriteOptions {
    fn default() -> Self {
        Self {
            global_time_of_frame_zero_ms: US101_START_GLOBAL_TIME_MS,
            global_origin_ft: [6_451_000.0, 1_873_000.0],
            // US-101 in the study area runs roughly north-west.
            global_heading_rad: 2.2,
        }
    }
}

/// Reads an NGSIM trajectory file. The recording is named after the file stem.
pub fn read_ngsim(path: impl AsRef<Path>, options: &ReadOptions) -> Result<(Recording, Vec<Warning>), NgsimError> {
    let path = path.as_ref();
    let file = std::fs::File::open(path).map_err(|source| NgsimError::Io { path: path.to_path_buf(), source })?;
    let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    read_ngsim_from(std::io::BufReader::new(file), &name, options).map_err(|e| match e {
        NgsimError::Io { source, .. } => NgsimError::Io { path: path.to_path_buf(), source },
        other => other,
    })
}

/// One parsed line, in NGSIM units.
struct ParsedLine {
    vehicle_id: u64,
    frame: i64,
    local_x_ft: f64,
    local_y_ft: f64,
    length_ft: f64,
    width_ft: f64,
    speed_ftps: f64,
    accel_ftps2: f64,
    lane: Option<u8>,
}

fn parse_line(text: &str) -> Result<ParsedLine, LineProblem> {
    let fields: Vec<&str> = text.split_whitespace().collect();
    if fields.len() != NGSIM_COLUMNS {
        return Err(LineProblem::ColumnCount { found: fields.len() });
    }
    let number = |k: usize| -> Result<f64, LineProblem> {
        fields[k]
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| LineProblem::NotNumeric { column: COLUMN_NAMES[k], value: fields[k].to_string() })
    };
    // Some exports write integer columns as "12.0": accept integral floats.
    let integer = |k: usize| -> Result<i64, LineProblem> {
        fields[k]
            .parse::<i64>()
            .ok()
            .or_else(|| number(k).ok().filter(|v| v.fract() == 0.0 && v.abs() < 9.0e15).map(|v| v as i64))
            .ok_or_else(|| LineProblem::NotNumeric { column: COLUMN_NAMES[k], value: fields[k].to_string() })
    };
    // Every column must be numeric even if unused, so corrupt lines are caught.
    for k in 0..NGSIM_COLUMNS {
        number(k)?;
    }
    let not_numeric = |k: usize| LineProblem::NotNumeric { column: COLUMN_NAMES[k], value: fields[k].to_string() };
    let vehicle_id = u64::try_from(integer(0)?).map_err(|_| not_numeric(0))?;
    let lane = match integer(13)? {
        0 => None,
        l => Some(u8::try_from(l).map_err(|_| not_numeric(13))?),
    };
    let length_ft = number(8)?;
    let width_ft = number(9)?;
    for (k, v) in [(8, length_ft), (9, width_ft)] {
        if v <= 0.0 {
            return Err(LineProblem::BadDimension { column: COLUMN_NAMES[k], value: v });
        }
    }
    Ok(ParsedLine {
        vehicle_id,
        frame: integer(1)?,
        local_x_ft: number(4)?,
        local_y_ft: number(5)?,
        length_ft,
        width_ft,
        speed_ftps: number(11)?,
        accel_ftps2: number(12)?,
        lane,
    })
}

/// Reads NGSIM lines from any buffered reader. Blank lines and a leading header
/// line (first field `Vehicle_ID`) are ignored.
pub fn read_ngsim_from(
    reader: impl BufRead,
    name: &str,
    options: &ReadOptions,
) -> Result<(Recording, Vec<Warning>), NgsimError> {
    let mut warnings = Vec::new();
    let mut tracks: BTreeMap<u64, VehicleTrack> = BTreeMap::new();
    let mut seen_data = false;
    for (index, line) in reader.lines().enumerate() {
        let line_number = index as u64 + 1;
        let text = line.map_err(|source| NgsimError::Io { path: PathBuf::new(), source })?;
        let trimmed = text.trim();
        if trimmed.is_empty() {
            continue;
        }
        if !seen_data && trimmed.split_whitespace().next().is_some_and(|f| f.eq_ignore_ascii_case("Vehicle_ID")) {
            continue;
        }
        seen_data = true;
        let parsed = parse_line(trimmed).and_then(|p| match tracks.get(&p.vehicle_id).and_then(|t| t.last_frame()) {
            Some(previous) if p.frame <= previous => {
                Err(LineProblem::FrameNotIncreasing { vehicle_id: p.vehicle_id, previous, frame: p.frame })
            }
            _ => Ok(p),
        });
        let p = match parsed {
            Ok(p) => p,
            Err(problem) if options.skip_bad_lines => {
                warnings.push(Warning { line: line_number, problem });
                continue;
            }
            Err(problem) => {
                return Err(NgsimError::Line { line: line_number, problem });
            }
        };
        let length_m = p.length_ft * FT_TO_M;
        let track = tracks.entry(p.vehicle_id).or_insert_with(|| VehicleTrack {
            vehicle_id: p.vehicle_id,
            length_m,
            width_m: p.width_ft * FT_TO_M,
            points: Vec::new(),
        });
        // The centre is half the (track's) length behind the reported front.
        let half_length = 0.5 * track.length_m;
        track.points.push(TrackPoint {
            frame: p.frame,
            s_m: p.local_y_ft * FT_TO_M - half_length,
            d_m: p.local_x_ft * FT_TO_M,
            lane: p.lane,
            speed_mps: p.speed_ftps * FT_TO_M,
            accel_mps2: p.accel_ftps2 * FT_TO_M,
        });
    }
    let recording = Recording {
        name: name.to_string(),
        sample_period_s: options.sample_period_s,
        tracks: tracks.into_values().collect(),
    };
    recording.validate()?;
    Ok((recording, warnings))
}

/// Leader/follower relations of one sample, as NGSIM reports them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbours {
    /// Same-lane vehicle directly ahead (0 = none).
    pub preceding: u64,
    /// Same-lane vehicle directly behind (0 = none).
    pub following: u64,
    /// Front-to-front distance to the preceding vehicle, metres (0 = none).
    pub space_headway_m: f64,
    /// Space headway / own speed, seconds ([`NO_TIME_HEADWAY`] = none).
    pub time_headway_s: f64,
}

const NO_NEIGHBOURS: Neighbours =
    Neighbours { preceding: 0, following: 0, space_headway_m: 0.0, time_headway_s: NO_TIME_HEADWAY };

/// Computes NGSIM's Preceding/Following/Space_Headway/Time_Headway for every
/// sample: neighbours are the nearest vehicles ahead/behind (by front position)
/// in the same lane at the same frame. Result is indexed `[track][point]`.
pub fn compute_neighbours(recording: &Recording) -> Vec<Vec<Neighbours>> {
    let mut result: Vec<Vec<Neighbours>> =
        recording.tracks.iter().map(|t| vec![NO_NEIGHBOURS; t.points.len()]).collect();
    let front = |ti: usize, pi: usize| {
        let t = &recording.tracks[ti];
        t.points[pi].front_s_m(t.length_m)
    };
    let mut by_lane: HashMap<u8, Vec<(usize, usize)>> = HashMap::new();
    for members in recording.frame_index().into_values() {
        by_lane.clear();
        for (ti, pi) in members {
            if let Some(lane) = recording.tracks[ti].points[pi].lane {
                by_lane.entry(lane).or_default().push((ti, pi));
            }
        }
        for lane_members in by_lane.values_mut() {
            lane_members.sort_by(|a, b| front(a.0, a.1).total_cmp(&front(b.0, b.1)));
            for k in 0..lane_members.len() {
                let (ti, pi) = lane_members[k];
                let entry = &mut result[ti][pi];
                if let Some(&(lt, lp)) = lane_members.get(k + 1) {
                    let gap = front(lt, lp) - front(ti, pi);
                    let speed = recording.tracks[ti].points[pi].speed_mps;
                    entry.preceding = recording.tracks[lt].vehicle_id;
                    entry.space_headway_m = gap;
                    entry.time_headway_s =
                        if speed > 1e-6 { (gap / speed).min(NO_TIME_HEADWAY) } else { NO_TIME_HEADWAY };
                }
                if k > 0 {
                    let (ft, _) = lane_members[k - 1];
                    entry.following = recording.tracks[ft].vehicle_id;
                }
            }
        }
    }
    result
}

fn vehicle_class(length_m: f64) -> u8 {
    // NGSIM v_Class: 1 motorcycle, 2 auto, 3 truck.
    if length_m < 2.8 {
        1
    } else if length_m < 9.0 {
        2
    } else {
        3
    }
}

/// Writes a recording in the 18-column NGSIM format (vehicles by id, frames in
/// order; positions in feet with 3 decimals).
pub fn write_ngsim_to(recording: &Recording, writer: impl Write, options: &WriteOptions) -> Result<(), NgsimError> {
    recording.validate()?;
    let io = |source| NgsimError::Io { path: PathBuf::new(), source };
    let neighbours = compute_neighbours(recording);
    let mut order: Vec<usize> = (0..recording.tracks.len()).collect();
    order.sort_by_key(|&i| recording.tracks[i].vehicle_id);
    let (sin_h, cos_h) = options.global_heading_rad.sin_cos();
    let period_ms = recording.sample_period_s * 1000.0;
    let mut out = BufWriter::new(writer);
    for ti in order {
        let track = &recording.tracks[ti];
        let length_ft = track.length_m / FT_TO_M;
        let width_ft = track.width_m / FT_TO_M;
        let class = vehicle_class(track.length_m);
        for (pi, p) in track.points.iter().enumerate() {
            let local_x = p.d_m / FT_TO_M;
            let local_y = p.front_s_m(track.length_m) / FT_TO_M;
            // Local_X grows to the right of travel: right normal is (sin h, -cos h).
            let global_x = options.global_origin_ft[0] + local_y * cos_h + local_x * sin_h;
            let global_y = options.global_origin_ft[1] + local_y * sin_h - local_x * cos_h;
            let global_time = options.global_time_of_frame_zero_ms + (p.frame as f64 * period_ms).round() as i64;
            let n = neighbours[ti][pi];
            writeln!(
                out,
                "{} {} {} {} {:.3} {:.3} {:.3} {:.3} {:.3} {:.3} {} {:.3} {:.3} {} {} {} {:.2} {:.2}",
                track.vehicle_id,
                p.frame,
                track.points.len(),
                global_time,
                local_x,
                local_y,
                global_x,
                global_y,
                length_ft,
                width_ft,
                class,
                p.speed_mps / FT_TO_M,
                p.accel_mps2 / FT_TO_M,
                p.lane.unwrap_or(0),
                n.preceding,
                n.following,
                n.space_headway_m / FT_TO_M,
                n.time_headway_s,
            )
            .map_err(io)?;
        }
    }
    out.flush().map_err(io)?;
    Ok(())
}

/// Writes a recording to an NGSIM-format file.
pub fn write_ngsim(recording: &Recording, path: impl AsRef<Path>, options: &WriteOptions) -> Result<(), NgsimError> {
    let path = path.as_ref();
    let with_path = |source| NgsimError::Io { path: path.to_path_buf(), source };
    let file = std::fs::File::create(path).map_err(with_path)?;
    write_ngsim_to(recording, file, options).map_err(|e| match e {
        NgsimError::Io { source, .. } => with_path(source),
        other => other,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A well-formed NGSIM line (feet).
    fn line(vehicle: u64, frame: i64, local_x: f64, local_y: f64, lane: u8) -> String {
        format!(
            "{vehicle} {frame} 100 {} {local_x} {local_y} 6451000.0 1873000.0 15.0 6.0 2 30.0 1.5 {lane} 0 0 0.00 9999.99",
            US101_START_GLOBAL_TIME_MS + frame * 100
        )
    }

    fn read(text: &str, skip: bool) -> Result<(Recording, Vec<Warning>), NgsimError> {
        let options = ReadOptions { skip_bad_lines: skip, ..ReadOptions::default() };
        read_ngsim_from(text.as_bytes(), "t", &options)
    }

    #[test]
    fn reads_and_converts_units() {
        let text = [line(7, 10, 6.0, 100.0, 1), line(7, 11, 6.5, 103.0, 2), line(3, 10, 18.0, 80.0, 0)].join("\n");
        let (rec, warnings) = read(&text, false).expect("valid file");
        assert!(warnings.is_empty());
        assert_eq!(rec.tracks.len(), 2);
        let v7 = rec.track(7).expect("vehicle 7");
        assert!((v7.length_m - 15.0 * 0.3048).abs() < 1e-12);
        let p = v7.points[1];
        assert_eq!(p.frame, 11);
        // Centre = front - length/2 = (103 - 7.5) ft.
        assert!((p.s_m - 95.5 * 0.3048).abs() < 1e-12);
        assert!((p.d_m - 6.5 * 0.3048).abs() < 1e-12);
        assert!((p.speed_mps - 9.144).abs() < 1e-12);
        assert!((p.accel_mps2 - 0.4572).abs() < 1e-12);
        assert_eq!(p.lane, Some(2));
        assert_eq!(rec.track(3).map(|t| t.points[0].lane), Some(None));
    }

    #[test]
    fn errors_carry_line_numbers() {
        let good = line(1, 1, 6.0, 10.0, 1);
        type Check = fn(&LineProblem) -> bool;
        let cases: Vec<(String, u64, Check)> = vec![
            (format!("{good}\n1 2 3"), 2, |p| matches!(p, LineProblem::ColumnCount { found: 3 })),
            (format!("{good}\n\n{}", line(1, 2, 6.0, 10.0, 1).replace(" 30.0 ", " fast ")), 3, |p| {
                matches!(p, LineProblem::NotNumeric { column: "v_Vel", .. })
            }),
            (format!("{good}\n{}", line(1, 0, 6.0, 10.0, 1)), 2, |p| {
                matches!(p, LineProblem::FrameNotIncreasing { previous: 1, frame: 0, .. })
            }),
            (format!("{good}\n{good}"), 2, |p| {
                matches!(p, LineProblem::FrameNotIncreasing { previous: 1, frame: 1, .. })
            }),
            (format!("{good}\n{}", line(2, 1, 6.0, 10.0, 1).replace(" 15.0 ", " -1 ")), 2, |p| {
                matches!(p, LineProblem::BadDimension { column: "v_Length", .. })
            }),
        ];
        for (text, expected_line, check) in cases {
            match read(&text, false) {
                Err(NgsimError::Line { line, problem }) => {
                    assert_eq!(line, expected_line, "{problem}");
                    assert!(check(&problem), "unexpected problem {problem:?}");
                }
                other => panic!("expected a line error, got {other:?}"),
            }
        }
    }

    #[test]
    fn skip_bad_lines_collects_warnings() {
        let text = [
            "Vehicle_ID Frame_ID Total_Frames Global_Time Local_X Local_Y Global_X Global_Y v_Length v_Width v_Class v_Vel v_Acc Lane_ID Preceding Following Space_Headway Time_Headway".to_string(),
            line(1, 1, 6.0, 10.0, 1),
            "garbage".to_string(),
            line(1, 2, 6.0, 13.0, 1),
            line(1, 2, 6.0, 13.0, 1),
            line(1, 3, 6.0, 16.0, 1).replace("6451000.0", "NaN"),
            line(1, 4, 6.0, 19.0, 1),
        ]
        .join("\n");
        let (rec, warnings) = read(&text, true).expect("skipping never fails on bad lines");
        let lines: Vec<u64> = warnings.iter().map(|w| w.line).collect();
        assert_eq!(lines, vec![3, 5, 6]);
        let frames: Vec<i64> = rec.tracks[0].points.iter().map(|p| p.frame).collect();
        assert_eq!(frames, vec![1, 2, 4]);
        assert!(warnings[1].to_string().contains("duplicated"));
        // Without skipping, the first bad line stops the reader.
        assert!(matches!(read(&text, false), Err(NgsimError::Line { line: 3, .. })));
    }

    fn three_car_recording() -> Recording {
        let mk = |id: u64, s0: f64, lane: u8, speed: f64| VehicleTrack {
            vehicle_id: id,
            length_m: 4.5,
            width_m: 1.9,
            points: (0..20)
                .map(|k| TrackPoint {
                    frame: 100 + k,
                    s_m: s0 + speed * 0.1 * k as f64,
                    d_m: (f64::from(lane) - 0.5) * 3.7,
                    lane: Some(lane),
                    speed_mps: speed,
                    accel_mps2: 0.0,
                })
                .collect(),
        };
        Recording {
            name: "three".into(),
            sample_period_s: 0.1,
            tracks: vec![mk(1, 50.0, 2, 10.0), mk(2, 20.0, 2, 10.0), mk(3, 35.0, 3, 12.0)],
        }
    }

    #[test]
    fn neighbours_match_the_geometry() {
        let rec = three_car_recording();
        let n = compute_neighbours(&rec);
        // Vehicle 2 (index 1) follows vehicle 1 at 30 m front-to-front.
        assert_eq!(n[1][0].preceding, 1);
        assert!((n[1][0].space_headway_m - 30.0).abs() < 1e-9);
        assert!((n[1][0].time_headway_s - 3.0).abs() < 1e-9);
        assert_eq!(n[0][0].following, 2);
        assert_eq!(n[0][0].preceding, 0);
        assert_eq!(n[0][0].time_headway_s, NO_TIME_HEADWAY);
        // Vehicle 3 is alone in lane 3.
        assert_eq!(n[2][5], NO_NEIGHBOURS);
    }

    #[test]
    fn write_then_read_round_trips() {
        let rec = three_car_recording();
        let mut bytes = Vec::new();
        write_ngsim_to(&rec, &mut bytes, &WriteOptions::default()).expect("writes");
        let text = String::from_utf8(bytes).expect("utf-8");
        let first = text.lines().next().expect("a line");
        assert_eq!(first.split_whitespace().count(), NGSIM_COLUMNS);
        // Vehicle 2's first line: preceding 1, following 0, headway 30 m in feet.
        let v2 = text.lines().find(|l| l.starts_with("2 100 ")).expect("vehicle 2 line");
        let fields: Vec<&str> = v2.split_whitespace().collect();
        assert_eq!(fields[14], "1");
        assert_eq!(fields[15], "0");
        assert!((fields[16].parse::<f64>().unwrap_or(0.0) - 30.0 / FT_TO_M).abs() < 0.01);
        assert_eq!(fields[3], (US101_START_GLOBAL_TIME_MS + 10_000).to_string());
        let (back, warnings) = read(&text, false).expect("reads back");
        assert!(warnings.is_empty());
        assert_eq!(back.tracks.len(), rec.tracks.len());
        for (a, b) in rec.tracks.iter().zip(&back.tracks) {
            assert_eq!(a.vehicle_id, b.vehicle_id);
            assert!((a.length_m - b.length_m).abs() < 1e-3);
            assert_eq!(a.points.len(), b.points.len());
            for (p, q) in a.points.iter().zip(&b.points) {
                assert_eq!(p.frame, q.frame);
                assert_eq!(p.lane, q.lane);
                assert!((p.s_m - q.s_m).abs() < 1e-3);
                assert!((p.d_m - q.d_m).abs() < 1e-3);
                assert!((p.speed_mps - q.speed_mps).abs() < 1e-3);
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        /// Any valid recording survives write -> read within the format's
        /// precision (3 decimals in feet), whatever the ids, frames and lanes.
        #[test]
        fn round_trip_property(
            tracks in proptest::collection::vec(
                (
                    1u64..100_000,
                    3.0f64..20.0,
                    1.5f64..2.6,
                    -1000i64..100_000,
                    proptest::collection::vec(
                        (1i64..4, -50.0f64..800.0, 0.0f64..25.0, proptest::option::of(1u8..9), 0.0f64..40.0, -8.0f64..3.0),
                        1..20,
                    ),
                ),
                1..6,
            )
        ) {
            let mut seen = std::collections::BTreeSet::new();
            let mut rec = Recording::new("prop", 0.1);
            for (id, length_m, width_m, first_frame, samples) in tracks {
                if !seen.insert(id) {
                    continue;
                }
                let mut frame = first_frame;
                let points = samples
                    .into_iter()
                    .map(|(step, s_m, d_m, lane, speed_mps, accel_mps2)| {
                        frame += step;
                        TrackPoint { frame, s_m, d_m, lane, speed_mps, accel_mps2 }
                    })
                    .collect();
                rec.tracks.push(VehicleTrack { vehicle_id: id, length_m, width_m, points });
            }
            let mut bytes = Vec::new();
            write_ngsim_to(&rec, &mut bytes, &WriteOptions::default()).map_err(|e| proptest::test_runner::TestCaseError::fail(e.to_string()))?;
            let (back, warnings) = read(std::str::from_utf8(&bytes).unwrap_or(""), false)
                .map_err(|e| proptest::test_runner::TestCaseError::fail(e.to_string()))?;
            proptest::prop_assert!(warnings.is_empty());
            rec.sort();
            proptest::prop_assert_eq!(back.tracks.len(), rec.tracks.len());
            for (a, b) in rec.tracks.iter().zip(&back.tracks) {
                proptest::prop_assert_eq!(a.vehicle_id, b.vehicle_id);
                proptest::prop_assert!((a.length_m - b.length_m).abs() < 2e-4);
                proptest::prop_assert_eq!(a.points.len(), b.points.len());
                for (p, q) in a.points.iter().zip(&b.points) {
                    proptest::prop_assert_eq!((p.frame, p.lane), (q.frame, q.lane));
                    proptest::prop_assert!((p.s_m - q.s_m).abs() < 4e-4);
                    proptest::prop_assert!((p.d_m - q.d_m).abs() < 2e-4);
                    proptest::prop_assert!((p.speed_mps - q.speed_mps).abs() < 2e-4);
                    proptest::prop_assert!((p.accel_mps2 - q.accel_mps2).abs() < 2e-4);
                }
            }
        }
    }
}
