//! Trajectory fans (Fig. 4): predicted sample trajectories in road coordinates with history,
//! dashed ground truth, lane boundaries and surrounding cars, several cases in a grid.
//!
//! Coordinates are road coordinates: longitudinal `s` on the x axis, lateral `d` on the y axis.
//! Axes are not equal-aspect (a case spans ~100 m along the road but ~12 m across it).

use std::path::Path;

use plotters::prelude::*;

use super::{
    Figure, PANEL_TITLE_SIZE, PlotError, Rgb, Swatch, check_finite, drawing_error, format_tick, min_max, padded_range,
    palette_color, render_svg, svg_file_fn, titled_panels,
};

/// A surrounding car drawn as a rectangle centred at `(s, d)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarMarker {
    /// Longitudinal position of the centre.
    pub s: f64,
    /// Lateral position of the centre.
    pub d: f64,
    /// Extent along `s` (car length), > 0.
    pub length: f64,
    /// Extent along `d` (car width), > 0.
    pub width: f64,
}

/// One case (panel) of the grid.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FanPanel {
    /// Panel title (e.g. "(a) lane change left, case 3").
    pub title: String,
    /// Observed past trajectory as `(s, d)`, drawn solid.
    pub history: Vec<(f64, f64)>,
    /// Ground-truth future as `(s, d)`, drawn dashed.
    pub truth: Vec<(f64, f64)>,
    /// Predicted sample trajectories, each a polyline of `(s, d)`, drawn thin and transparent.
    pub samples: Vec<Vec<(f64, f64)>>,
    /// Lateral positions of lane boundaries (horizontal lines); the outermost two are drawn
    /// solid (road edges), the others dashed.
    pub lane_boundaries: Vec<f64>,
    /// Other cars at the prediction time.
    pub other_cars: Vec<CarMarker>,
}

/// Options of [`trajectory_fan`].
#[derive(Debug, Clone, PartialEq)]
pub struct FanOptions {
    /// Panels per row; rows are added as needed.
    pub columns: usize,
    /// Draw larger `d` lower. Use it when `d` grows to the right (as NGSIM's local x), so that
    /// the left lane is on top; tick labels still show the true `d`.
    pub flip_lateral: bool,
    /// Opacity of each sample line (overlaps accumulate, so low values show density).
    pub sample_opacity: f64,
    /// Colour of the samples.
    pub sample_color: Rgb,
    /// Colour of the ground truth (the paper uses red dashes).
    pub truth_color: Rgb,
    /// Colour of the history.
    pub history_color: Rgb,
    /// Legend name of the samples.
    pub samples_name: String,
    /// Legend name of the ground truth.
    pub truth_name: String,
    /// Legend name of the history.
    pub history_name: String,
    /// Legend name of the other cars.
    pub cars_name: String,
}

impl Default for FanOptions {
    fn default() -> Self {
        Self {
            columns: 3,
            flip_lateral: false,
            sample_opacity: 0.15,
            sample_color: palette_color(0),
            truth_color: palette_color(3),
            history_color: Rgb(20, 20, 20),
            samples_name: "predicted samples".into(),
            truth_name: "ground truth".into(),
            history_name: "history".into(),
            cars_name: "other cars".into(),
        }
    }
}

impl FanPanel {
    fn validate(&self, index: usize) -> Result<(), PlotError> {
        let what = |field: &str| format!("panel {index} {field}");
        let flat = |points: &[(f64, f64)]| points.iter().flat_map(|&(s, d)| [s, d]).collect::<Vec<_>>();
        check_finite(flat(&self.history), &what("history"))?;
        check_finite(flat(&self.truth), &what("truth"))?;
        for (k, sample) in self.samples.iter().enumerate() {
            check_finite(flat(sample), &what(&format!("sample {k}")))?;
        }
        check_finite(self.lane_boundaries.iter().copied(), &what("lane boundaries"))?;
        for (k, car) in self.other_cars.iter().enumerate() {
            check_finite([car.s, car.d, car.length, car.width], &what(&format!("car {k}")))?;
            if car.length <= 0.0 || car.width <= 0.0 {
                return Err(PlotError::InvalidData(format!("{} has a non-positive size", what(&format!("car {k}")))));
            }
        }
        if self.history.is_empty() && self.truth.is_empty() && self.samples.iter().all(Vec::is_empty) {
            return Err(PlotError::EmptyData(format!("panel {index} has no trajectory to draw")));
        }
        Ok(())
    }

    /// Data extent `((s_lo, s_hi), (d_lo, d_hi))` including lanes and car outlines.
    fn extent(&self) -> Option<((f64, f64), (f64, f64))> {
        let lines = self.history.iter().chain(&self.truth).chain(self.samples.iter().flatten());
        let s = min_max(
            lines
                .clone()
                .map(|p| p.0)
                .chain(self.other_cars.iter().flat_map(|c| [c.s - c.length / 2.0, c.s + c.length / 2.0])),
        )?;
        let d = min_max(
            lines
                .map(|p| p.1)
                .chain(self.lane_boundaries.iter().copied())
                .chain(self.other_cars.iter().flat_map(|c| [c.d - c.width / 2.0, c.d + c.width / 2.0])),
        )?;
        Some((s, d))
    }
}

svg_file_fn! {
    /// Draws the cases in a grid into an SVG file at `path` (use a larger figure for grids, e.g.
    /// 1300 x 750 for 2 x 3). The figure's axis labels go on the bottom row and left column; the
    /// legend goes into the first panel.
    ///
    /// Errors if there are no panels, a panel has no trajectory, a value is non-finite, a car has
    /// a non-positive size, the options are invalid, or on I/O failure.
    trajectory_fan => trajectory_fan_svg(&[FanPanel], &FanOptions)
}

/// [`trajectory_fan`] returning the SVG text instead of writing a file.
pub fn trajectory_fan_svg(figure: &Figure, panels: &[FanPanel], options: &FanOptions) -> Result<String, PlotError> {
    figure.check_size()?;
    if panels.is_empty() {
        return Err(PlotError::EmptyData("trajectory fan has no panels".into()));
    }
    if options.columns == 0 {
        return Err(PlotError::InvalidData("columns must be > 0".into()));
    }
    if !(0.0..=1.0).contains(&options.sample_opacity) {
        return Err(PlotError::InvalidData(format!("sample opacity {} outside [0, 1]", options.sample_opacity)));
    }
    for (i, panel) in panels.iter().enumerate() {
        panel.validate(i)?;
    }
    let columns = options.columns.min(panels.len());
    let rows = panels.len().div_ceil(columns);

    render_svg(figure, |root| {
        let areas = titled_panels(root, figure, &legend_entries(panels, options), (rows, columns))?;
        for (i, (panel, area)) in panels.iter().zip(&areas).enumerate() {
            let placement = Placement {
                // Bottom of its column: no panel below it.
                bottom_row: i + columns >= panels.len(),
                left_column: i % columns == 0,
            };
            draw_panel(area, figure, panel, options, placement)?;
        }
        Ok(())
    })
}

/// Where a panel sits in the grid: decides which axis descriptions it gets.
#[derive(Debug, Clone, Copy)]
struct Placement {
    bottom_row: bool,
    left_column: bool,
}

const LINE_WIDTH: u32 = 2;
const TRUTH_DASH: (u32, u32) = (9, 5);

fn car_fill() -> ShapeStyle {
    Rgb(120, 120, 120).alpha(0.55).filled()
}

fn car_outline() -> ShapeStyle {
    ShapeStyle::from(BLACK.mix(0.7)).stroke_width(1)
}

fn history_style(options: &FanOptions) -> ShapeStyle {
    ShapeStyle::from(options.history_color.plotters()).stroke_width(LINE_WIDTH)
}

fn truth_style(options: &FanOptions) -> ShapeStyle {
    ShapeStyle::from(options.truth_color.plotters()).stroke_width(LINE_WIDTH)
}

/// Legend entries for what any panel actually shows.
fn legend_entries(panels: &[FanPanel], options: &FanOptions) -> Vec<(String, Swatch)> {
    let mut entries = Vec::new();
    if panels.iter().any(|p| p.samples.iter().any(|s| !s.is_empty())) {
        // Swatch more opaque than a single sample line so that it can be seen.
        let style = ShapeStyle::from(options.sample_color.alpha(0.6)).stroke_width(LINE_WIDTH);
        entries.push((options.samples_name.clone(), Swatch::Line { style, dashed: false }));
    }
    if panels.iter().any(|p| !p.history.is_empty()) {
        let style = history_style(options);
        entries.push((options.history_name.clone(), Swatch::Line { style, dashed: false }));
    }
    if panels.iter().any(|p| !p.truth.is_empty()) {
        let style = truth_style(options);
        entries.push((options.truth_name.clone(), Swatch::Line { style, dashed: true }));
    }
    if panels.iter().any(|p| !p.other_cars.is_empty()) {
        entries.push((options.cars_name.clone(), Swatch::Fill { fill: car_fill(), outline: Some(car_outline()) }));
    }
    entries.retain(|(name, _)| !name.is_empty());
    entries
}

/// Draws one validated panel.
fn draw_panel(
    area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    figure: &Figure,
    panel: &FanPanel,
    options: &FanOptions,
    placement: Placement,
) -> Result<(), PlotError> {
    let ((s_lo, s_hi), (d_lo, d_hi)) =
        panel.extent().ok_or_else(|| PlotError::EmptyData(format!("panel {:?} is empty", panel.title)))?;
    // Flipping maps d -> -d for drawing; tick labels undo it so they show the true d.
    let sign = if options.flip_lateral { -1.0 } else { 1.0 };
    let (d_lo, d_hi) = if options.flip_lateral { (-d_hi, -d_lo) } else { (d_lo, d_hi) };
    let (s_lo, s_hi) = padded_range(s_lo, s_hi, 0.02)?;
    let (d_lo, d_hi) = padded_range(d_lo, d_hi, 0.06)?;
    let to_plot = |&(s, d): &(f64, f64)| (s, sign * d);

    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, (super::FONT, PANEL_TITLE_SIZE))
        .margin(8)
        .x_label_area_size(if placement.bottom_row { 42 } else { 26 })
        .y_label_area_size(if placement.left_column { 58 } else { 42 })
        .build_cartesian_2d(s_lo..s_hi, d_lo..d_hi)
        .map_err(drawing_error)?;
    let y_format = |v: &f64| format_tick(sign * *v);
    let mut mesh = chart.configure_mesh();
    super::style_mesh!(mesh)
        .x_labels(6)
        .y_labels(5)
        .x_label_formatter(&|v| format_tick(*v))
        .y_label_formatter(&y_format);
    if placement.bottom_row {
        mesh.x_desc(figure.x_label.as_str());
    }
    if placement.left_column {
        mesh.y_desc(figure.y_label.as_str());
    }
    mesh.draw().map_err(drawing_error)?;

    // Lane boundaries: road edges solid, lane dividers dashed.
    let edges = min_max(panel.lane_boundaries.iter().copied());
    for &d in &panel.lane_boundaries {
        let line = [(s_lo, sign * d), (s_hi, sign * d)];
        let is_edge = edges.is_some_and(|(lo, hi)| d == lo || d == hi);
        let style = ShapeStyle::from(BLACK.mix(0.45)).stroke_width(if is_edge { 2 } else { 1 });
        if is_edge {
            chart.draw_series(LineSeries::new(line, style)).map_err(drawing_error)?;
        } else {
            chart.draw_series(DashedLineSeries::new(line, 10, 8, style)).map_err(drawing_error)?;
        }
    }

    let corners = |c: &CarMarker| {
        [to_plot(&(c.s - c.length / 2.0, c.d - c.width / 2.0)), to_plot(&(c.s + c.length / 2.0, c.d + c.width / 2.0))]
    };
    chart
        .draw_series(panel.other_cars.iter().map(|c| Rectangle::new(corners(c), car_fill())))
        .map_err(drawing_error)?;
    chart
        .draw_series(panel.other_cars.iter().map(|c| Rectangle::new(corners(c), car_outline())))
        .map_err(drawing_error)?;

    let sample_style = ShapeStyle::from(options.sample_color.alpha(options.sample_opacity)).stroke_width(1);
    for sample in panel.samples.iter().filter(|s| !s.is_empty()) {
        chart.draw_series(LineSeries::new(sample.iter().map(to_plot), sample_style)).map_err(drawing_error)?;
    }

    if let Some(last) = panel.history.last() {
        let style = history_style(options);
        chart.draw_series(LineSeries::new(panel.history.iter().map(to_plot), style)).map_err(drawing_error)?;
        // Mark the prediction start (last observed position).
        chart.draw_series(std::iter::once(Circle::new(to_plot(last), 4, style.filled()))).map_err(drawing_error)?;
    }

    if !panel.truth.is_empty() {
        chart
            .draw_series(DashedLineSeries::new(
                panel.truth.iter().map(to_plot),
                TRUTH_DASH.0,
                TRUTH_DASH.1,
                truth_style(options),
            ))
            .map_err(drawing_error)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{count, keep_svg_for_gallery, read_svg, temp_dir, texts, with_unwritable_path};
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// A lane change from the centre lane (d = 0) towards `target` over 5 s at ~20 m/s, with
    /// `k` noisy samples, some of which keep the lane (multi-modal).
    fn case(title: &str, target: f64, k: usize, seed: u64) -> FanPanel {
        let mut rng = StdRng::seed_from_u64(seed);
        let smooth = |u: f64| u * u * (3.0 - 2.0 * u);
        let future = |goal: f64, speed: f64, jitter: f64| -> Vec<(f64, f64)> {
            (0..=25)
                .map(|i| {
                    let t = i as f64 * 0.2;
                    (speed * t, goal * smooth((t / 4.0).min(1.0)) + jitter * t / 5.0)
                })
                .collect()
        };
        let history = (0..=15).map(|i| (-20.0 * (15 - i) as f64 * 0.2, -0.02 * (15 - i) as f64)).collect();
        let samples = (0..k)
            .map(|_| {
                let goal = if rng.random_bool(0.75) { target } else { 0.0 };
                future(goal + rng.random_range(-0.4..0.4), rng.random_range(18.0..22.0), rng.random_range(-0.3..0.3))
            })
            .collect();
        FanPanel {
            title: title.into(),
            history,
            truth: future(target, 20.0, 0.0),
            samples,
            lane_boundaries: vec![-5.55, -1.85, 1.85, 5.55],
            other_cars: vec![
                CarMarker { s: 30.0, d: 0.0, length: 4.8, width: 1.9 },
                CarMarker { s: 12.0, d: 3.7, length: 4.5, width: 1.8 },
                CarMarker { s: -15.0, d: -3.7, length: 5.0, width: 2.0 },
            ],
        }
    }

    #[test]
    fn grid_of_six_cases_renders() {
        let dir = temp_dir("fan");
        let path = dir.join("fig4.svg");
        let fig = Figure::new("Predicted trajectories", "s (m)", "d (m)").with_size(1300, 750);
        let panels: Vec<FanPanel> = (0..6)
            .map(|i| {
                let target = if i < 3 { 3.7 } else { -3.7 };
                let side = if i < 3 { "(a) LCL" } else { "(b) LCR" };
                case(&format!("{side} case {}", i % 3 + 1), target, 40, i as u64)
            })
            .collect();
        trajectory_fan(&path, &fig, &panels, &FanOptions::default()).unwrap();
        let svg = read_svg(&path, "Predicted trajectories");
        assert!(svg.contains("(a) LCL case 1") && svg.contains("(b) LCR case 3"));
        // 6 panels x 40 samples drawn as polylines at the sample opacity.
        assert_eq!(count(&svg, r#"opacity="0.15""#), 240);
        // 3 cars per panel, fill and outline each.
        assert!(count(&svg, "<rect") >= 6 * 3 * 2);
        // Legend only once.
        assert_eq!(count(&svg, "predicted samples"), 1);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn flipped_lateral_axis_keeps_true_tick_labels() {
        let fig = Figure::new("flip", "s", "d");
        let panel = case("one", 3.7, 5, 9);
        let options = FanOptions { flip_lateral: true, ..Default::default() };
        let flipped = trajectory_fan_svg(&fig, std::slice::from_ref(&panel), &options).unwrap();
        let plain = trajectory_fan_svg(&fig, &[panel], &FanOptions::default()).unwrap();
        keep_svg_for_gallery("fan-flipped.svg", &flipped);
        // Same tick labels (true d values, not negated ones) in both, in mirrored order.
        let mut flipped_labels = texts(&flipped);
        let mut plain_labels = texts(&plain);
        assert_ne!(flipped_labels, plain_labels);
        flipped_labels.sort();
        plain_labels.sort();
        assert_eq!(flipped_labels, plain_labels);
        assert!(plain_labels.iter().any(|l| l.starts_with('-')));
    }

    #[test]
    fn fan_errors() {
        let fig = Figure::new("f", "s", "d");
        let options = FanOptions::default();
        assert!(matches!(trajectory_fan_svg(&fig, &[], &options), Err(PlotError::EmptyData(_))));
        let empty = FanPanel { title: "empty".into(), lane_boundaries: vec![0.0], ..Default::default() };
        assert!(matches!(trajectory_fan_svg(&fig, &[empty], &options), Err(PlotError::EmptyData(_))));
        let mut nan = case("nan", 3.7, 3, 1);
        nan.samples[1][4].1 = f64::INFINITY;
        assert!(matches!(trajectory_fan_svg(&fig, &[nan], &options), Err(PlotError::InvalidData(_))));
        let mut car = case("car", 3.7, 3, 1);
        car.other_cars[0].length = 0.0;
        assert!(trajectory_fan_svg(&fig, &[car], &options).is_err());
        let zero_columns = FanOptions { columns: 0, ..Default::default() };
        assert!(trajectory_fan_svg(&fig, &[case("c", 3.7, 3, 1)], &zero_columns).is_err());
        with_unwritable_path("fan-bad", |bad| {
            assert!(matches!(trajectory_fan(bad, &fig, &[case("c", 3.7, 3, 1)], &options), Err(PlotError::Io { .. })));
        });
    }
}
