//! Line plots of several named series: MAE-vs-iteration curves (Fig. 2c), benchmark curves.

use std::path::Path;

use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::prelude::*;

use super::{
    Figure, LegendPosition, PlotError, Series, check_range, draw_legend, drawing_error, format_tick, min_max,
    padded_range, palette_color, render_svg, single_chart, style_mesh, svg_file_fn,
};

/// Options of [`line_plot`].
#[derive(Debug, Clone, PartialEq)]
pub struct LinePlotOptions {
    /// Logarithmic y axis (base 10); points with `y <= 0` are left out (gaps in the line).
    pub log_y: bool,
    /// Draw a small circle at every point.
    pub markers: bool,
    /// Line width in pixels.
    pub line_width: u32,
    /// Fixed x range instead of the data range.
    pub x_range: Option<(f64, f64)>,
    /// Fixed y range instead of the data range (positive bounds if `log_y`).
    pub y_range: Option<(f64, f64)>,
    /// Legend placement.
    pub legend: LegendPosition,
}

impl Default for LinePlotOptions {
    fn default() -> Self {
        Self {
            log_y: false,
            markers: false,
            line_width: 2,
            x_range: None,
            y_range: None,
            legend: LegendPosition::UpperRight,
        }
    }
}

svg_file_fn! {
    /// Draws the named series as lines into an SVG file at `path`.
    ///
    /// Non-finite points (and `y <= 0` with `log_y`) are skipped and break the line. Errors if no
    /// series has a drawable point, on an invalid axis range, or on I/O failure.
    line_plot => line_plot_svg(&[Series], &LinePlotOptions)
}

/// [`line_plot`] returning the SVG text instead of writing a file.
pub fn line_plot_svg(figure: &Figure, series: &[Series], options: &LinePlotOptions) -> Result<String, PlotError> {
    figure.check_size()?;
    check_range(options.x_range, "x")?;
    check_range(options.y_range, "y")?;
    if options.log_y && options.y_range.is_some_and(|(lo, _)| lo <= 0.0) {
        return Err(PlotError::InvalidData("log-scale y range must be positive".into()));
    }
    let drawable = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite() && (!options.log_y || y > 0.0);
    let (x_lo, x_hi) = min_max(series.iter().flat_map(|s| s.points.iter().filter(|p| drawable(p)).map(|p| p.0)))
        .ok_or_else(|| PlotError::EmptyData("line plot has no drawable points".into()))?;
    let (y_lo, y_hi) = min_max(series.iter().flat_map(|s| s.points.iter().filter(|p| drawable(p)).map(|p| p.1)))
        .ok_or_else(|| PlotError::EmptyData("line plot has no drawable points".into()))?;
    let x_range = match options.x_range {
        Some(range) => range,
        None => padded_range(x_lo, x_hi, 0.02)?,
    };

    render_svg(figure, |root| {
        if options.log_y {
            // A decade of margin is too much on a log axis; pad by ~5% of the log span.
            let (lo, hi) = match options.y_range {
                Some(range) => range,
                None => {
                    let (llo, lhi) = padded_range(y_lo.log10(), y_hi.log10(), 0.05)?;
                    (10f64.powf(llo), 10f64.powf(lhi))
                }
            };
            check_range(Some((lo, hi)), "log y")?;
            let (bold, light) = log_ticks(lo, hi);
            let y_spec = (lo..hi).log_scale().with_key_points(bold).with_light_points(light);
            draw_lines(root, figure, series, options, x_range, y_spec, &drawable)?;
        } else {
            let (lo, hi) = match options.y_range {
                Some(range) => range,
                None => padded_range(y_lo, y_hi, 0.05)?,
            };
            draw_lines(root, figure, series, options, x_range, lo..hi, &drawable)?;
        }
        Ok(())
    })
}

/// Tick values of a log axis over `[lo, hi]` (0 < lo < hi): labelled ticks at 1-2-5 x 10^k when
/// that gives at most 10 of them, else at decades (thinned to at most 10); grid-only ticks at
/// every 1..9 x 10^k. plotters' own log ticks label only decades, which leaves a one-decade
/// axis with a single label.
fn log_ticks(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
    let first = lo.log10().floor() as i32;
    let last = hi.log10().ceil() as i32;
    let within = |v: &f64| *v >= lo * (1.0 - 1e-9) && *v <= hi * (1.0 + 1e-9);
    let with_mantissas = |mantissas: &[f64]| -> Vec<f64> {
        (first..=last).flat_map(|e| mantissas.iter().map(move |m| m * 10f64.powi(e))).filter(within).collect()
    };
    let light = with_mantissas(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]);
    let one_two_five = with_mantissas(&[1.0, 2.0, 5.0]);
    let bold = if one_two_five.len() <= 10 {
        one_two_five
    } else {
        let decades = with_mantissas(&[1.0]);
        let stride = decades.len().div_ceil(10).max(1);
        decades.into_iter().step_by(stride).collect()
    };
    (bold, light)
}

/// Draws axes, lines and legend; generic over the y coordinate (linear or log).
fn draw_lines<YS>(
    root: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    figure: &Figure,
    series: &[Series],
    options: &LinePlotOptions,
    x_range: (f64, f64),
    y_spec: YS,
    drawable: &dyn Fn(&(f64, f64)) -> bool,
) -> Result<(), PlotError>
where
    YS: AsRangedCoord<Value = f64>,
    YS::CoordDescType: ValueFormatter<f64>,
{
    let mut chart = single_chart(root, figure, x_range.0..x_range.1, y_spec)?;
    style_mesh!(chart.configure_mesh())
        .x_desc(figure.x_label.as_str())
        .y_desc(figure.y_label.as_str())
        .x_labels(9)
        .y_labels(7)
        .x_label_formatter(&|v| format_tick(*v))
        .y_label_formatter(&|v| format_tick(*v))
        .draw()
        .map_err(drawing_error)?;

    let mut any_labelled = false;
    for (index, s) in series.iter().enumerate() {
        let color = s.color.unwrap_or_else(|| palette_color(index)).plotters();
        let style = ShapeStyle::from(color).stroke_width(options.line_width);
        let mut labelled = false;
        // Split at undrawable points so that gaps show instead of bridging lines.
        for run in s.points.split(|p| !drawable(p)).filter(|r| !r.is_empty()) {
            let drawn = chart.draw_series(LineSeries::new(run.iter().copied(), style)).map_err(drawing_error)?;
            if !labelled && !s.name.is_empty() {
                drawn.label(s.name.as_str()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], style));
                labelled = true;
                any_labelled = true;
            }
            if options.markers {
                chart
                    .draw_series(run.iter().map(|&p| Circle::new(p, 3, ShapeStyle::from(color).filled())))
                    .map_err(drawing_error)?;
            }
        }
    }
    if let Some(position) = options.legend.plotters().filter(|_| any_labelled) {
        draw_legend!(chart, position)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{count, read_svg, temp_dir, with_unwritable_path};
    use super::*;

    fn curves() -> Vec<Series> {
        let gammas = [0.0, 0.33, 1.0];
        gammas
            .iter()
            .map(|g| {
                let points = (0..=60)
                    .map(|i| {
                        let it = i as f64 * 500.0;
                        (it, 0.05 + (1.0 + g) * (-(it / 6000.0) * (1.0 + g)).exp())
                    })
                    .collect();
                Series::new(format!("gamma = {g}"), points)
            })
            .collect()
    }

    #[test]
    fn line_plot_writes_svg_with_one_polyline_per_series() {
        let dir = temp_dir("line");
        let path = dir.join("mae.svg");
        let fig = Figure::new("MAE during training", "iteration", "MAE");
        line_plot(&path, &fig, &curves(), &LinePlotOptions::default()).unwrap();
        let svg = read_svg(&path, "MAE during training");
        assert!(svg.contains("iteration") && svg.contains("gamma = 0.33"));
        // 3 data lines + 3 legend swatches, plus axis/grid lines (also polylines).
        assert!(count(&svg, "<polyline") >= 6, "{}", count(&svg, "<polyline"));
        assert!(svg.contains(r#"width="900""#) && svg.contains(r#"height="500""#));
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn log_scale_markers_and_gaps() {
        let dir = temp_dir("line-log");
        let path = dir.join("log.svg");
        let fig = Figure::new("log curve", "x", "y").with_size(600, 400);
        let mut series = curves();
        // A NaN and a non-positive value split the first series into three runs.
        series[0].points[10].1 = f64::NAN;
        series[0].points[20].1 = 0.0;
        let options = LinePlotOptions { log_y: true, markers: true, ..Default::default() };
        line_plot(&path, &fig, &series, &options).unwrap();
        let svg = read_svg(&path, "log curve");
        // 61 + 61 + 59 points get a marker each.
        assert_eq!(count(&svg, "<circle"), 181);
        let plain = line_plot_svg(&fig, &curves(), &options).unwrap();
        // Two extra runs in the gapped version.
        assert_eq!(count(&svg, "<polyline"), count(&plain, "<polyline") + 2);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn log_ticks_use_1_2_5_or_decades() {
        let close =
            |a: &[f64], b: &[f64]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-12 * y.abs());
        let (bold, light) = log_ticks(0.04, 2.2);
        assert!(close(&bold, &[0.05, 0.1, 0.2, 0.5, 1.0, 2.0]), "{bold:?}");
        // 0.04..0.09 (6), 0.1..0.9 (9), 1 and 2.
        assert_eq!(light.len(), 6 + 9 + 2);
        let (bold, _) = log_ticks(1e-6, 1e6);
        assert_eq!(bold.len(), 7);
        assert!((bold[0] - 1e-6).abs() < 1e-18 && (bold[6] - 1e6).abs() < 1e-6);
    }

    #[test]
    fn line_plot_errors() {
        let fig = Figure::new("t", "x", "y");
        let options = LinePlotOptions::default();
        assert!(matches!(line_plot_svg(&fig, &[], &options), Err(PlotError::EmptyData(_))));
        let nan_only = [Series::new("nan", vec![(f64::NAN, 1.0)])];
        assert!(matches!(line_plot_svg(&fig, &nan_only, &options), Err(PlotError::EmptyData(_))));
        let bad_range = LinePlotOptions { y_range: Some((1.0, 1.0)), ..Default::default() };
        assert!(line_plot_svg(&fig, &curves(), &bad_range).is_err());
        let bad_log = LinePlotOptions { log_y: true, y_range: Some((0.0, 1.0)), ..Default::default() };
        assert!(line_plot_svg(&fig, &curves(), &bad_log).is_err());
        assert!(line_plot_svg(&fig.clone().with_size(10, 10), &curves(), &options).is_err());
        // Spans that overflow f64 are refused (plotters' tick search would never end), tiny
        // magnitudes still plot.
        let huge = [Series::new("huge", vec![(0.0, -1e308), (1.0, 1e308)])];
        assert!(matches!(line_plot_svg(&fig, &huge, &options), Err(PlotError::InvalidData(_))));
        let huge_range = LinePlotOptions { x_range: Some((-1e308, 1e308)), ..Default::default() };
        assert!(line_plot_svg(&fig, &curves(), &huge_range).is_err());
        let tiny = [Series::new("tiny", vec![(0.0, 1e-300), (1.0, 3e-300)])];
        assert!(line_plot_svg(&fig, &tiny, &options).is_ok());
        with_unwritable_path("line-bad", |bad| {
            assert!(matches!(line_plot(bad, &fig, &curves(), &options), Err(PlotError::Io { .. })));
        });
    }
}
