//! Drawing a figure with plotters, generic over the backend (SVG and PNG).

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::layout::{fmt_tick, legend_size, padded_range, place_legend, plot_size};
use super::model::{JFigure, JPoint, LineFigure};
use super::{BAND_ALPHA, FONT, J_X_LABEL_AREA, MARGIN, X_LABEL_AREA, Y_LABEL_AREA};

/// Result of a drawing call on backend `DB`.
pub(super) type DrawResult<DB> =
    Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// A chart with `f64` axes on backend `DB`.
type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Light and bold grid lines of every chart.
const LIGHT_GRID: RGBColor = RGBColor(240, 240, 240);
const BOLD_GRID: RGBColor = RGBColor(215, 215, 215);

/// Draws a [`LineFigure`].
pub(super) fn draw_lines<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    fig: &LineFigure,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let samples = line_samples(fig);
    let Some(mut y) = padded_range(samples.iter().flat_map(|s| [s.1, s.2])) else {
        return root.present();
    };
    let x = fig.x;
    let labels = fig
        .lines
        .iter()
        .map(|l| l.label.as_str())
        .chain(fig.notes.iter().map(|n| n.text.as_str()));
    let (lw, lh) = legend_size(labels);
    let (pw, ph) = plot_size(X_LABEL_AREA);
    let legend_pos = place_legend(&samples, x, &mut y, (lw / pw, lh / ph));

    let y_span = y.1 - y.0;
    let mut chart = ChartBuilder::on(root)
        .caption(&fig.title, (FONT, 18))
        .margin(MARGIN)
        .x_label_area_size(X_LABEL_AREA)
        .y_label_area_size(Y_LABEL_AREA)
        .build_cartesian_2d(x.0..x.1, y.0..y.1)?;
    chart
        .configure_mesh()
        .x_desc(fig.x_desc.as_str())
        .y_desc(fig.y_desc.as_str())
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 15))
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| fmt_tick(*v, y_span))
        .light_line_style(LIGHT_GRID)
        .bold_line_style(BOLD_GRID)
        .draw()?;
    draw_bands(&mut chart, fig)?;
    draw_curves(&mut chart, fig)?;
    draw_legend(&mut chart, legend_pos)?;
    root.present()
}

/// The vertical extent `(x, lo, hi)` of every line's data: its band, or its points.
fn line_samples(fig: &LineFigure) -> Vec<(f64, f64, f64)> {
    fig.lines
        .iter()
        .flat_map(|l| {
            let own: Box<dyn Iterator<Item = (f64, f64, f64)>> = match &l.band {
                Some(band) => Box::new(band.iter().copied()),
                None => Box::new(l.points.iter().map(|&(x, y)| (x, y, y))),
            };
            own
        })
        .filter(|s| s.1.is_finite() && s.2.is_finite())
        .collect()
}

/// The ±1 std bands, under every line.
fn draw_bands<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    fig: &LineFigure,
) -> DrawResult<DB> {
    for line in &fig.lines {
        if let Some(band) = &line.band {
            let mut outline: Vec<(f64, f64)> = band.iter().map(|&(x, _, hi)| (x, hi)).collect();
            outline.extend(band.iter().rev().map(|&(x, lo, _)| (x, lo)));
            chart.draw_series(std::iter::once(Polygon::new(
                outline,
                line.color.mix(BAND_ALPHA).filled(),
            )))?;
        }
    }
    Ok(())
}

/// The lines with their legend entries, then the notes (legend entries without data).
fn draw_curves<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    fig: &LineFigure,
) -> DrawResult<DB> {
    for line in &fig.lines {
        let style = line.color.stroke_width(line.width);
        let band = line
            .band
            .is_some()
            .then(|| line.color.mix(BAND_ALPHA).filled());
        chart
            .draw_series(LineSeries::new(line.points.iter().copied(), style))?
            .label(line.label.as_str())
            .legend(move |(lx, ly)| {
                let swatch = match band {
                    Some(fill) => Rectangle::new([(0, -6), (22, 6)], fill),
                    None => Rectangle::new([(0, 0), (0, 0)], TRANSPARENT.filled()),
                };
                EmptyElement::at((lx, ly)) + swatch + PathElement::new(vec![(0, 0), (22, 0)], style)
            });
    }
    if fig.markers {
        for line in &fig.lines {
            let dot = line.color.filled();
            chart.draw_series(
                line.points
                    .iter()
                    .map(|&p| Circle::new(p, 3 + line.width, dot)),
            )?;
        }
    }
    for note in &fig.notes {
        let swatch = note.swatch;
        chart
            .draw_series(std::iter::empty::<PathElement<(f64, f64)>>())?
            .label(note.text.as_str())
            .legend(move |(lx, ly)| {
                let rect = match swatch {
                    Some(fill) => Rectangle::new([(0, -6), (22, 6)], fill.filled()),
                    None => Rectangle::new([(0, 0), (0, 0)], TRANSPARENT.filled()),
                };
                EmptyElement::at((lx, ly)) + rect
            });
    }
    Ok(())
}

/// The legend box of every figure, at `pos`.
fn draw_legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    pos: SeriesLabelPosition,
) -> DrawResult<DB> {
    chart
        .configure_series_labels()
        .position(pos)
        .margin(12)
        .legend_area_size(30)
        .background_style(WHITE.filled())
        .border_style(BLACK.stroke_width(1))
        .label_font((FONT, 13))
        .draw()
}

/// Draws a [`JFigure`].
pub(super) fn draw_j<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    fig: &JFigure,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let n = fig.points.len();
    let x = (-0.5, n as f64 - 0.5);
    let samples = j_samples(fig);
    let Some(mut y) = padded_range(samples.iter().flat_map(|s| [s.1, s.2])) else {
        return root.present();
    };
    // Room for the annotations above the error bars.
    if fig.points.iter().any(|p| p.note.is_some()) {
        y.1 += 0.06 * (y.1 - y.0);
    }
    let labels = fig
        .groups
        .iter()
        .map(|g| g.legend.as_str())
        .chain(fig.references.iter().map(|r| r.label.as_str()));
    let (lw, lh) = legend_size(labels);
    let (pw, ph) = plot_size(J_X_LABEL_AREA);
    let legend_pos = place_legend(&samples, x, &mut y, (lw / pw, lh / ph));

    let y_span = y.1 - y.0;
    let mut chart = ChartBuilder::on(root)
        .caption(&fig.title, (FONT, 18))
        .margin(MARGIN)
        .x_label_area_size(J_X_LABEL_AREA)
        .y_label_area_size(Y_LABEL_AREA)
        .build_cartesian_2d(x.0..x.1, y.0..y.1)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(0)
        .x_desc("critic preset / algorithm (net = networked, cen = centralized)")
        .y_desc("final J(θ) (long-run averaged reward)")
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 15))
        .y_label_formatter(&|v| fmt_tick(*v, y_span))
        .light_line_style(LIGHT_GRID)
        .bold_line_style(BOLD_GRID)
        .draw()?;
    draw_separators(&mut chart, fig, y)?;
    draw_references(&mut chart, fig, x)?;
    draw_groups(&mut chart, fig)?;
    draw_annotations(&mut chart, fig, y)?;
    draw_legend(&mut chart, legend_pos)?;
    draw_category_labels(root, &chart, fig, y.0)?;
    root.present()
}

/// The vertical extent of every finite point's error bar, and the reference values.
fn j_samples(fig: &JFigure) -> Vec<(f64, f64, f64)> {
    let n = fig.points.len();
    let mut samples: Vec<(f64, f64, f64)> = fig
        .points
        .iter()
        .enumerate()
        .filter(|(_, p)| p.mean.is_finite())
        .map(|(i, p)| (i as f64, p.mean - p.std, p.mean + p.std))
        .collect();
    for r in &fig.references {
        samples.extend((0..n).map(|i| (i as f64, r.value, r.value)));
    }
    samples
}

/// Dashed separators between the preset groups.
fn draw_separators<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    fig: &JFigure,
    y: (f64, f64),
) -> DrawResult<DB> {
    let separator = RGBColor(150, 150, 150).stroke_width(1);
    for i in 1..fig.points.len() {
        if fig.points[i].group != fig.points[i - 1].group {
            let sx = i as f64 - 0.5;
            chart.draw_series(DashedLineSeries::new(
                vec![(sx, y.0), (sx, y.1)],
                4,
                4,
                separator,
            ))?;
        }
    }
    Ok(())
}

/// The horizontal reference lines with their legend entries.
fn draw_references<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    fig: &JFigure,
    x: (f64, f64),
) -> DrawResult<DB> {
    for r in &fig.references {
        let style = r.color.stroke_width(2);
        chart
            .draw_series(DashedLineSeries::new(
                vec![(x.0, r.value), (x.1, r.value)],
                9,
                6,
                style,
            ))?
            .label(r.label.as_str())
            .legend(move |(lx, ly)| {
                EmptyElement::at((lx, ly))
                    + PathElement::new(vec![(0, 0), (8, 0)], style)
                    + PathElement::new(vec![(14, 0), (22, 0)], style)
            });
    }
    Ok(())
}

/// Every group's points with their ±1 std error bars and its legend entry.
fn draw_groups<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    fig: &JFigure,
) -> DrawResult<DB> {
    for (g, group) in fig.groups.iter().enumerate() {
        let color = group.color;
        let mine: Vec<(f64, &JPoint)> = fig
            .points
            .iter()
            .enumerate()
            .filter(|(_, p)| p.group == g && p.mean.is_finite())
            .map(|(i, p)| (i as f64, p))
            .collect();
        let bar = color.stroke_width(2);
        let mut bars = Vec::new();
        for &(px, p) in &mine {
            if p.std > 0.0 {
                let (lo, hi) = (p.mean - p.std, p.mean + p.std);
                bars.push(PathElement::new(vec![(px, lo), (px, hi)], bar));
                for end in [lo, hi] {
                    bars.push(PathElement::new(
                        vec![(px - 0.12, end), (px + 0.12, end)],
                        bar,
                    ));
                }
            }
        }
        chart.draw_series(bars)?;
        chart
            .draw_series(
                mine.iter()
                    .map(|&(px, p)| Circle::new((px, p.mean), 5, color.filled())),
            )?
            .label(group.legend.as_str())
            .legend(move |(lx, ly)| {
                EmptyElement::at((lx, ly))
                    + PathElement::new(vec![(11, -7), (11, 7)], bar)
                    + Circle::new((11, 0), 5, color.filled())
            });
    }
    Ok(())
}

/// Annotations (diverged seeds) above the bars, or mid-plot for empty categories.
fn draw_annotations<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    fig: &JFigure,
    y: (f64, f64),
) -> DrawResult<DB> {
    let note_style = TextStyle::from((FONT, 12).into_font())
        .color(&RGBColor(180, 30, 30))
        .pos(Pos::new(HPos::Center, VPos::Bottom));
    chart.draw_series(fig.points.iter().enumerate().filter_map(|(i, p)| {
        let text = p.note.clone()?;
        let at = if p.mean.is_finite() {
            p.mean + p.std
        } else {
            0.5 * (y.0 + y.1)
        };
        Some(EmptyElement::at((i as f64, at)) + Text::new(text, (0, -9), note_style.clone()))
    }))?;
    Ok(())
}

/// Category labels and preset names under the axis, in canvas pixels.
fn draw_category_labels<'a, DB: DrawingBackend + 'a>(
    root: &DrawingArea<DB, Shift>,
    chart: &Chart<'a, DB>,
    fig: &JFigure,
    y0: f64,
) -> DrawResult<DB> {
    let base = root.get_base_pixel();
    let tick_style = TextStyle::from((FONT, 13).into_font())
        .color(&BLACK)
        .pos(Pos::new(HPos::Center, VPos::Top));
    for (i, p) in fig.points.iter().enumerate() {
        let (px, py) = chart.backend_coord(&(i as f64, y0));
        root.draw(&Text::new(
            p.label.clone(),
            (px - base.0, py - base.1 + 6),
            tick_style.clone(),
        ))?;
    }
    let n = fig.points.len();
    for (g, group) in fig.groups.iter().enumerate() {
        let members: Vec<usize> = (0..n).filter(|&i| fig.points[i].group == g).collect();
        let (Some(&first), Some(&last)) = (members.first(), members.last()) else {
            continue;
        };
        let (px, py) = chart.backend_coord(&(0.5 * (first as f64 + last as f64), y0));
        let style = TextStyle::from((FONT, 14).into_font())
            .color(&group.color)
            .pos(Pos::new(HPos::Center, VPos::Top));
        root.draw(&Text::new(
            group.name.clone(),
            (px - base.0, py - base.1 + 25),
            style,
        ))?;
    }
    Ok(())
}
