//! Crowd futures: several agents per panel, each with its observed past (solid),
//! true future (dashed) and sampled futures (thin, transparent) in its own
//! colour, other agents' observed past in grey; equal aspect (metres on both
//! axes), several scenes in a grid.

use std::path::Path;

use plotters::prelude::*;

use super::{
    Figure, PANEL_TITLE_SIZE, PlotError, Rgb, Swatch, check_finite, drawing_error, format_tick, min_max, palette_color,
    render_svg, svg_file_fn, titled_panels,
};

/// One agent of a panel.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CrowdAgent {
    /// Observed positions `(x, y)`, oldest first.
    pub history: Vec<(f64, f64)>,
    /// True future positions.
    pub truth: Vec<(f64, f64)>,
    /// Sampled futures, each a polyline starting after the last observed position.
    pub samples: Vec<Vec<(f64, f64)>>,
}

/// One scene (panel) of the grid.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CrowdPanel {
    /// Panel title.
    pub title: String,
    /// The predicted agents, coloured by index.
    pub agents: Vec<CrowdAgent>,
    /// Other agents' observed positions (context), drawn grey.
    pub context: Vec<Vec<(f64, f64)>>,
}

const LINE_WIDTH: u32 = 2;

fn flat(points: &[(f64, f64)]) -> impl Iterator<Item = f64> + '_ {
    points.iter().flat_map(|&(x, y)| [x, y])
}

impl CrowdPanel {
    fn validate(&self, index: usize) -> Result<(), PlotError> {
        for (a, agent) in self.agents.iter().enumerate() {
            let what = format!("panel {index} agent {a}");
            check_finite(flat(&agent.history).chain(flat(&agent.truth)), &what)?;
            for s in &agent.samples {
                check_finite(flat(s), &what)?;
            }
        }
        for c in &self.context {
            check_finite(flat(c), &format!("panel {index} context"))?;
        }
        if self.agents.iter().all(|a| a.history.is_empty() && a.truth.is_empty()) {
            return Err(PlotError::EmptyData(format!("panel {index} has no agent to draw")));
        }
        Ok(())
    }

    fn points(&self) -> impl Iterator<Item = &(f64, f64)> {
        self.agents
            .iter()
            .flat_map(|a| a.history.iter().chain(&a.truth).chain(a.samples.iter().flatten()))
            .chain(self.context.iter().flatten())
    }
}

svg_file_fn! {
    /// Draws the panels in a grid of `columns` into an SVG file at `path`.
    crowd_futures => crowd_futures_svg(&[CrowdPanel], usize)
}

/// [`crowd_futures`] returning the SVG text.
pub fn crowd_futures_svg(figure: &Figure, panels: &[CrowdPanel], columns: usize) -> Result<String, PlotError> {
    figure.check_size()?;
    if panels.is_empty() {
        return Err(PlotError::EmptyData("crowd figure has no panels".into()));
    }
    if columns == 0 {
        return Err(PlotError::InvalidData("columns must be > 0".into()));
    }
    for (i, p) in panels.iter().enumerate() {
        p.validate(i)?;
    }
    let columns = columns.min(panels.len());
    let rows = panels.len().div_ceil(columns);
    render_svg(figure, |root| {
        let grey = ShapeStyle::from(Rgb(150, 150, 150).plotters()).stroke_width(LINE_WIDTH);
        let entries = vec![
            (
                "observed".to_string(),
                Swatch::Line { style: ShapeStyle::from(BLACK).stroke_width(LINE_WIDTH), dashed: false },
            ),
            (
                "true future".to_string(),
                Swatch::Line { style: ShapeStyle::from(BLACK).stroke_width(LINE_WIDTH), dashed: true },
            ),
            (
                "sampled futures".to_string(),
                Swatch::Line { style: ShapeStyle::from(BLACK.mix(0.3)).stroke_width(1), dashed: false },
            ),
            ("others (observed)".to_string(), Swatch::Line { style: grey, dashed: false }),
        ];
        let areas = titled_panels(root, figure, &entries, (rows, columns))?;
        for (i, (panel, area)) in panels.iter().zip(&areas).enumerate() {
            draw_panel(area, figure, panel, i + columns >= panels.len(), i % columns == 0)?;
        }
        Ok(())
    })
}

fn draw_panel(
    area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    figure: &Figure,
    panel: &CrowdPanel,
    bottom_row: bool,
    left_column: bool,
) -> Result<(), PlotError> {
    let empty = || PlotError::EmptyData(format!("panel {:?} is empty", panel.title));
    let (x_lo, x_hi) = min_max(panel.points().map(|p| p.0)).ok_or_else(empty)?;
    let (y_lo, y_hi) = min_max(panel.points().map(|p| p.1)).ok_or_else(empty)?;
    // Equal aspect: widen the axis whose metres per pixel are smaller.
    let (w, h) = area.dim_in_pixel();
    let (pw, ph) = ((w as f64 - 70.0).max(10.0), (h as f64 - 70.0).max(10.0));
    let span = ((x_hi - x_lo) / pw).max((y_hi - y_lo) / ph).max(1e-3) * 1.1;
    let (cx, cy) = (0.5 * (x_lo + x_hi), 0.5 * (y_lo + y_hi));
    let (x_range, y_range) =
        ((cx - 0.5 * span * pw)..(cx + 0.5 * span * pw), (cy - 0.5 * span * ph)..(cy + 0.5 * span * ph));
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, (super::FONT, PANEL_TITLE_SIZE))
        .margin(8)
        .x_label_area_size(if bottom_row { 42 } else { 26 })
        .y_label_area_size(if left_column { 52 } else { 40 })
        .build_cartesian_2d(x_range, y_range)
        .map_err(drawing_error)?;
    let mut mesh = chart.configure_mesh();
    super::style_mesh!(mesh)
        .x_labels(6)
        .y_labels(6)
        .x_label_formatter(&|v| format_tick(*v))
        .y_label_formatter(&|v| format_tick(*v));
    if bottom_row {
        mesh.x_desc(figure.x_label.as_str());
    }
    if left_column {
        mesh.y_desc(figure.y_label.as_str());
    }
    mesh.draw().map_err(drawing_error)?;
    let grey = ShapeStyle::from(Rgb(150, 150, 150).plotters()).stroke_width(LINE_WIDTH);
    for c in panel.context.iter().filter(|c| !c.is_empty()) {
        chart.draw_series(LineSeries::new(c.iter().copied(), grey)).map_err(drawing_error)?;
    }
    for (a, agent) in panel.agents.iter().enumerate() {
        let colour = palette_color(a);
        let thin = ShapeStyle::from(colour.alpha(0.25)).stroke_width(1);
        let start = agent.history.last().copied();
        for s in agent.samples.iter().filter(|s| !s.is_empty()) {
            let line = start.into_iter().chain(s.iter().copied());
            chart.draw_series(LineSeries::new(line, thin)).map_err(drawing_error)?;
        }
        let bold = ShapeStyle::from(colour.plotters()).stroke_width(LINE_WIDTH);
        chart.draw_series(LineSeries::new(agent.history.iter().copied(), bold)).map_err(drawing_error)?;
        if let Some(last) = start {
            chart.draw_series(std::iter::once(Circle::new(last, 3, bold.filled()))).map_err(drawing_error)?;
        }
        if !agent.truth.is_empty() {
            let line = start.into_iter().chain(agent.truth.iter().copied());
            chart.draw_series(DashedLineSeries::new(line, 7, 4, bold)).map_err(drawing_error)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{count, keep_svg_for_gallery};
    use super::*;

    fn panel() -> CrowdPanel {
        let agent = |y: f64| CrowdAgent {
            history: (0..8).map(|t| (0.4 * t as f64, y)).collect(),
            truth: (8..20).map(|t| (0.4 * t as f64, y + 0.02 * (t - 7) as f64)).collect(),
            samples: (0..3).map(|k| (8..20).map(|t| (0.4 * t as f64, y + 0.05 * k as f64)).collect()).collect(),
        };
        CrowdPanel {
            title: "window 1".into(),
            agents: vec![agent(0.0), agent(1.0)],
            context: vec![vec![(2.0, 3.0), (2.0, 2.6)]],
        }
    }

    #[test]
    fn draws_every_agent_and_refuses_bad_data() {
        let figure = Figure::new("crowd", "x (m)", "y (m)").with_size(900, 450);
        let svg = crowd_futures_svg(&figure, &[panel(), panel()], 2).unwrap();
        keep_svg_for_gallery("crowd_futures", &svg);
        // 2 panels x (2 agents x (3 samples + history + truth) + 1 context) polylines.
        assert!(count(&svg, "<polyline") >= 2 * (2 * 5 + 1), "{}", count(&svg, "<polyline"));
        let mut bad = panel();
        bad.agents[0].truth[0].0 = f64::NAN;
        assert!(matches!(crowd_futures_svg(&figure, &[bad], 1), Err(PlotError::InvalidData(_))));
        assert!(matches!(crowd_futures_svg(&figure, &[], 1), Err(PlotError::EmptyData(_))));
        let empty = CrowdPanel { title: "e".into(), agents: vec![CrowdAgent::default()], context: Vec::new() };
        assert!(matches!(crowd_futures_svg(&figure, &[empty], 1), Err(PlotError::EmptyData(_))));
    }
}
