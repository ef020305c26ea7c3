//! The arithmetic of a figure's layout, apart from any drawing: axis ranges and tick
//! labels, the legend's size and corner, the plot area, and which learning step each
//! curve point stands for.

use plotters::chart::SeriesLabelPosition;

use super::{CAPTION_HEIGHT, MARGIN, SIZE, Y_LABEL_AREA};

/// Learning steps per curve point, as in the experiment runner.
pub(super) fn bucket(steps: u64, curve_points: usize) -> u64 {
    (steps / curve_points.max(1) as u64).max(1)
}

/// Learning step at which curve point `k` ends.
pub(super) fn step_of(k: usize, bucket: u64, steps: u64) -> f64 {
    ((k as u64 + 1).saturating_mul(bucket)).min(steps) as f64
}

/// Compact label of a value (legends).
pub(super) fn fmt_num(v: f64) -> String {
    fmt_tick(v, v.abs())
}

/// Compact tick label of `v` on an axis spanning `span`: as many decimals as the span
/// needs, scientific notation for very large or very small magnitudes, and exactly `0`
/// for values that are zero up to rounding.
pub(super) fn fmt_tick(v: f64, span: f64) -> String {
    let a = v.abs();
    if !v.is_finite() {
        return v.to_string();
    }
    if a == 0.0 || (span.is_finite() && span > 0.0 && a < 1e-9 * span) {
        return "0".to_owned();
    }
    if !(1e-3..1e5).contains(&a) {
        return format!("{v:.2e}");
    }
    let scale = if span.is_finite() && span > 0.0 {
        span
    } else {
        a
    };
    let decimals = (2.0 - (scale.log10()).floor()).clamp(0.0, 6.0) as usize;
    let s = format!("{v:.decimals$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_owned()
    } else {
        s
    };
    if s == "-0" { "0".to_owned() } else { s }
}

/// `[lo, hi]` covering the finite `values` with 5 % padding; `None` without finite values.
/// An all-equal set gets a small symmetric range around its value.
pub(super) fn padded_range(values: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values
        .into_iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        return None;
    }
    let span = hi - lo;
    if !span.is_finite() {
        return Some((lo, hi));
    }
    let min_span = 1e-9 * lo.abs().max(hi.abs());
    if span <= min_span {
        let pad = if lo == 0.0 { 1.0 } else { 0.05 * lo.abs() };
        return Some((lo - pad, hi + pad));
    }
    Some((lo - 0.05 * span, hi + 0.05 * span))
}

/// Approximate pixel size of a legend with `labels` (one line each).
pub(super) fn legend_size<'a>(labels: impl IntoIterator<Item = &'a str>) -> (f64, f64) {
    let (count, longest) = labels.into_iter().fold((0usize, 0usize), |(n, w), s| {
        (n + 1, w.max(s.chars().count()))
    });
    (longest as f64 * 7.4 + 52.0, count as f64 * 19.0 + 18.0)
}

/// Picks the legend corner that covers the fewest data; when every corner covers some,
/// raises `y.1` so the top of the plot is free and puts the legend there.
///
/// `samples` are `(x, lo, hi)` vertical extents of the data; `legend` is the legend size
/// as fractions of the plot size.
pub(super) fn place_legend(
    samples: &[(f64, f64, f64)],
    x: (f64, f64),
    y: &mut (f64, f64),
    legend: (f64, f64),
) -> SeriesLabelPosition {
    let (w, h) = (legend.0.min(1.0), legend.1.min(1.0));
    let count = |y: (f64, f64), right: bool, upper: bool| -> usize {
        let nx = |v: f64| (v - x.0) / (x.1 - x.0);
        let ny = |v: f64| (v - y.0) / (y.1 - y.0);
        let (x0, x1) = if right { (1.0 - w, 1.0) } else { (0.0, w) };
        let (y0, y1) = if upper { (1.0 - h, 1.0) } else { (0.0, h) };
        samples
            .iter()
            .filter(|&&(sx, lo, hi)| {
                let sx = nx(sx);
                sx >= x0 && sx <= x1 && ny(hi) >= y0 && ny(lo) <= y1
            })
            .count()
    };
    let corners = [
        (SeriesLabelPosition::UpperRight, true, true),
        (SeriesLabelPosition::LowerRight, true, false),
        (SeriesLabelPosition::UpperLeft, false, true),
        (SeriesLabelPosition::LowerLeft, false, false),
    ];
    let mut best = (SeriesLabelPosition::UpperRight, usize::MAX);
    for (pos, right, upper) in corners {
        let c = count(*y, right, upper);
        if c < best.1 {
            best = (pos, c);
        }
    }
    if best.1 == 0 || h >= 0.5 {
        return best.0;
    }
    // Make room above the data: its top must end below the legend.
    let top = samples
        .iter()
        .map(|s| s.2)
        .filter(|v| v.is_finite())
        .fold(f64::NEG_INFINITY, f64::max);
    if top.is_finite() && top > y.0 {
        let raised = y.0 + (top - y.0) / (1.0 - h) * 1.02;
        if raised.is_finite() && raised > y.1 {
            y.1 = raised;
        }
    }
    if count(*y, true, true) <= count(*y, false, true) {
        SeriesLabelPosition::UpperRight
    } else {
        SeriesLabelPosition::UpperLeft
    }
}

/// Approximate plot-area size in pixels (canvas minus margins, labels and caption).
pub(super) fn plot_size(x_label_area: u32) -> (f64, f64) {
    (
        f64::from(SIZE.0 - 2 * MARGIN - Y_LABEL_AREA),
        f64::from(SIZE.1 - 2 * MARGIN - x_label_area - CAPTION_HEIGHT),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padded_range_pads_five_percent_and_widens_a_flat_set() {
        assert_eq!(padded_range([0.0, 10.0]), Some((-0.5, 10.5)));
        // Non-finite values are ignored; none at all gives no range.
        assert_eq!(
            padded_range([f64::NAN, 1.0, 3.0, f64::INFINITY]),
            Some((0.9, 3.1))
        );
        assert_eq!(padded_range([f64::NAN]), None);
        assert_eq!(padded_range(std::iter::empty()), None);
        // All equal: 5 % of the value each side, or ±1 around zero.
        assert_eq!(padded_range([-2.0, -2.0]), Some((-2.1, -1.9)));
        assert_eq!(padded_range([0.0]), Some((-1.0, 1.0)));
    }

    #[test]
    fn ticks_use_as_many_decimals_as_the_span_needs() {
        assert_eq!(fmt_tick(-1.25, 1.0), "-1.25");
        assert_eq!(fmt_tick(-1.25, 100.0), "-1");
        assert_eq!(fmt_tick(0.1234, 0.01), "0.1234");
        // Trailing zeros go; a rounding residue of zero reads 0.
        assert_eq!(fmt_tick(2.5, 10.0), "2.5");
        assert_eq!(fmt_tick(1e-12, 1.0), "0");
        assert_eq!(fmt_tick(-0.001, 10.0), "0");
        // Very large or very small magnitudes in scientific notation.
        assert_eq!(fmt_tick(123456.0, 1000.0), "1.23e5");
        assert_eq!(fmt_tick(0.0004, 0.0), "4.00e-4");
        assert_eq!(fmt_tick(f64::NAN, 1.0), "NaN");
        assert_eq!(fmt_num(-0.6123), "-0.612");
    }

    #[test]
    fn the_legend_grows_with_its_longest_label_and_its_line_count() {
        let (w1, h1) = legend_size(["ab"]);
        let (w2, h2) = legend_size(["ab", "abcdef"]);
        assert!(w2 > w1 && h2 > h1);
        assert!((w2 - w1 - 4.0 * 7.4).abs() < 1e-9, "{w1} {w2}");
        assert!((h2 - h1 - 19.0).abs() < 1e-9, "{h1} {h2}");
        assert_eq!(legend_size(std::iter::empty()), (52.0, 18.0));
    }

    #[test]
    fn the_plot_area_is_the_canvas_minus_margins_labels_and_caption() {
        let (w, h) = plot_size(50);
        assert_eq!(w, f64::from(SIZE.0 - 2 * MARGIN - Y_LABEL_AREA));
        assert_eq!(h, f64::from(SIZE.1 - 2 * MARGIN - 50 - CAPTION_HEIGHT));
        assert!(plot_size(78).1 < h);
    }

    /// Samples `(x, lo, hi)` spread over the left half of `[0, 10]`, values in `y`.
    fn left_half(y: (f64, f64)) -> Vec<(f64, f64, f64)> {
        (0..=50).map(|k| (k as f64 / 10.0, y.0, y.1)).collect()
    }

    #[test]
    fn the_legend_goes_to_a_corner_free_of_data() {
        let x = (0.0, 10.0);
        // Data only on the left: the right corners are free, the upper one first.
        let mut y = (0.0, 1.0);
        let pos = place_legend(&left_half((0.0, 1.0)), x, &mut y, (0.3, 0.3));
        assert!(matches!(pos, SeriesLabelPosition::UpperRight), "{pos:?}");
        assert_eq!(y, (0.0, 1.0), "a free corner keeps the range");
        // Data low on the right: the upper right corner is still free.
        let low_right: Vec<_> = (50..=100).map(|k| (k as f64 / 10.0, 0.0, 0.2)).collect();
        let pos = place_legend(&low_right, x, &mut (0.0, 1.0), (0.3, 0.3));
        assert!(matches!(pos, SeriesLabelPosition::UpperRight), "{pos:?}");
        // Data over the whole height on the right: the upper left corner is free.
        let right: Vec<_> = (50..=100).map(|k| (k as f64 / 10.0, 0.0, 1.0)).collect();
        let mut y = (0.0, 1.0);
        let pos = place_legend(&right, x, &mut y, (0.3, 0.3));
        assert!(matches!(pos, SeriesLabelPosition::UpperLeft), "{pos:?}");
    }

    #[test]
    fn when_every_corner_is_covered_the_top_is_raised_above_the_data() {
        let x = (0.0, 10.0);
        // A band over the whole plot: every corner covers data.
        let full: Vec<_> = (0..=100).map(|k| (k as f64 / 10.0, 0.0, 1.0)).collect();
        let mut y = (0.0, 1.0);
        let (w, h) = (0.3, 0.25);
        let pos = place_legend(&full, x, &mut y, (w, h));
        assert!(matches!(pos, SeriesLabelPosition::UpperRight), "{pos:?}");
        // The data's top (1.0) now ends below the legend's bottom edge.
        let legend_bottom = y.0 + (1.0 - h) * (y.1 - y.0);
        assert!(legend_bottom > 1.0, "{y:?}");
        assert!((y.1 - (1.0 / (1.0 - h) * 1.02)).abs() < 1e-12, "{y:?}");
        // A legend half the plot high or more is never made room for.
        let mut y = (0.0, 1.0);
        place_legend(&full, x, &mut y, (0.3, 0.6));
        assert_eq!(y, (0.0, 1.0));
    }

    #[test]
    fn curve_points_stand_for_the_end_of_their_bucket() {
        assert_eq!(step_of(0, 50, 1000), 50.0);
        assert_eq!(step_of(19, 50, 1000), 1000.0);
        // The last, shorter bucket ends at the last step.
        assert_eq!(step_of(3, 30, 100), 100.0);
        assert_eq!(step_of(1000, u64::MAX, 7), 7.0, "saturates, never wraps");
    }

    #[test]
    fn buckets_split_the_steps_into_the_curve_points() {
        assert_eq!(bucket(50_000, 500), 100);
        assert_eq!(bucket(100, 10), 10);
        // Fewer steps than points, or no points: one step per bucket.
        assert_eq!(bucket(5, 10), 1);
        assert_eq!(bucket(100, 0), 100);
    }
}
