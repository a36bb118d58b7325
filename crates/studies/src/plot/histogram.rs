//! Overlaid normalised histograms on shared bins (e.g. simulated vs real speed distribution).

use std::path::Path;

use plotters::prelude::*;

use super::{
    Figure, LegendPosition, PlotError, Rgb, check_finite, check_range, draw_legend, drawing_error, format_tick,
    min_max, padded_range, palette_color, render_svg, single_chart, style_mesh, svg_file_fn,
};

/// A named sample to histogram.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Legend entry; empty leaves it out of the legend.
    pub name: String,
    /// The values (any order).
    pub values: Vec<f64>,
    /// Colour; `None` takes the palette colour by index.
    pub color: Option<Rgb>,
}

impl Sample {
    /// A sample with the palette colour.
    pub fn new(name: impl Into<String>, values: Vec<f64>) -> Self {
        Self { name: name.into(), values, color: None }
    }
}

/// What the bar heights mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Normalization {
    /// Probability density: bar areas of a sample sum to 1 (comparable across bin widths).
    #[default]
    Density,
    /// Fraction of the sample in each bin: heights sum to 1.
    Probability,
    /// Raw counts.
    Count,
}

/// Options of [`histogram_plot`].
#[derive(Debug, Clone, PartialEq)]
pub struct HistogramOptions {
    /// Number of equal-width bins shared by all samples (> 0).
    pub bins: usize,
    /// Bar height normalisation.
    pub normalization: Normalization,
    /// Binned range; default is the range of all values. Values outside are left out, but the
    /// normalisation still divides by the full sample size (so missing mass shows).
    pub range: Option<(f64, f64)>,
    /// Fill opacity of the bars (the outline is opaque).
    pub opacity: f64,
    /// Legend placement.
    pub legend: LegendPosition,
}

impl Default for HistogramOptions {
    fn default() -> Self {
        Self {
            bins: 30,
            normalization: Normalization::Density,
            range: None,
            opacity: 0.35,
            legend: LegendPosition::UpperRight,
        }
    }
}

/// Bar heights of `values` on `bins` equal bins over `[lo, hi]` (the last bin is closed).
fn bin_heights(values: &[f64], lo: f64, hi: f64, bins: usize, normalization: Normalization) -> Vec<f64> {
    let width = (hi - lo) / bins as f64;
    let mut counts = vec![0usize; bins];
    for &v in values.iter().filter(|v| (lo..=hi).contains(*v)) {
        let index = (((v - lo) / width) as usize).min(bins - 1);
        counts[index] += 1;
    }
    let n = values.len().max(1) as f64;
    counts
        .into_iter()
        .map(|c| match normalization {
            Normalization::Density => c as f64 / (n * width),
            Normalization::Probability => c as f64 / n,
            Normalization::Count => c as f64,
        })
        .collect()
}

svg_file_fn! {
    /// Draws the samples as overlaid translucent histograms with outlines into an SVG file at
    /// `path`.
    ///
    /// Errors if there are no values at all, a value is non-finite, the options are invalid, or on
    /// I/O failure. Empty samples are skipped.
    histogram_plot => histogram_plot_svg(&[Sample], &HistogramOptions)
}

/// [`histogram_plot`] returning the SVG text instead of writing a file.
pub fn histogram_plot_svg(
    figure: &Figure,
    samples: &[Sample],
    options: &HistogramOptions,
) -> Result<String, PlotError> {
    figure.check_size()?;
    check_range(options.range, "histogram")?;
    if options.bins == 0 || options.bins > 10_000 {
        return Err(PlotError::InvalidData(format!("bins must be in 1..=10000, got {}", options.bins)));
    }
    if !(0.0..=1.0).contains(&options.opacity) {
        return Err(PlotError::InvalidData(format!("opacity {} outside [0, 1]", options.opacity)));
    }
    for s in samples {
        check_finite(s.values.iter().copied(), &format!("sample {:?}", s.name))?;
    }
    let (lo, hi) = match options.range {
        Some(range) => range,
        None => {
            let (lo, hi) = min_max(samples.iter().flat_map(|s| s.values.iter().copied()))
                .ok_or_else(|| PlotError::EmptyData("histogram has no values".into()))?;
            // A constant sample still needs a bin of positive width.
            padded_range(lo, hi, 0.0)?
        }
    };
    if samples.iter().all(|s| s.values.is_empty()) {
        return Err(PlotError::EmptyData("histogram has no values".into()));
    }
    let width = (hi - lo) / options.bins as f64;
    let heights: Vec<Vec<f64>> =
        samples.iter().map(|s| bin_heights(&s.values, lo, hi, options.bins, options.normalization)).collect();
    let top = heights.iter().flatten().copied().fold(0.0, f64::max);
    let top = if top > 0.0 { top * 1.08 } else { 1.0 };
    if !top.is_finite() {
        return Err(PlotError::InvalidData("histogram bins too narrow: bar heights overflow".into()));
    }

    render_svg(figure, |root| {
        let (x_lo, x_hi) = padded_range(lo, hi, 0.02)?;
        let mut chart = single_chart(root, figure, x_lo..x_hi, 0.0..top)?;
        style_mesh!(chart.configure_mesh())
            .disable_x_mesh()
            .x_desc(figure.x_label.as_str())
            .y_desc(figure.y_label.as_str())
            .x_labels(9)
            .y_labels(6)
            .x_label_formatter(&|v| format_tick(*v))
            .y_label_formatter(&|v| format_tick(*v))
            .draw()
            .map_err(drawing_error)?;
        let edge = |i: usize| lo + i as f64 * width;
        let styles = |index: usize, sample: &Sample| {
            let color = sample.color.unwrap_or_else(|| palette_color(index));
            (color.alpha(options.opacity).filled(), ShapeStyle::from(color.plotters()).stroke_width(2))
        };
        let drawn_samples = || samples.iter().zip(&heights).enumerate().filter(|(_, (s, _))| !s.values.is_empty());
        // All fills first, then all outlines: later fills must not hide earlier outlines.
        for (index, (sample, bars)) in drawn_samples() {
            let (fill, _) = styles(index, sample);
            chart
                .draw_series(
                    bars.iter()
                        .enumerate()
                        .filter(|(_, h)| **h > 0.0)
                        .map(|(i, h)| Rectangle::new([(edge(i), 0.0), (edge(i + 1), *h)], fill)),
                )
                .map_err(drawing_error)?;
        }
        let mut any_labelled = false;
        for (index, (sample, bars)) in drawn_samples() {
            let (fill, line) = styles(index, sample);
            // Step outline: up and across every bin, down at the end.
            let mut outline = vec![(lo, 0.0)];
            for (i, h) in bars.iter().enumerate() {
                outline.push((edge(i), *h));
                outline.push((edge(i + 1), *h));
            }
            outline.push((hi, 0.0));
            let drawn = chart.draw_series(LineSeries::new(outline, line)).map_err(drawing_error)?;
            if !sample.name.is_empty() {
                drawn.label(sample.name.as_str()).legend(move |(x, y)| {
                    EmptyElement::at((x, y))
                        + Rectangle::new([(0, -6), (18, 6)], fill)
                        + Rectangle::new([(0, -6), (18, 6)], line)
                });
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
    use super::super::test_support::{count, read_svg, temp_dir, with_unwritable_path};
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn density_heights_integrate_to_one() {
        let values = [0.0, 0.1, 0.5, 0.9, 1.0, 1.0];
        let h = bin_heights(&values, 0.0, 1.0, 4, Normalization::Density);
        let area: f64 = h.iter().map(|x| x * 0.25).sum();
        assert!((area - 1.0).abs() < 1e-12);
        // Bins [0,.25) {0, .1}, [.25,.5) {}, [.5,.75) {.5}, [.75,1] {.9, 1, 1}.
        assert_eq!(bin_heights(&values, 0.0, 1.0, 4, Normalization::Count), vec![2.0, 0.0, 1.0, 3.0]);
        // Outside-range values are dropped but still count in the normaliser.
        let p = bin_heights(&[0.5, 7.0], 0.0, 1.0, 2, Normalization::Probability);
        assert_eq!(p, vec![0.0, 0.5]);
    }

    #[test]
    fn two_overlaid_histograms_render() {
        let dir = temp_dir("hist");
        let path = dir.join("speed.svg");
        let mut rng = StdRng::seed_from_u64(4);
        let sim = Normal::new(25.0, 3.0).unwrap();
        let real = Normal::new(24.0, 4.0).unwrap();
        let samples = [
            Sample::new("simulated", (0..2000).map(|_| sim.sample(&mut rng)).collect()),
            Sample::new("NGSIM", (0..1500).map(|_| real.sample(&mut rng)).collect()),
        ];
        let fig = Figure::new("Speed distribution", "speed (m/s)", "density");
        histogram_plot(&path, &fig, &samples, &HistogramOptions::default()).unwrap();
        let svg = read_svg(&path, "Speed distribution");
        assert!(svg.contains("simulated") && svg.contains("NGSIM"));
        // Filled bars (at most 30 per sample) plus legend swatches, plus the background rect.
        let rects = count(&svg, "<rect");
        assert!((40..=70).contains(&rects), "{rects} rects");
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn histogram_errors_and_degenerate_input() {
        let fig = Figure::new("h", "x", "y");
        let options = HistogramOptions::default();
        assert!(matches!(histogram_plot_svg(&fig, &[], &options), Err(PlotError::EmptyData(_))));
        let empty = [Sample::new("e", vec![])];
        assert!(matches!(histogram_plot_svg(&fig, &empty, &options), Err(PlotError::EmptyData(_))));
        let nan = [Sample::new("n", vec![f64::NAN])];
        assert!(matches!(histogram_plot_svg(&fig, &nan, &options), Err(PlotError::InvalidData(_))));
        let zero_bins = HistogramOptions { bins: 0, ..Default::default() };
        assert!(histogram_plot_svg(&fig, &[Sample::new("a", vec![1.0])], &zero_bins).is_err());
        // A constant sample still renders one visible bar.
        let constant = histogram_plot_svg(&fig, &[Sample::new("c", vec![3.0; 10])], &options).unwrap();
        assert!(!constant.contains("NaN"));
        with_unwritable_path("hist-bad", |bad| {
            assert!(matches!(
                histogram_plot(bad, &fig, &[Sample::new("a", vec![1.0, 2.0])], &options),
                Err(PlotError::Io { .. })
            ));
        });
    }
}
