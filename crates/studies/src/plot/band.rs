//! Tracking figures (Fig. 2d): ground truth, measurements, estimate mean and a shaded credible
//! band over time, one panel per state component stacked vertically in one SVG.

use std::path::Path;

use plotters::prelude::*;

use super::{
    Figure, PlotError, Rgb, Swatch, check_finite, drawing_error, format_tick, min_max, padded_range, palette_color,
    render_svg, style_mesh, svg_file_fn, titled_panels,
};

/// One panel: the time series of one state component.
#[derive(Debug, Clone, PartialEq)]
pub struct BandPanel {
    /// Y-axis label of the panel (e.g. "x (prey)"); empty uses the figure's y label.
    pub y_label: String,
    /// Time of each estimate; the x coordinates of `truth`, `mean`, `lower`, `upper`.
    pub time: Vec<f64>,
    /// Ground truth at `time` (same length), if known.
    pub truth: Option<Vec<f64>>,
    /// Measurements as `(time, value)`; may be empty or at other times than `time`.
    pub measurements: Vec<(f64, f64)>,
    /// Estimate (e.g. particle mean) at `time`.
    pub mean: Vec<f64>,
    /// Lower edge of the credible band at `time` (must be <= `upper`).
    pub lower: Vec<f64>,
    /// Upper edge of the credible band at `time`.
    pub upper: Vec<f64>,
}

/// Legend names and colours of [`band_plot`].
#[derive(Debug, Clone, PartialEq)]
pub struct BandOptions {
    /// Legend name of the ground truth line.
    pub truth_name: String,
    /// Legend name of the measurement points.
    pub measurement_name: String,
    /// Legend name of the estimate line.
    pub estimate_name: String,
    /// Legend name of the shaded band (say which interval it is, e.g. "90% interval").
    pub band_name: String,
    /// Colour of the estimate line and band.
    pub estimate_color: Rgb,
    /// Colour of the ground truth line.
    pub truth_color: Rgb,
    /// Colour of the measurements.
    pub measurement_color: Rgb,
}

impl Default for BandOptions {
    fn default() -> Self {
        Self {
            truth_name: "ground truth".into(),
            measurement_name: "measurements".into(),
            estimate_name: "estimate (mean)".into(),
            band_name: "credible band".into(),
            estimate_color: palette_color(0),
            truth_color: Rgb(30, 30, 30),
            measurement_color: palette_color(3),
        }
    }
}

impl BandPanel {
    fn validate(&self, index: usize) -> Result<(), PlotError> {
        let what = |field: &str| format!("panel {index} {field}");
        let n = self.time.len();
        if n == 0 {
            return Err(PlotError::EmptyData(format!("panel {index} has no time steps")));
        }
        for (field, values) in [("mean", &self.mean), ("lower", &self.lower), ("upper", &self.upper)]
            .into_iter()
            .chain(self.truth.as_ref().map(|t| ("truth", t)))
        {
            if values.len() != n {
                return Err(PlotError::InvalidData(format!(
                    "{} has {} values for {n} time steps",
                    what(field),
                    values.len()
                )));
            }
            check_finite(values.iter().copied(), &what(field))?;
        }
        check_finite(self.time.iter().copied(), &what("time"))?;
        check_finite(self.measurements.iter().flat_map(|&(t, v)| [t, v]), &what("measurements"))?;
        if let Some(i) = self.lower.iter().zip(&self.upper).position(|(l, u)| l > u) {
            return Err(PlotError::InvalidData(format!("{}: lower > upper at step {i}", what("band"))));
        }
        Ok(())
    }
}

svg_file_fn! {
    /// Draws the panels stacked vertically into an SVG file at `path`; the figure's x label goes
    /// under the bottom panel, the legend into the top panel.
    ///
    /// Errors if there are no panels, a panel is empty or inconsistent (lengths, non-finite values,
    /// lower > upper), or on I/O failure.
    band_plot => band_plot_svg(&[BandPanel], &BandOptions)
}

/// [`band_plot`] returning the SVG text instead of writing a file.
pub fn band_plot_svg(figure: &Figure, panels: &[BandPanel], options: &BandOptions) -> Result<String, PlotError> {
    figure.check_size()?;
    if panels.is_empty() {
        return Err(PlotError::EmptyData("band plot has no panels".into()));
    }
    for (i, panel) in panels.iter().enumerate() {
        panel.validate(i)?;
    }
    render_svg(figure, |root| {
        let areas = titled_panels(root, figure, &legend_entries(panels, options), (panels.len(), 1))?;
        for (i, (panel, area)) in panels.iter().zip(&areas).enumerate() {
            let is_bottom = i + 1 == panels.len();
            draw_panel(area, figure, panel, options, is_bottom)?;
        }
        Ok(())
    })
}

/// Line widths and dash pattern shared by the panels and the legend.
const LINE_WIDTH: u32 = 2;
const MEAN_DASH: (u32, u32) = (8, 4);
const BAND_OPACITY: f64 = 0.25;

fn truth_style(options: &BandOptions) -> ShapeStyle {
    ShapeStyle::from(options.truth_color.plotters()).stroke_width(LINE_WIDTH)
}

fn mean_style(options: &BandOptions) -> ShapeStyle {
    ShapeStyle::from(options.estimate_color.plotters()).stroke_width(LINE_WIDTH)
}

fn band_fill(options: &BandOptions) -> ShapeStyle {
    options.estimate_color.alpha(BAND_OPACITY).filled()
}

fn measurement_style(options: &BandOptions) -> ShapeStyle {
    options.measurement_color.alpha(0.8).filled().stroke_width(2)
}

/// Legend entries for what any panel actually shows.
fn legend_entries(panels: &[BandPanel], options: &BandOptions) -> Vec<(String, Swatch)> {
    let mut entries = vec![(options.band_name.clone(), Swatch::Fill { fill: band_fill(options), outline: None })];
    if panels.iter().any(|p| p.truth.is_some()) {
        entries.push((options.truth_name.clone(), Swatch::Line { style: truth_style(options), dashed: false }));
    }
    entries.push((options.estimate_name.clone(), Swatch::Line { style: mean_style(options), dashed: true }));
    if panels.iter().any(|p| !p.measurements.is_empty()) {
        entries.push((options.measurement_name.clone(), Swatch::Cross(measurement_style(options))));
    }
    entries.retain(|(name, _)| !name.is_empty());
    entries
}

/// Draws one validated panel.
fn draw_panel(
    area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    figure: &Figure,
    panel: &BandPanel,
    options: &BandOptions,
    with_x_label: bool,
) -> Result<(), PlotError> {
    let (t_lo, t_hi) = min_max(panel.time.iter().copied().chain(panel.measurements.iter().map(|m| m.0)))
        .ok_or_else(|| PlotError::EmptyData("panel has no time steps".into()))?;
    let values = panel
        .lower
        .iter()
        .chain(&panel.upper)
        .chain(&panel.mean)
        .chain(panel.truth.iter().flatten())
        .copied()
        .chain(panel.measurements.iter().map(|m| m.1));
    let (v_lo, v_hi) = min_max(values).ok_or_else(|| PlotError::EmptyData("panel has no values".into()))?;
    let (t_lo, t_hi) = padded_range(t_lo, t_hi, 0.01)?;
    let (v_lo, v_hi) = padded_range(v_lo, v_hi, 0.06)?;
    let y_label = if panel.y_label.is_empty() { figure.y_label.as_str() } else { panel.y_label.as_str() };

    let mut chart = ChartBuilder::on(area)
        .margin(10)
        .x_label_area_size(if with_x_label { 45 } else { 28 })
        .y_label_area_size(65)
        .build_cartesian_2d(t_lo..t_hi, v_lo..v_hi)
        .map_err(drawing_error)?;
    let mut mesh = chart.configure_mesh();
    style_mesh!(mesh)
        .y_desc(y_label)
        .x_labels(10)
        .y_labels(5)
        .x_label_formatter(&|v| format_tick(*v))
        .y_label_formatter(&|v| format_tick(*v));
    if with_x_label {
        mesh.x_desc(figure.x_label.as_str());
    }
    mesh.draw().map_err(drawing_error)?;

    // Band: upper edge forwards, lower edge backwards, one filled polygon.
    let band: Vec<(f64, f64)> = panel
        .time
        .iter()
        .zip(&panel.upper)
        .map(|(t, u)| (*t, *u))
        .chain(panel.time.iter().zip(&panel.lower).rev().map(|(t, l)| (*t, *l)))
        .collect();
    chart.draw_series(std::iter::once(Polygon::new(band, band_fill(options)))).map_err(drawing_error)?;
    if let Some(truth) = &panel.truth {
        chart
            .draw_series(LineSeries::new(panel.time.iter().copied().zip(truth.iter().copied()), truth_style(options)))
            .map_err(drawing_error)?;
    }
    chart
        .draw_series(DashedLineSeries::new(
            panel.time.iter().copied().zip(panel.mean.iter().copied()),
            MEAN_DASH.0,
            MEAN_DASH.1,
            mean_style(options),
        ))
        .map_err(drawing_error)?;
    let marker = measurement_style(options);
    chart.draw_series(panel.measurements.iter().map(|&p| Cross::new(p, 4, marker))).map_err(drawing_error)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{count, read_svg, temp_dir, texts, with_unwritable_path};
    use super::*;

    /// Predator-prey-like oscillation with a band that widens over time.
    fn panel(phase: f64, label: &str) -> BandPanel {
        let time: Vec<f64> = (0..80).map(|i| i as f64 * 0.05).collect();
        let truth: Vec<f64> = time.iter().map(|t| 2.0 + (2.0 * t + phase).sin()).collect();
        let mean: Vec<f64> = truth.iter().enumerate().map(|(i, v)| v + 0.05 * (i as f64 * 0.7).sin()).collect();
        let half: Vec<f64> = time.iter().map(|t| 0.1 + 0.05 * t).collect();
        BandPanel {
            y_label: label.into(),
            lower: mean.iter().zip(&half).map(|(m, h)| m - h).collect(),
            upper: mean.iter().zip(&half).map(|(m, h)| m + h).collect(),
            measurements: time.iter().zip(&truth).step_by(4).map(|(t, v)| (*t, v + 0.1 * (t * 13.0).sin())).collect(),
            truth: Some(truth),
            mean,
            time,
        }
    }

    #[test]
    fn two_stacked_panels_render() {
        let dir = temp_dir("band");
        let path = dir.join("fig2d.svg");
        let fig = Figure::new("Mixture tracking, 100 particles", "time", "state").with_size(900, 650);
        let options = BandOptions { band_name: "90% interval".into(), ..Default::default() };
        band_plot(&path, &fig, &[panel(0.0, "x (prey)"), panel(1.3, "y (predator)")], &options).unwrap();
        let svg = read_svg(&path, "Mixture tracking, 100 particles");
        assert!(svg.contains("x (prey)") && svg.contains("y (predator)") && svg.contains("90% interval"));
        // One band polygon per panel.
        assert_eq!(count(&svg, "<polygon"), 2);
        // 20 measurements per panel (every 4th of 80), each a cross of two lines, + legend cross.
        assert!(count(&svg, "<line") >= 2 * 20 * 2, "{}", count(&svg, "<line"));
        // One legend for the figure, listing all four entries.
        let labels = texts(&svg);
        for name in ["90% interval", "ground truth", "estimate (mean)", "measurements"] {
            assert_eq!(labels.iter().filter(|l| *l == name).count(), 1, "{name}");
        }
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn band_errors() {
        let fig = Figure::new("b", "t", "v");
        let options = BandOptions::default();
        assert!(matches!(band_plot_svg(&fig, &[], &options), Err(PlotError::EmptyData(_))));
        let mut short = panel(0.0, "x");
        short.mean.pop();
        assert!(matches!(band_plot_svg(&fig, &[short], &options), Err(PlotError::InvalidData(_))));
        let mut crossed = panel(0.0, "x");
        crossed.lower[3] = crossed.upper[3] + 1.0;
        assert!(band_plot_svg(&fig, &[crossed], &options).is_err());
        let mut nan = panel(0.0, "x");
        nan.measurements[0].1 = f64::NAN;
        assert!(band_plot_svg(&fig, &[nan], &options).is_err());
        let mut empty = panel(0.0, "x");
        empty.time.clear();
        assert!(matches!(band_plot_svg(&fig, &[empty], &options), Err(PlotError::EmptyData(_))));
        // No truth and no measurements is fine.
        let mut bare = panel(0.0, "x");
        bare.truth = None;
        bare.measurements.clear();
        let svg = band_plot_svg(&fig, &[bare], &options).unwrap();
        // The legend lists only what is drawn.
        let labels = texts(&svg);
        assert!(labels.iter().any(|l| l == "estimate (mean)"));
        assert!(!labels.iter().any(|l| l == "ground truth" || l == "measurements"));
        with_unwritable_path("band-bad", |bad| {
            assert!(matches!(band_plot(bad, &fig, &[panel(0.0, "x")], &options), Err(PlotError::Io { .. })));
        });
    }
}
