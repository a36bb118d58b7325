//! SVG figures for the paper's plots, drawn with plotters' SVG backend.
//!
//! Text is emitted as SVG `<text>` (plotters' "naive" font layout, no system fonts needed), so
//! figures render the same on any machine; the viewer picks the sans-serif font.
//!
//! Every figure function is data in / file out: it takes an output path, a [`Figure`] (title,
//! axis labels, pixel size) and plain data structs, validates the data, renders the SVG into
//! memory and then writes the file (creating parent directories). Each also has a `*_svg`
//! variant returning the SVG text, e.g. for serving figures over HTTP.
//!
//! Invariants:
//! - No panics on user data: invalid or empty data is a [`PlotError`] and nothing is written.
//! - Non-finite values are rejected, except in [`line_plot`], where they (and non-positive
//!   values on a log axis) break the line into gaps, because diverged training curves are
//!   exactly what one wants to look at.
//!
//! Figures: [`violin_plot`] (Fig. 2a/b), [`line_plot`] (Fig. 2c and benchmark curves),
//! [`band_plot`] (Fig. 2d tracking), [`trajectory_fan`] (Fig. 4), [`crowd_futures`] (pedestrian
//! scenes), [`scatter_plot`] and [`histogram_plot`].

mod band;
mod crowd;
mod fan;
mod histogram;
mod line;
mod scatter;
mod violin;

pub use band::{BandOptions, BandPanel, band_plot, band_plot_svg};
pub use crowd::{CrowdAgent, CrowdPanel, crowd_futures, crowd_futures_svg};
pub use fan::{CarMarker, FanOptions, FanPanel, trajectory_fan, trajectory_fan_svg};
pub use histogram::{HistogramOptions, Normalization, Sample, histogram_plot, histogram_plot_svg};
pub use line::{LinePlotOptions, line_plot, line_plot_svg};
pub use scatter::{ScatterOptions, scatter_plot, scatter_plot_svg};
pub use violin::{ViolinLayout, ViolinOptions, ViolinStep, violin_plot, violin_plot_svg};

use std::path::{Path, PathBuf};

use plotters::prelude::*;
use plotters::style::RGBAColor;

/// Errors of the figure functions.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// There is nothing to draw (no series, no points, all-empty distributions).
    #[error("no data to plot: {0}")]
    EmptyData(String),
    /// The data is inconsistent or non-finite (length mismatch, NaN, lower > upper, ...).
    #[error("invalid plot data: {0}")]
    InvalidData(String),
    /// plotters reported an error while drawing (message of the plotters error).
    #[error("drawing failed: {0}")]
    Drawing(String),
    /// Writing the SVG file (or creating its directory) failed.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The path that could not be written.
        path: PathBuf,
        /// The underlying I/O error.
        source: std::io::Error,
    },
}

/// Converts any plotters error into [`PlotError::Drawing`].
fn drawing_error<E: std::fmt::Display>(error: E) -> PlotError {
    PlotError::Drawing(error.to_string())
}

/// Title, axis labels and size of a figure.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Figure {
    /// Figure title, drawn at the top.
    pub title: String,
    /// Label of the horizontal axis.
    pub x_label: String,
    /// Label of the vertical axis.
    pub y_label: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

/// Default figure width in pixels.
pub const DEFAULT_WIDTH: u32 = 900;
/// Default figure height in pixels.
pub const DEFAULT_HEIGHT: u32 = 500;

impl Figure {
    /// A figure of the default size (900 x 500 px).
    pub fn new(title: impl Into<String>, x_label: impl Into<String>, y_label: impl Into<String>) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            width: DEFAULT_WIDTH,
            height: DEFAULT_HEIGHT,
        }
    }

    /// The same figure with another pixel size.
    pub fn with_size(mut self, width: u32, height: u32) -> Self {
        self.width = width;
        self.height = height;
        self
    }

    /// Rejects sizes too small to hold axes and labels.
    fn check_size(&self) -> Result<(), PlotError> {
        if self.width < 200 || self.height < 150 {
            return Err(PlotError::InvalidData(format!(
                "figure size {}x{} is too small (minimum 200x150)",
                self.width, self.height
            )));
        }
        Ok(())
    }
}

/// An 8-bit RGB colour (opacity is chosen by each figure).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Rgb(pub u8, pub u8, pub u8);

impl Rgb {
    fn plotters(self) -> RGBColor {
        RGBColor(self.0, self.1, self.2)
    }

    fn alpha(self, opacity: f64) -> RGBAColor {
        self.plotters().mix(opacity)
    }
}

/// The default series colours (Tableau 10: distinct, colour-blind tolerant, prints in grey).
pub const PALETTE: [Rgb; 10] = [
    Rgb(31, 119, 180),
    Rgb(255, 127, 14),
    Rgb(44, 160, 44),
    Rgb(214, 39, 40),
    Rgb(148, 103, 189),
    Rgb(140, 86, 75),
    Rgb(227, 119, 194),
    Rgb(127, 127, 127),
    Rgb(188, 189, 34),
    Rgb(23, 190, 207),
];

/// Colour of series `index`, cycling through [`PALETTE`].
pub fn palette_color(index: usize) -> Rgb {
    PALETTE[index % PALETTE.len()]
}

/// A named series of `(x, y)` points, used by [`line_plot`] and [`scatter_plot`].
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend entry; an empty name leaves the series out of the legend.
    pub name: String,
    /// The points, in drawing order.
    pub points: Vec<(f64, f64)>,
    /// Colour; `None` takes the next palette colour by series index.
    pub color: Option<Rgb>,
}

impl Series {
    /// A series with the palette colour.
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self { name: name.into(), points, color: None }
    }

    /// The same series with a fixed colour.
    pub fn with_color(mut self, color: Rgb) -> Self {
        self.color = Some(color);
        self
    }
}

const FONT: &str = "sans-serif";
const TITLE_SIZE: u32 = 24;
const PANEL_TITLE_SIZE: u32 = 18;
const AXIS_DESC_SIZE: u32 = 17;
const TICK_LABEL_SIZE: u32 = 15;
const LEGEND_SIZE: u32 = 15;

/// Defines a figure function that writes the SVG text of its `*_svg` twin to a
/// file: `name(path, figure, data, extra)`, with the doc comments given.
macro_rules! svg_file_fn {
    ($(#[$doc:meta])* $name:ident => $svg:ident($data:ty, $extra:ty)) => {
        $(#[$doc])*
        pub fn $name(path: impl AsRef<Path>, figure: &Figure, data: $data, extra: $extra) -> Result<(), PlotError> {
            super::write_svg(path.as_ref(), &$svg(figure, data, extra)?)
        }
    };
}
use svg_file_fn;

/// The drawing area of an SVG figure being rendered.
type Area<'a> = DrawingArea<SVGBackend<'a>, plotters::coord::Shift>;

/// The skeleton every `*_svg` function shares: gives `draw` a white
/// `width x height` SVG area, presents it and returns the SVG text.
fn render_svg(figure: &Figure, draw: impl FnOnce(&Area<'_>) -> Result<(), PlotError>) -> Result<String, PlotError> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (figure.width, figure.height)).into_drawing_area();
        root.fill(&WHITE).map_err(drawing_error)?;
        draw(&root)?;
        root.present().map_err(drawing_error)?;
    }
    Ok(svg)
}

/// The layout of a multi-panel figure: the title on top, a legend strip with
/// `entries` under it, and the rest split into `(rows, columns)` panel areas.
fn titled_panels<'a>(
    root: &Area<'a>,
    figure: &Figure,
    entries: &[(String, Swatch)],
    grid: (usize, usize),
) -> Result<Vec<Area<'a>>, PlotError> {
    let body = root.titled(&figure.title, (FONT, TITLE_SIZE)).map_err(drawing_error)?;
    let (strip, panels) = body.split_vertically(LEGEND_STRIP_HEIGHT);
    draw_legend_strip(&strip, entries)?;
    Ok(panels.split_evenly(grid))
}

/// The chart of a single-chart figure: the figure's title as caption, the
/// same margin and label areas in every such figure, axes `x` and `y`.
#[allow(clippy::type_complexity)]
fn single_chart<'a, 'b, X: plotters::coord::ranged1d::AsRangedCoord, Y: plotters::coord::ranged1d::AsRangedCoord>(
    root: &'a Area<'b>,
    figure: &Figure,
    x: X,
    y: Y,
) -> Result<ChartContext<'a, SVGBackend<'b>, Cartesian2d<X::CoordDescType, Y::CoordDescType>>, PlotError> {
    ChartBuilder::on(root)
        .caption(&figure.title, (FONT, TITLE_SIZE))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(65)
        .build_cartesian_2d(x, y)
        .map_err(drawing_error)
}

/// Writes `svg` to `path`, creating missing parent directories.
fn write_svg(path: &Path, svg: &str) -> Result<(), PlotError> {
    let io_error = |source| PlotError::Io { path: path.to_path_buf(), source };
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io_error)?;
    }
    std::fs::write(path, svg).map_err(io_error)
}

/// `(min, max)` of the values, or `None` for an empty iterator. Callers pass finite values.
fn min_max(values: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    values.into_iter().fold(None, |acc, v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })
}

/// Axis range around `[lo, hi]` with `fraction` of the span as margin on each side; a zero-width
/// range gets a margin relative to its magnitude so that plotters has something to map onto.
///
/// Errors if the padded range is not finite (data near `f64::MAX`): plotters' tick search never
/// terminates on an infinite span.
fn padded_range(lo: f64, hi: f64, fraction: f64) -> Result<(f64, f64), PlotError> {
    let span = hi - lo;
    let (a, b) = if span > 1e-12 * lo.abs().max(hi.abs()).max(1e-300) {
        (lo - fraction * span, hi + fraction * span)
    } else {
        let pad = if lo.abs() > 0.0 { 0.1 * lo.abs() } else { 1.0 };
        (lo - pad, hi + pad)
    };
    if a.is_finite() && b.is_finite() && (b - a).is_finite() && a < b {
        Ok((a, b))
    } else {
        Err(PlotError::InvalidData(format!("data range [{lo}, {hi}] is too large to plot")))
    }
}

/// Rejects non-finite values; `what` names the data in the error.
fn check_finite(values: impl IntoIterator<Item = f64>, what: &str) -> Result<(), PlotError> {
    match values.into_iter().position(|v| !v.is_finite()) {
        Some(i) => Err(PlotError::InvalidData(format!("{what} has a non-finite value at index {i}"))),
        None => Ok(()),
    }
}

/// Checks a user-supplied axis range override (finite span too: see [`padded_range`]).
fn check_range(range: Option<(f64, f64)>, what: &str) -> Result<(), PlotError> {
    match range {
        Some((lo, hi)) if !(lo.is_finite() && hi.is_finite() && lo < hi && (hi - lo).is_finite()) => {
            Err(PlotError::InvalidData(format!("{what} range ({lo}, {hi}) must be finite with lo < hi")))
        }
        _ => Ok(()),
    }
}

/// Compact tick label: trailing zeros trimmed, scientific notation for very large or small
/// magnitudes (plotters' default prints up to five decimals).
fn format_tick(value: f64) -> String {
    if value == 0.0 || !value.is_finite() {
        return if value.is_finite() { "0".into() } else { format!("{value}") };
    }
    let magnitude = value.abs();
    if !(1e-3..1e5).contains(&magnitude) {
        return format!("{value:.1e}");
    }
    let text = format!("{value:.4}");
    let text = text.trim_end_matches('0').trim_end_matches('.');
    if text == "-0" { "0".into() } else { text.into() }
}

/// Font of the axis descriptions.
fn axis_desc_font() -> TextStyle<'static> {
    (FONT, AXIS_DESC_SIZE).into_font().into()
}

/// Font of tick labels.
fn tick_font() -> TextStyle<'static> {
    (FONT, TICK_LABEL_SIZE).into_font().color(&BLACK.mix(0.75))
}

/// Grey grid and axis styling shared by all figures, applied to a mesh builder.
macro_rules! style_mesh {
    ($mesh:expr) => {
        $mesh
            .bold_line_style(BLACK.mix(0.12))
            .light_line_style(BLACK.mix(0.04))
            .axis_style(BLACK.mix(0.6))
            .label_style(crate::plot::tick_font())
            .axis_desc_style(crate::plot::axis_desc_font())
    };
}
pub(crate) use style_mesh;

/// Where the legend of a single-chart figure goes (inside the plotting area).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LegendPosition {
    /// Top right corner.
    #[default]
    UpperRight,
    /// Top left corner.
    UpperLeft,
    /// Bottom right corner.
    LowerRight,
    /// Bottom left corner.
    LowerLeft,
    /// No legend.
    Hidden,
}

impl LegendPosition {
    fn plotters(self) -> Option<SeriesLabelPosition> {
        match self {
            Self::UpperRight => Some(SeriesLabelPosition::UpperRight),
            Self::UpperLeft => Some(SeriesLabelPosition::UpperLeft),
            Self::LowerRight => Some(SeriesLabelPosition::LowerRight),
            Self::LowerLeft => Some(SeriesLabelPosition::LowerLeft),
            Self::Hidden => None,
        }
    }
}

/// The sample drawn next to a legend label in a [`draw_legend_strip`].
#[derive(Debug, Clone, Copy)]
enum Swatch {
    /// A horizontal line, optionally dashed.
    Line { style: ShapeStyle, dashed: bool },
    /// A filled box with an optional outline.
    Fill { fill: ShapeStyle, outline: Option<ShapeStyle> },
    /// A cross marker.
    Cross(ShapeStyle),
}

/// Height in pixels of the legend strip of multi-panel figures.
const LEGEND_STRIP_HEIGHT: u32 = 28;

/// Draws a one-row legend centred in `area` (a strip under the title of multi-panel figures, so
/// the legend never covers data).
fn draw_legend_strip(
    area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    entries: &[(String, Swatch)],
) -> Result<(), PlotError> {
    use plotters::style::text_anchor::{HPos, Pos, VPos};
    const SWATCH: i32 = 24;
    const GAP: i32 = 6;
    const SPACING: i32 = 26;
    let (width, height) = area.dim_in_pixel();
    // SVG text width is unknown here; ~0.6 em per character is close for sans-serif.
    let font_px = f64::from(LEGEND_SIZE) / 1.24;
    let text_width = |label: &str| (label.chars().count() as f64 * font_px * 0.6).ceil() as i32;
    let total: i32 = entries.iter().map(|(label, _)| SWATCH + GAP + text_width(label)).sum::<i32>()
        + SPACING * (entries.len() as i32 - 1).max(0);
    let mut x = ((width as i32 - total) / 2).max(4);
    let y = height as i32 / 2;
    let font = (FONT, LEGEND_SIZE).into_font().color(&BLACK).pos(Pos::new(HPos::Left, VPos::Center));
    for (label, swatch) in entries {
        match *swatch {
            Swatch::Line { style, dashed: false } => {
                area.draw(&PathElement::new(vec![(x, y), (x + SWATCH, y)], style)).map_err(drawing_error)?
            }
            Swatch::Line { style, dashed: true } => area
                .draw(&plotters::element::DashedPathElement::new(vec![(x, y), (x + SWATCH, y)], 7, 4, style))
                .map_err(drawing_error)?,
            Swatch::Fill { fill, outline } => {
                let corners = [(x, y - 6), (x + SWATCH, y + 6)];
                area.draw(&Rectangle::new(corners, fill)).map_err(drawing_error)?;
                if let Some(outline) = outline {
                    area.draw(&Rectangle::new(corners, outline)).map_err(drawing_error)?;
                }
            }
            Swatch::Cross(style) => area.draw(&Cross::new((x + SWATCH / 2, y), 4, style)).map_err(drawing_error)?,
        }
        area.draw(&Text::new(label.clone(), (x + SWATCH + GAP, y), font.clone())).map_err(drawing_error)?;
        x += SWATCH + GAP + text_width(label) + SPACING;
    }
    Ok(())
}

/// Draws the legend of a chart whose series carry labels.
macro_rules! draw_legend {
    ($chart:expr, $position:expr) => {
        $chart
            .configure_series_labels()
            .position($position)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.35))
            .label_font((crate::plot::FONT, crate::plot::LEGEND_SIZE))
            .margin(8)
            .draw()
            .map_err(crate::plot::drawing_error)
    };
}
pub(crate) use draw_legend;

#[cfg(test)]
pub(crate) mod test_support {
    //! Helpers shared by the figure tests: unique temp paths and crude SVG checks.

    use std::path::PathBuf;
    use std::sync::atomic::{AtomicUsize, Ordering};

    static COUNTER: AtomicUsize = AtomicUsize::new(0);

    /// A fresh directory under the system temp dir, unique per process and call.
    pub fn temp_dir(tag: &str) -> PathBuf {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("gantrack-plot-test-{}-{tag}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    /// Copies a rendered figure into `$GANTRACK_PLOT_GALLERY` if that variable is set, so that a
    /// developer can look at the test figures (`GANTRACK_PLOT_GALLERY=/tmp/g cargo test plot`).
    pub fn keep_for_gallery(path: &std::path::Path) {
        if let Some(dir) = std::env::var_os("GANTRACK_PLOT_GALLERY") {
            let dir = PathBuf::from(dir);
            let _ = std::fs::create_dir_all(&dir);
            if let Some(name) = path.file_name() {
                let _ = std::fs::copy(path, dir.join(name));
            }
        }
    }

    /// [`keep_for_gallery`] for an SVG held in memory.
    pub fn keep_svg_for_gallery(name: &str, svg: &str) {
        if let Some(dir) = std::env::var_os("GANTRACK_PLOT_GALLERY") {
            let dir = PathBuf::from(dir);
            let _ = std::fs::create_dir_all(&dir);
            let _ = std::fs::write(dir.join(name), svg);
        }
    }

    /// Number of occurrences of `needle` in `haystack`.
    pub fn count(haystack: &str, needle: &str) -> usize {
        haystack.matches(needle).count()
    }

    /// Reads a written SVG and checks it is a complete SVG document containing `title`.
    pub fn read_svg(path: &std::path::Path, title: &str) -> String {
        let svg = std::fs::read_to_string(path).unwrap_or_default();
        assert!(svg.trim_start().starts_with("<svg"), "not an SVG: {}", &svg[..svg.len().min(80)]);
        assert!(svg.trim_end().ends_with("</svg>"), "SVG not closed");
        assert!(svg.contains(title), "title {title:?} missing");
        keep_for_gallery(path);
        svg
    }

    /// The trimmed contents of all `<text>` elements, in document order.
    pub fn texts(svg: &str) -> Vec<String> {
        svg.split("<text")
            .skip(1)
            .filter_map(|chunk| {
                let body = &chunk[chunk.find('>')? + 1..];
                Some(body[..body.find("</text>")?].trim().to_string())
            })
            .collect()
    }

    /// Calls `check` with a path under a regular file (so creating its parent directory must
    /// fail), then removes the scratch directory.
    pub fn with_unwritable_path(tag: &str, check: impl FnOnce(&std::path::Path)) {
        let dir = temp_dir(tag);
        std::fs::create_dir_all(&dir).unwrap_or(());
        let file = dir.join("regular-file");
        std::fs::write(&file, b"x").unwrap_or(());
        check(&file.join("sub").join("figure.svg"));
        let _ = std::fs::remove_dir_all(dir);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_format_is_compact() {
        assert_eq!(format_tick(0.0), "0");
        assert_eq!(format_tick(2.5), "2.5");
        assert_eq!(format_tick(10.0), "10");
        assert_eq!(format_tick(0.30000000000000004), "0.3");
        assert_eq!(format_tick(-1.25), "-1.25");
        assert_eq!(format_tick(1e-5), "1.0e-5");
        assert_eq!(format_tick(250000.0), "2.5e5");
        assert_eq!(format_tick(-0.00001), "-1.0e-5");
    }

    #[test]
    fn padded_range_handles_degenerate_input() {
        assert_eq!(padded_range(0.0, 10.0, 0.1).ok(), Some((-1.0, 11.0)));
        assert_eq!(padded_range(5.0, 5.0, 0.1).ok(), Some((4.5, 5.5)));
        assert_eq!(padded_range(0.0, 0.0, 0.1).ok(), Some((-1.0, 1.0)));
        assert!(padded_range(-1e308, 1e308, 0.1).is_err());
        assert!(padded_range(f64::MAX, f64::MAX, 0.1).is_err());
    }

    #[test]
    fn write_svg_creates_parents_and_reports_io_errors() {
        let dir = test_support::temp_dir("write");
        let path = dir.join("a").join("b").join("x.svg");
        assert!(write_svg(&path, "<svg></svg>").is_ok());
        assert_eq!(std::fs::read_to_string(&path).unwrap_or_default(), "<svg></svg>");
        test_support::with_unwritable_path("write-bad", |bad| {
            assert!(matches!(write_svg(bad, "<svg/>"), Err(PlotError::Io { .. })));
        });
        let _ = std::fs::remove_dir_all(dir);
    }
}
