//! Scatter plots of named point sets (mixture components, particle clouds, ...).

use std::path::Path;

use plotters::prelude::*;

use super::{
    Figure, LegendPosition, PlotError, Series, check_finite, check_range, draw_legend, drawing_error, format_tick,
    min_max, padded_range, palette_color, render_svg, single_chart, style_mesh, svg_file_fn,
};

/// Options of [`scatter_plot`].
#[derive(Debug, Clone, PartialEq)]
pub struct ScatterOptions {
    /// Marker radius in pixels.
    pub radius: u32,
    /// Marker opacity (overlapping points darken, showing density).
    pub opacity: f64,
    /// Fixed x range instead of the data range.
    pub x_range: Option<(f64, f64)>,
    /// Fixed y range instead of the data range.
    pub y_range: Option<(f64, f64)>,
    /// Legend placement.
    pub legend: LegendPosition,
}

impl Default for ScatterOptions {
    fn default() -> Self {
        Self { radius: 3, opacity: 0.6, x_range: None, y_range: None, legend: LegendPosition::UpperRight }
    }
}

svg_file_fn! {
    /// Draws each series as filled circles (its own colour, or the palette colour by index) into
    /// an SVG file at `path`.
    ///
    /// Errors if there are no points at all, a value is non-finite, the options are invalid, or on
    /// I/O failure. Empty series are allowed (they are skipped, also in the legend).
    scatter_plot => scatter_plot_svg(&[Series], &ScatterOptions)
}

/// [`scatter_plot`] returning the SVG text instead of writing a file.
pub fn scatter_plot_svg(figure: &Figure, series: &[Series], options: &ScatterOptions) -> Result<String, PlotError> {
    figure.check_size()?;
    check_range(options.x_range, "x")?;
    check_range(options.y_range, "y")?;
    if !(0.0..=1.0).contains(&options.opacity) || options.radius == 0 {
        return Err(PlotError::InvalidData("scatter opacity must be in [0, 1] and radius > 0".into()));
    }
    for s in series {
        check_finite(s.points.iter().flat_map(|&(x, y)| [x, y]), &format!("series {:?}", s.name))?;
    }
    let all = || series.iter().flat_map(|s| s.points.iter());
    let no_points = || PlotError::EmptyData("scatter plot has no points".into());
    let (x_lo, x_hi) = min_max(all().map(|p| p.0)).ok_or_else(no_points)?;
    let (y_lo, y_hi) = min_max(all().map(|p| p.1)).ok_or_else(no_points)?;
    let (x_lo, x_hi) = match options.x_range {
        Some(range) => range,
        None => padded_range(x_lo, x_hi, 0.04)?,
    };
    let (y_lo, y_hi) = match options.y_range {
        Some(range) => range,
        None => padded_range(y_lo, y_hi, 0.06)?,
    };

    render_svg(figure, |root| {
        let mut chart = single_chart(root, figure, x_lo..x_hi, y_lo..y_hi)?;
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
        for (index, s) in series.iter().enumerate().filter(|(_, s)| !s.points.is_empty()) {
            let color = s.color.unwrap_or_else(|| palette_color(index));
            let style = color.alpha(options.opacity).filled();
            let radius = options.radius;
            let drawn =
                chart.draw_series(s.points.iter().map(|&p| Circle::new(p, radius, style))).map_err(drawing_error)?;
            if !s.name.is_empty() {
                // Legend marker fully opaque so that light colours stay readable.
                let legend = color.plotters().filled();
                drawn.label(s.name.as_str()).legend(move |(x, y)| Circle::new((x + 10, y), radius.max(4), legend));
                any_labelled = true;
            }
        }
        if let Some(position) = options.legend.plotters().filter(|_| any_labelled) {
            draw_legend!(chart, position)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::super::Rgb;
    use super::super::test_support::{count, read_svg, temp_dir, with_unwritable_path};
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;
    use rand_distr::{Distribution, Normal};

    fn cluster(name: &str, centre: (f64, f64), n: usize, seed: u64) -> Series {
        let mut rng = StdRng::seed_from_u64(seed);
        let noise = Normal::new(0.0, 0.5).unwrap();
        let points = (0..n).map(|_| (centre.0 + noise.sample(&mut rng), centre.1 + noise.sample(&mut rng))).collect();
        Series::new(name, points)
    }

    #[test]
    fn scatter_renders_every_point_with_its_colour() {
        let dir = temp_dir("scatter");
        let path = dir.join("particles.svg");
        let fig = Figure::new("Particles by mixture component", "x", "y");
        let series = [
            cluster("component 1", (0.0, 0.0), 150, 1),
            cluster("component 2", (3.0, 1.0), 100, 2).with_color(Rgb(1, 2, 3)),
        ];
        scatter_plot(&path, &fig, &series, &ScatterOptions::default()).unwrap();
        let svg = read_svg(&path, "Particles by mixture component");
        // 250 points + 2 legend markers.
        assert_eq!(count(&svg, "<circle"), 252);
        // The custom colour is used for the second component (100 points + legend).
        assert_eq!(count(&svg, r##"fill="#010203""##), 101);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn scatter_errors() {
        let fig = Figure::new("s", "x", "y");
        let options = ScatterOptions::default();
        assert!(matches!(scatter_plot_svg(&fig, &[], &options), Err(PlotError::EmptyData(_))));
        let empty = [Series::new("e", vec![])];
        assert!(matches!(scatter_plot_svg(&fig, &empty, &options), Err(PlotError::EmptyData(_))));
        let nan = [Series::new("n", vec![(0.0, f64::NAN)])];
        assert!(matches!(scatter_plot_svg(&fig, &nan, &options), Err(PlotError::InvalidData(_))));
        // A single point is a valid plot (degenerate range is padded).
        assert!(scatter_plot_svg(&fig, &[Series::new("p", vec![(1.0, 1.0)])], &options).is_ok());
        with_unwritable_path("scatter-bad", |bad| {
            assert!(matches!(
                scatter_plot(bad, &fig, &[cluster("c", (0.0, 0.0), 5, 3)], &options),
                Err(PlotError::Io { .. })
            ));
        });
    }
}
