//! Violin plots comparing two distributions per time step (Fig. 2a/b: predicted vs true
//! distribution of x or y over the prediction horizon).
//!
//! Each violin outline is a 1-D Gaussian KDE (Scott's rule) evaluated on a grid that extends
//! [`CUT_BANDWIDTHS`] bandwidths beyond the data. Within a step both halves share one width
//! scale, so their widths compare honestly; across steps each step is scaled to the same
//! maximum width (early prediction steps are much narrower than late ones, and a shared scale
//! would make the late ones invisible).

use std::path::Path;

use plotters::prelude::*;

use super::{
    Figure, LegendPosition, PlotError, Rgb, check_finite, draw_legend, drawing_error, format_tick, min_max,
    padded_range, palette_color, render_svg, single_chart, style_mesh, svg_file_fn,
};
use gantrack_core::stats::{BandwidthRule, GaussianKde, quantile};

/// How far the outline extends beyond the data, in bandwidths (seaborn uses 2; 1 keeps
/// positive quantities such as populations from visibly leaking below zero).
pub const CUT_BANDWIDTHS: f64 = 1.0;

/// Number of grid points along each violin outline.
const OUTLINE_POINTS: usize = 64;

/// Largest half-width of a violin, in category units (1 = distance between steps).
const MAX_HALF_WIDTH: f64 = 0.42;

/// Most x tick labels shown; with more steps only every k-th step is labelled.
const MAX_X_LABELS: usize = 15;

/// One x category (time step) with the two samples compared there.
#[derive(Debug, Clone, PartialEq)]
pub struct ViolinStep {
    /// Tick label of the step (e.g. "0.5 s" or "t=5").
    pub label: String,
    /// Sample drawn on the left (e.g. predicted); may be empty.
    pub left: Vec<f64>,
    /// Sample drawn on the right (e.g. ground truth); may be empty.
    pub right: Vec<f64>,
}

/// How the two distributions of a step are placed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ViolinLayout {
    /// One violin per step: left half one distribution, right half the other (mirrored).
    #[default]
    Split,
    /// Two full violins per step, next to each other.
    SideBySide,
}

/// Options of [`violin_plot`].
#[derive(Debug, Clone, PartialEq)]
pub struct ViolinOptions {
    /// Legend name of the left distributions.
    pub left_name: String,
    /// Legend name of the right distributions.
    pub right_name: String,
    /// Colour of the left distributions.
    pub left_color: Rgb,
    /// Colour of the right distributions.
    pub right_color: Rgb,
    /// Split (mirrored halves) or side-by-side violins.
    pub layout: ViolinLayout,
    /// Fill opacity of the violin bodies.
    pub fill_opacity: f64,
    /// Legend placement (upper left by default: violins usually widen to the right).
    pub legend: LegendPosition,
}

impl Default for ViolinOptions {
    fn default() -> Self {
        Self {
            left_name: "predicted".into(),
            right_name: "ground truth".into(),
            left_color: palette_color(0),
            right_color: palette_color(1),
            layout: ViolinLayout::Split,
            fill_opacity: 0.45,
            legend: LegendPosition::UpperLeft,
        }
    }
}

/// KDE outline of one sample: grid values, densities, and the quartiles to mark.
struct Outline {
    ys: Vec<f64>,
    densities: Vec<f64>,
    quartiles: [f64; 3],
}

impl Outline {
    /// Fits the KDE; `floor` is the smallest bandwidth (for zero-variance samples).
    fn fit(sample: &[f64], floor: f64) -> Result<Option<Self>, PlotError> {
        if sample.is_empty() {
            return Ok(None);
        }
        let kde = GaussianKde::fit_with_floor(sample, 1, BandwidthRule::Scott, floor)
            .map_err(|e| PlotError::InvalidData(e.to_string()))?;
        let h = kde.bandwidth()[0];
        let mut sorted = sample.to_vec();
        sorted.sort_by(f64::total_cmp);
        let (lo, hi) = (sorted[0] - CUT_BANDWIDTHS * h, sorted[sorted.len() - 1] + CUT_BANDWIDTHS * h);
        let ys: Vec<f64> =
            (0..OUTLINE_POINTS).map(|i| lo + (hi - lo) * i as f64 / (OUTLINE_POINTS - 1) as f64).collect();
        let densities = ys
            .iter()
            .map(|y| kde.log_density(&[*y]).map(f64::exp))
            .collect::<Result<Vec<f64>, _>>()
            .map_err(|e| PlotError::InvalidData(e.to_string()))?;
        let q = |p| quantile(&sorted, p).map_err(|e| PlotError::InvalidData(e.to_string()));
        Ok(Some(Self { ys, densities, quartiles: [q(0.25)?, q(0.5)?, q(0.75)?] }))
    }

    fn max_density(&self) -> f64 {
        self.densities.iter().copied().fold(0.0, f64::max)
    }

    /// Density at `y` by linear interpolation on the grid (0 outside).
    fn density_at(&self, y: f64) -> f64 {
        let n = self.ys.len();
        if y < self.ys[0] || y > self.ys[n - 1] {
            return 0.0;
        }
        let step = (self.ys[n - 1] - self.ys[0]) / (n - 1) as f64;
        if step <= 0.0 {
            return self.densities[0];
        }
        let pos = (y - self.ys[0]) / step;
        let i = (pos.floor() as usize).min(n - 2);
        let frac = pos - i as f64;
        self.densities[i] * (1.0 - frac) + self.densities[i + 1] * frac
    }

    fn y_extent(&self) -> (f64, f64) {
        (self.ys[0], self.ys[self.ys.len() - 1])
    }
}

svg_file_fn! {
    /// Draws split or side-by-side violins per step into an SVG file at `path`.
    ///
    /// Steps may have an empty side (only the other half is drawn). Errors if there are no steps,
    /// all samples are empty, a value is non-finite, or on I/O failure.
    violin_plot => violin_plot_svg(&[ViolinStep], &ViolinOptions)
}

/// [`violin_plot`] returning the SVG text instead of writing a file.
pub fn violin_plot_svg(figure: &Figure, steps: &[ViolinStep], options: &ViolinOptions) -> Result<String, PlotError> {
    figure.check_size()?;
    if !(0.0..=1.0).contains(&options.fill_opacity) {
        return Err(PlotError::InvalidData(format!("fill opacity {} outside [0, 1]", options.fill_opacity)));
    }
    for (i, step) in steps.iter().enumerate() {
        check_finite(step.left.iter().copied(), &format!("step {i} left sample"))?;
        check_finite(step.right.iter().copied(), &format!("step {i} right sample"))?;
    }
    let (data_lo, data_hi) = min_max(steps.iter().flat_map(|s| s.left.iter().chain(&s.right).copied()))
        .ok_or_else(|| PlotError::EmptyData("violin plot has no values".into()))?;
    // Bandwidth floor relative to the plotted range: a constant sample becomes a thin visible
    // blob instead of a zero-width spike (or a NaN from a zero bandwidth).
    let floor = ((data_hi - data_lo) * 0.005).max(1e-9 * data_lo.abs().max(1.0));
    let outlines = steps
        .iter()
        .map(|s| Ok((Outline::fit(&s.left, floor)?, Outline::fit(&s.right, floor)?)))
        .collect::<Result<Vec<_>, PlotError>>()?;
    let (y_lo, y_hi) = min_max(outlines.iter().flat_map(|(l, r)| [l, r]).flatten().flat_map(|o| {
        let (a, b) = o.y_extent();
        [a, b]
    }))
    .unwrap_or((data_lo, data_hi));
    let (y_lo, y_hi) = padded_range(y_lo, y_hi, 0.03)?;
    let n = steps.len();

    render_svg(figure, |root| {
        let mut chart = single_chart(root, figure, -0.5..(n as f64 - 0.5), y_lo..y_hi)?;
        // Ticks land on integers when at most n are requested (plotters picks step 1), and the
        // formatter maps integer positions to step labels.
        let label_step = n.div_ceil(MAX_X_LABELS).max(1);
        let x_label_of = |v: &f64| {
            let i = v.round();
            if (v - i).abs() > 1e-6 || i < 0.0 || i as usize >= n || !(i as usize).is_multiple_of(label_step) {
                String::new()
            } else {
                steps[i as usize].label.clone()
            }
        };
        style_mesh!(chart.configure_mesh())
            .disable_x_mesh()
            .x_desc(figure.x_label.as_str())
            .y_desc(figure.y_label.as_str())
            .x_labels(n)
            .y_labels(7)
            .x_label_formatter(&x_label_of)
            .y_label_formatter(&|v| format_tick(*v))
            .draw()
            .map_err(drawing_error)?;

        let left_style = Side::new(options.left_color, options.fill_opacity);
        let right_style = Side::new(options.right_color, options.fill_opacity);
        let mut legend_done = [false, false];
        for (i, (left, right)) in outlines.iter().enumerate() {
            let centre = i as f64;
            let peak = [left, right].into_iter().flatten().map(Outline::max_density).fold(0.0, f64::max);
            if peak <= 0.0 {
                continue;
            }
            let (left_anchor, right_anchor, scale) = match options.layout {
                // Halves meet at the step centre and grow outwards.
                ViolinLayout::Split => ((centre, -1.0), (centre, 1.0), MAX_HALF_WIDTH / peak),
                // Two full violins at +-0.22; each half may be at most 0.2 wide.
                ViolinLayout::SideBySide => ((centre - 0.22, 0.0), (centre + 0.22, 0.0), 0.2 / peak),
            };
            for (side_index, (outline, anchor, style, name)) in [
                (left, left_anchor, &left_style, &options.left_name),
                (right, right_anchor, &right_style, &options.right_name),
            ]
            .into_iter()
            .enumerate()
            {
                let Some(outline) = outline else { continue };
                let drawn = draw_violin(&mut chart, outline, anchor, scale, style)?;
                if !legend_done[side_index] && !name.is_empty() {
                    let (fill, line) = (style.fill, style.line);
                    drawn.label(name.as_str()).legend(move |(x, y)| {
                        EmptyElement::at((x, y))
                            + Rectangle::new([(0, -6), (18, 6)], fill)
                            + Rectangle::new([(0, -6), (18, 6)], line)
                    });
                    legend_done[side_index] = true;
                }
            }
        }
        if let Some(position) = options.legend.plotters().filter(|_| legend_done.contains(&true)) {
            draw_legend!(chart, position)?;
        }
        Ok(())
    })
}

/// Fill and outline styles of one side.
struct Side {
    fill: ShapeStyle,
    line: ShapeStyle,
    mark: ShapeStyle,
}

impl Side {
    fn new(color: Rgb, opacity: f64) -> Self {
        Self {
            fill: color.alpha(opacity).filled(),
            line: ShapeStyle::from(color.plotters()).stroke_width(1),
            mark: ShapeStyle::from(BLACK.mix(0.8)).stroke_width(2),
        }
    }
}

type ViolinChart<'a, 'b> = ChartContext<
    'a,
    SVGBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// Draws one violin (or half violin) and its quartile marks; returns the body's series
/// annotation for the legend.
///
/// `anchor = (x, direction)`: direction `-1` draws a left half from `x`, `+1` a right half,
/// `0` a full symmetric violin centred at `x`.
fn draw_violin<'c, 'a, 'b>(
    chart: &'c mut ViolinChart<'a, 'b>,
    outline: &Outline,
    anchor: (f64, f64),
    scale: f64,
    style: &Side,
) -> Result<&'c mut plotters::chart::SeriesAnno<'a, SVGBackend<'b>>, PlotError> {
    let (x, direction) = anchor;
    let width = |d: f64| d * scale;
    // Outer edge bottom to top, then back down: the mirrored edge for a full violin, the
    // centre line for a half.
    let edge = |sign: f64| outline.ys.iter().zip(&outline.densities).map(move |(y, d)| (x + sign * width(*d), *y));
    let outer_sign = if direction == 0.0 { 1.0 } else { direction };
    let mut polygon: Vec<(f64, f64)> = edge(outer_sign).collect();
    if direction == 0.0 {
        let mirrored: Vec<(f64, f64)> = edge(-1.0).collect();
        polygon.extend(mirrored.into_iter().rev());
    } else {
        polygon.push((x, outline.ys[outline.ys.len() - 1]));
        polygon.push((x, outline.ys[0]));
    }
    let mut closed = polygon.clone();
    closed.push(polygon[0]);

    // Quartile marks span the body at their height: median bold, quartiles thin.
    let marks: Vec<PathElement<(f64, f64)>> = outline
        .quartiles
        .iter()
        .enumerate()
        .map(|(k, &q)| {
            let w = width(outline.density_at(q));
            let (a, b) = if direction == 0.0 { (x - w, x + w) } else { (x, x + direction * w) };
            let mark = if k == 1 { style.mark } else { style.line.stroke_width(1) };
            PathElement::new(vec![(a, q), (b, q)], mark)
        })
        .collect();

    // Fill first so that the outline and quartile marks stay crisp on top of it.
    chart.draw_series(std::iter::once(Polygon::new(polygon, style.fill))).map_err(drawing_error)?;
    chart.draw_series(std::iter::once(PathElement::new(closed, style.line))).map_err(drawing_error)?;
    chart.draw_series(marks).map_err(drawing_error)
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{count, keep_svg_for_gallery, read_svg, temp_dir, texts, with_unwritable_path};
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    /// Steps whose spread grows over time; the right side is bimodal from step 5 on.
    fn steps(n: usize, seed: u64) -> Vec<ViolinStep> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..n)
            .map(|t| {
                let sd = 0.05 + 0.08 * t as f64;
                let normal = Normal::new(2.0 + 0.1 * t as f64, sd).unwrap();
                let left = (0..200).map(|_| normal.sample(&mut rng)).collect();
                let right = (0..200)
                    .map(|_| {
                        let mode = if t >= 5 && rng.random_bool(0.5) { 1.0 } else { 0.0 };
                        normal.sample(&mut rng) + mode
                    })
                    .collect();
                ViolinStep { label: format!("{:.1}", 0.1 * (t + 1) as f64), left, right }
            })
            .collect()
    }

    #[test]
    fn split_violins_render_two_bodies_per_step() {
        let dir = temp_dir("violin");
        let path = dir.join("fig2a.svg");
        let fig = Figure::new("Distribution of x over the horizon", "prediction time (s)", "x");
        violin_plot(&path, &fig, &steps(12, 1), &ViolinOptions::default()).unwrap();
        let svg = read_svg(&path, "Distribution of x over the horizon");
        // 12 steps x 2 halves filled bodies.
        assert_eq!(count(&svg, "<polygon"), 24);
        assert!(svg.contains("predicted") && svg.contains("ground truth"));
        // Step labels are drawn (first and last of 12, all labelled since 12 <= 15).
        let labels = texts(&svg);
        let expected: Vec<String> = (1..=12).map(|t| format!("{:.1}", 0.1 * t as f64)).collect();
        assert!(expected.iter().all(|l| labels.contains(l)), "missing step labels: {labels:?}");
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn side_by_side_and_degenerate_steps() {
        let mut data = steps(25, 2);
        // A constant sample and an empty side must not break the plot.
        data[0].left = vec![2.0; 50];
        data[1].right.clear();
        let options = ViolinOptions { layout: ViolinLayout::SideBySide, ..Default::default() };
        let fig = Figure::new("side by side", "step", "y");
        let svg = violin_plot_svg(&fig, &data, &options).unwrap();
        keep_svg_for_gallery("violin-side-by-side.svg", &svg);
        assert_eq!(count(&svg, "<polygon"), 49);
        assert!(!svg.contains("NaN"));
        // 25 steps > 15 labels: every second step labelled.
        let labels = texts(&svg);
        let has = |l: &str| labels.iter().any(|t| t == l);
        assert!(has("0.1") && !has("0.2") && has("0.3") && has("2.5") && !has("2.4"), "{labels:?}");
    }

    #[test]
    fn violin_errors() {
        let fig = Figure::new("v", "x", "y");
        let options = ViolinOptions::default();
        assert!(matches!(violin_plot_svg(&fig, &[], &options), Err(PlotError::EmptyData(_))));
        let empty = [ViolinStep { label: "a".into(), left: vec![], right: vec![] }];
        assert!(matches!(violin_plot_svg(&fig, &empty, &options), Err(PlotError::EmptyData(_))));
        let nan = [ViolinStep { label: "a".into(), left: vec![1.0, f64::NAN], right: vec![] }];
        assert!(matches!(violin_plot_svg(&fig, &nan, &options), Err(PlotError::InvalidData(_))));
        with_unwritable_path("violin-bad", |bad| {
            assert!(matches!(violin_plot(bad, &fig, &steps(3, 3), &options), Err(PlotError::Io { .. })));
        });
    }
}
