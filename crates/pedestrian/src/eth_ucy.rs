//! The ETH/UCY pedestrian benchmark's data: the text format, the five
//! leave-one-out splits and the test windows exactly as Social GAN's loader
//! cuts them (`../shared/data/eth-ucy/README.md` describes files and protocol).
//!
//! A recording is read into frames (the distinct frame numbers of the file,
//! ascending) with the detections of each. Time steps are frame *indices*:
//! Social GAN's loader treats consecutive annotated frames as consecutive
//! 0.4 s steps even where frames nobody was seen in are missing from the file,
//! and the benchmark's window counts depend on that. Training windows
//! ([`super::dataset`]) additionally refuse such gaps (see
//! [`Recording::step_is_regular`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use thiserror::Error;

/// Environment variable that overrides where the data is found.
pub const DATA_DIR_ENV: &str = "GANTRACK_ETH_UCY_DIR";
/// The data's folder relative to the directory that holds the repository.
pub const DATA_SUBDIR: &str = "shared/data/eth-ucy";
/// Frame numbers advance by this much per 0.4 s step.
pub const FRAME_STEP: i64 = 10;
/// Observed steps of a benchmark window (3.2 s).
pub const OBS_STEPS: usize = 8;
/// Predicted steps of a benchmark window (4.8 s).
pub const PRED_STEPS: usize = 12;
/// Steps of a benchmark window.
pub const WINDOW_STEPS: usize = OBS_STEPS + PRED_STEPS;
/// Pedestrians present in all steps a window needs to count.
pub const MIN_PEDS_PER_WINDOW: usize = 2;
/// Samples of the best-of-N metrics.
pub const BEST_OF: usize = 20;

/// Every recording of the benchmark folder, in file-name order.
pub const RECORDINGS: [&str; 8] = [
    "biwi_eth",
    "biwi_hotel",
    "crowds_zara01",
    "crowds_zara02",
    "crowds_zara03",
    "students001",
    "students003",
    "uni_examples",
];

/// Errors of reading the data.
#[derive(Debug, Error)]
pub enum EthUcyError {
    /// A file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// A line does not parse.
    #[error("{path} line {line}: {reason}")]
    Parse {
        /// The file.
        path: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// The data folder was not found.
    #[error(
        "ETH/UCY data not found: set {DATA_DIR_ENV} or place it at ../{DATA_SUBDIR} beside the repository (looked in {0})"
    )]
    NotFound(String),
    /// An unknown split name.
    #[error("unknown split '{0}' (known: eth, hotel, univ, zara1, zara2)")]
    UnknownSplit(String),
}

/// One detection: a pedestrian's position at a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Pedestrian id (unique within its file).
    pub ped: i64,
    /// World position (m).
    pub pos: [f64; 2],
}

/// One file of the benchmark: its distinct frames and the detections of each.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// Recording name (`biwi_eth`, ...), without the train/val suffix.
    pub name: String,
    /// Distinct frame numbers, ascending.
    pub frames: Vec<i64>,
    /// Detections per frame index, ordered by pedestrian id.
    pub detections: Vec<Vec<Detection>>,
}

impl Recording {
    /// Parses the text format: `frame ped_id x y` per line, whitespace
    /// separated; numbers may be written as floats (`780.0`). Frames and ids
    /// must be integral, positions finite, and no pedestrian may appear twice in
    /// one frame.
    pub fn parse(name: &str, text: &str, path_for_errors: &str) -> Result<Self, EthUcyError> {
        let mut by_frame: BTreeMap<i64, Vec<Detection>> = BTreeMap::new();
        for (i, line) in text.lines().enumerate() {
            let bad = |reason: String| EthUcyError::Parse { path: path_for_errors.to_string(), line: i + 1, reason };
            let fields: Vec<&str> = line.split_whitespace().collect();
            if fields.is_empty() {
                continue;
            }
            if fields.len() != 4 {
                return Err(bad(format!("expected 4 fields, found {}", fields.len())));
            }
            let mut values = [0.0f64; 4];
            for (v, f) in values.iter_mut().zip(&fields) {
                *v = f.parse::<f64>().map_err(|e| bad(format!("'{f}': {e}")))?;
                if !v.is_finite() {
                    return Err(bad(format!("'{f}' is not finite")));
                }
            }
            let integral = |v: f64, what: &str| {
                if v.fract() == 0.0 && v.abs() < 1e15 {
                    Ok(v as i64)
                } else {
                    Err(bad(format!("{what} {v} is not an integer")))
                }
            };
            let frame = integral(values[0], "frame")?;
            let ped = integral(values[1], "pedestrian id")?;
            let frame_rows = by_frame.entry(frame).or_default();
            if frame_rows.iter().any(|d| d.ped == ped) {
                return Err(bad(format!("pedestrian {ped} appears twice in frame {frame}")));
            }
            frame_rows.push(Detection { ped, pos: [values[2], values[3]] });
        }
        let mut frames = Vec::with_capacity(by_frame.len());
        let mut detections = Vec::with_capacity(by_frame.len());
        for (frame, mut rows) in by_frame {
            rows.sort_by_key(|d| d.ped);
            frames.push(frame);
            detections.push(rows);
        }
        Ok(Self { name: name.to_string(), frames, detections })
    }

    /// Reads one file.
    pub fn read(name: &str, path: &Path) -> Result<Self, EthUcyError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| EthUcyError::Io { path: path.display().to_string(), source })?;
        Self::parse(name, &text, &path.display().to_string())
    }

    /// Number of lines (detections).
    pub fn detection_count(&self) -> usize {
        self.detections.iter().map(Vec::len).sum()
    }

    /// Distinct pedestrian ids.
    pub fn pedestrian_count(&self) -> usize {
        let mut ids: Vec<i64> = self.detections.iter().flatten().map(|d| d.ped).collect();
        ids.sort_unstable();
        ids.dedup();
        ids.len()
    }

    /// Whether frame index `i` follows index `i - 1` by exactly one 0.4 s step.
    pub fn step_is_regular(&self, i: usize) -> bool {
        i > 0 && i < self.frames.len() && self.frames[i] - self.frames[i - 1] == FRAME_STEP
    }

    /// The position of `ped` at frame index `i`, if detected there.
    pub fn position(&self, i: usize, ped: i64) -> Option<[f64; 2]> {
        let rows = self.detections.get(i)?;
        rows.binary_search_by_key(&ped, |d| d.ped).ok().map(|k| rows[k].pos)
    }
}

/// Where the benchmark data is: `$GANTRACK_ETH_UCY_DIR`, else the first
/// `shared/data/eth-ucy` found beside the current directory or one of its
/// ancestors (the repository root's `../shared/data/eth-ucy`, also from a
/// worktree or a crate directory below it).
pub fn find_data_dir() -> Result<PathBuf, EthUcyError> {
    if let Some(dir) = std::env::var_os(DATA_DIR_ENV) {
        let dir = PathBuf::from(dir);
        return if dir.join("README.md").is_file() {
            Ok(dir)
        } else {
            Err(EthUcyError::NotFound(format!("{} (from {DATA_DIR_ENV})", dir.display())))
        };
    }
    let cwd = std::env::current_dir().map_err(|e| EthUcyError::NotFound(format!("the current directory ({e})")))?;
    for ancestor in cwd.ancestors() {
        let candidate = ancestor.join(DATA_SUBDIR);
        if candidate.join("all_data").is_dir() {
            return Ok(candidate);
        }
    }
    Err(EthUcyError::NotFound(format!("the ancestors of {}", cwd.display())))
}

/// The five leave-one-out splits, named after their test scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Test on `biwi_eth`.
    Eth,
    /// Test on `biwi_hotel`.
    Hotel,
    /// Test on `students001` and `students003`.
    Univ,
    /// Test on `crowds_zara01`.
    Zara1,
    /// Test on `crowds_zara02`.
    Zara2,
}

impl Split {
    /// The five splits in the benchmark's table order.
    pub const ALL: [Split; 5] = [Split::Eth, Split::Hotel, Split::Univ, Split::Zara1, Split::Zara2];

    /// Machine name: `eth`, `hotel`, `univ`, `zara1`, `zara2`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Eth => "eth",
            Split::Hotel => "hotel",
            Split::Univ => "univ",
            Split::Zara1 => "zara1",
            Split::Zara2 => "zara2",
        }
    }

    /// Name as tables print it (`ETH`, `HOTEL`, ...).
    pub fn display_name(self) -> &'static str {
        match self {
            Split::Eth => "ETH",
            Split::Hotel => "HOTEL",
            Split::Univ => "UNIV",
            Split::Zara1 => "ZARA1",
            Split::Zara2 => "ZARA2",
        }
    }

    /// The recordings of the test scene.
    pub fn test_recordings(self) -> &'static [&'static str] {
        match self {
            Split::Eth => &["biwi_eth"],
            Split::Hotel => &["biwi_hotel"],
            Split::Univ => &["students001", "students003"],
            Split::Zara1 => &["crowds_zara01"],
            Split::Zara2 => &["crowds_zara02"],
        }
    }

    /// Test windows and pedestrian-windows the README counts for this split.
    pub fn expected_counts(self) -> (usize, usize) {
        match self {
            Split::Eth => (70, 181),
            Split::Hotel => (301, 1_053),
            Split::Univ => (947, 24_334),
            Split::Zara1 => (602, 2_253),
            Split::Zara2 => (921, 5_833),
        }
    }
}

impl std::str::FromStr for Split {
    type Err = EthUcyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Split::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| EthUcyError::UnknownSplit(s.to_string()))
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What a training run learns from: one split's training scenes, or the
/// training files of every recording (the served model).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainingScenes {
    /// Every recording except the split's test scene.
    Split(Split),
    /// Every recording (the training and validation parts of all five scenes
    /// and of the two training-only recordings).
    All,
}

impl TrainingScenes {
    /// Machine name: the split's, or `all`.
    pub fn name(self) -> &'static str {
        match self {
            TrainingScenes::Split(s) => s.name(),
            TrainingScenes::All => "all",
        }
    }

    /// The recordings whose `train/` and `val/` files are used.
    pub fn recordings(self) -> Vec<&'static str> {
        let test: &[&str] = match self {
            TrainingScenes::Split(s) => s.test_recordings(),
            TrainingScenes::All => &[],
        };
        RECORDINGS.into_iter().filter(|r| !test.contains(r)).collect()
    }
}

impl std::str::FromStr for TrainingScenes {
    type Err = EthUcyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "all" { Ok(TrainingScenes::All) } else { s.parse().map(TrainingScenes::Split) }
    }
}

/// The recordings of one split's part, read from the data folder.
#[derive(Debug, Clone)]
pub struct SplitData {
    /// Which scenes.
    pub scenes: TrainingScenes,
    /// `train/<rec>_train.txt` of every training recording.
    pub train: Vec<Recording>,
    /// `val/<rec>_val.txt` of every training recording.
    pub validation: Vec<Recording>,
    /// `all_data/<rec>.txt` of the test scene (empty for [`TrainingScenes::All`]).
    pub test: Vec<Recording>,
}

impl SplitData {
    /// Reads every file of the split from `dir` (the benchmark folder).
    pub fn read(dir: &Path, scenes: TrainingScenes) -> Result<Self, EthUcyError> {
        let read_all = |names: &[&str], folder: &str, suffix: &str| -> Result<Vec<Recording>, EthUcyError> {
            names.iter().map(|r| Recording::read(r, &dir.join(folder).join(format!("{r}{suffix}.txt")))).collect()
        };
        let training = scenes.recordings();
        let test: &[&str] = match scenes {
            TrainingScenes::Split(s) => s.test_recordings(),
            TrainingScenes::All => &[],
        };
        Ok(Self {
            scenes,
            train: read_all(&training, "train", "_train")?,
            validation: read_all(&training, "val", "_val")?,
            test: read_all(test, "all_data", "")?,
        })
    }
}

/// A pedestrian of a window seen at every one of its [`WINDOW_STEPS`] steps:
/// one pedestrian-window of the benchmark.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoredPedestrian {
    /// Pedestrian id in the recording.
    pub ped: i64,
    /// World positions at the window's steps (observed first, then the future).
    pub positions: [[f64; 2]; WINDOW_STEPS],
}

/// Another pedestrian seen at the last two observed steps of a window but not at
/// all of its steps: not scored, but part of the scene the predictions see.
#[derive(Debug, Clone, PartialEq)]
pub struct ContextPedestrian {
    /// Pedestrian id in the recording.
    pub ped: i64,
    /// World positions at the observed steps, where detected.
    pub observed: [Option<[f64; 2]>; OBS_STEPS],
}

/// A benchmark window: [`WINDOW_STEPS`] consecutive annotated frames of a
/// recording with at least [`MIN_PEDS_PER_WINDOW`] pedestrians seen in all.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// Index of the recording in the list the windows were cut from.
    pub recording: usize,
    /// Frame index of the window's first step in that recording.
    pub first_index: usize,
    /// Frame number of the last observed step.
    pub obs_last_frame: i64,
    /// Pedestrians seen at every step, by id: the scored ones.
    pub scored: Vec<ScoredPedestrian>,
    /// Other pedestrians present at the last two observed steps (context only).
    pub context: Vec<ContextPedestrian>,
}

/// Cuts the benchmark windows of `recordings` as Social GAN's loader does
/// (every start frame index, stride 1; a pedestrian counts if it has a row in
/// each of the 20 frames; a window counts with at least 2 such pedestrians).
pub fn benchmark_windows(recordings: &[Recording]) -> Vec<Window> {
    let mut windows = Vec::new();
    for (r, rec) in recordings.iter().enumerate() {
        if rec.frames.len() < WINDOW_STEPS {
            continue;
        }
        for first in 0..=rec.frames.len() - WINDOW_STEPS {
            let mut ids: Vec<i64> =
                rec.detections[first..first + WINDOW_STEPS].iter().flatten().map(|d| d.ped).collect();
            ids.sort_unstable();
            ids.dedup();
            let mut scored = Vec::new();
            let mut context = Vec::new();
            for ped in ids {
                let at = |k: usize| rec.position(first + k, ped);
                let mut positions = [[0.0; 2]; WINDOW_STEPS];
                let mut everywhere = true;
                for (k, p) in positions.iter_mut().enumerate() {
                    match at(k) {
                        Some(v) => *p = v,
                        None => everywhere = false,
                    }
                }
                if everywhere {
                    scored.push(ScoredPedestrian { ped, positions });
                } else if at(OBS_STEPS - 1).is_some() && at(OBS_STEPS - 2).is_some() {
                    let mut observed = [None; OBS_STEPS];
                    for (k, o) in observed.iter_mut().enumerate() {
                        *o = at(k);
                    }
                    context.push(ContextPedestrian { ped, observed });
                }
            }
            if scored.len() >= MIN_PEDS_PER_WINDOW {
                let obs_last_frame = rec.frames[first + OBS_STEPS - 1];
                windows.push(Window { recording: r, first_index: first, obs_last_frame, scored, context });
            }
        }
    }
    windows
}

impl Window {
    /// Number of scored pedestrians.
    pub fn scored_count(&self) -> usize {
        self.scored.len()
    }

    /// What a prediction may see: the observed steps of every pedestrian of
    /// the window, scored ones first (in [`Self::scored`] order), then the
    /// context. Nothing after the last observed step is copied.
    pub fn observation(&self) -> Vec<[Option<[f64; 2]>; OBS_STEPS]> {
        let mut agents = Vec::with_capacity(self.scored.len() + self.context.len());
        for p in &self.scored {
            let mut o = [None; OBS_STEPS];
            for (k, v) in o.iter_mut().enumerate() {
                *v = Some(p.positions[k]);
            }
            agents.push(o);
        }
        agents.extend(self.context.iter().map(|c| c.observed));
        agents
    }

    /// The scored pedestrians' true future positions `[ped][PRED_STEPS]`.
    pub fn futures(&self) -> Vec<[[f64; 2]; PRED_STEPS]> {
        self.scored
            .iter()
            .map(|p| {
                let mut f = [[0.0; 2]; PRED_STEPS];
                f.copy_from_slice(&p.positions[OBS_STEPS..]);
                f
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_integral_floats_and_sorts_frames() {
        let text = "790.0\t2.0\t1.5\t2.5\n780\t1\t0.25\t-1\n790\t1\t0.5\t-1\n\n";
        let rec = Recording::parse("x", text, "x").unwrap();
        assert_eq!(rec.frames, vec![780, 790]);
        assert_eq!(rec.detections[1].iter().map(|d| d.ped).collect::<Vec<_>>(), vec![1, 2]);
        assert_eq!(rec.position(1, 2), Some([1.5, 2.5]));
        assert_eq!(rec.position(0, 2), None);
        assert!(rec.step_is_regular(1));
        assert_eq!((rec.detection_count(), rec.pedestrian_count()), (3, 2));
    }

    #[test]
    fn bad_lines_are_errors_with_their_line_number() {
        for (text, needle) in [
            ("1 2 3\n", "4 fields"),
            ("1 2 3 x\n", "'x'"),
            ("1.5 2 3 4\n", "not an integer"),
            ("1 2 3 inf\n", "not finite"),
            ("1 2 3 4\n1 2 5 6\n", "twice"),
        ] {
            let err = Recording::parse("x", text, "f.txt").unwrap_err().to_string();
            assert!(err.contains(needle) && err.contains("f.txt line"), "{err}");
        }
    }

    #[test]
    fn splits_parse_and_name_their_recordings() {
        assert_eq!("zara1".parse::<Split>().unwrap(), Split::Zara1);
        assert!("zara3".parse::<Split>().is_err());
        assert_eq!("all".parse::<TrainingScenes>().unwrap(), TrainingScenes::All);
        let univ = TrainingScenes::Split(Split::Univ).recordings();
        assert_eq!(univ.len(), 6);
        assert!(!univ.contains(&"students001") && univ.contains(&"uni_examples"));
        assert_eq!(TrainingScenes::All.recordings().len(), 8);
    }

    /// A synthetic recording: two pedestrians through 21 frames, a third
    /// from frame 7 on only, so two windows count and the third pedestrian
    /// is context of the second (present at its last two observed steps).
    #[test]
    fn windows_follow_the_loader_rule() {
        let mut text = String::new();
        for f in 0..21 {
            text.push_str(&format!("{} 1 {} 0\n{} 2 0 {}\n", f * 10, f, f * 10, f));
            if f >= 7 {
                text.push_str(&format!("{} 3 5 5\n", f * 10));
            }
        }
        let rec = Recording::parse("toy", &text, "toy").unwrap();
        let windows = benchmark_windows(std::slice::from_ref(&rec));
        assert_eq!(windows.len(), 2);
        assert_eq!(windows[0].obs_last_frame, 70);
        assert!(windows[0].context.is_empty());
        assert_eq!(windows[1].context.len(), 1);
        assert_eq!(windows[1].context[0].observed[OBS_STEPS - 1], Some([5.0, 5.0]));
        assert_eq!(windows[1].context[0].observed[0], None);
        let obs = windows[1].observation();
        assert_eq!(obs.len(), 3);
        assert_eq!(obs[0][7], Some([8.0, 0.0]));
        assert_eq!(windows[1].futures()[1][11], [0.0, 20.0]);
    }
}
