//! Figures of the paper-replication experiment (`netmarl replicate`), drawn with
//! `plotters` into SVG and PNG files.
//!
//! For every critic preset `P` of the experiment:
//!
//! * `fig1a_{P}`: globally averaged reward against the learning step for networked and
//!   centralized AC-EPG, mean over the seeds with a ±1 std band (the paper's Fig. 1a);
//! * `fig1b_{P}`: the Q estimates `Q(s*, a*)` of the tracked agents of the networked
//!   AC-EPG run of the first seed, plus the centralized critic of the same seed (Fig. 1b);
//! * `fig1c_{P}`: as `fig1a` for the stochastic policy gradient (SPG) actor.
//!
//! And one figure across presets, `fig_j`: the final `J(θ)` of every preset and
//! algorithm (mean ± 1 std over seeds) against the `J(θ=0)` and best-linear `J*`
//! references.
//!
//! Runs whose critic diverged have truncated curves; they are left out of every mean and
//! band, and the legends say how many were left out. A figure without data is skipped.
//!
//! The drawing code is written once, generic over the plotters backend, and run once for
//! the SVG and once for the PNG backend. Text is set in the bundled DejaVu Sans, which
//! is registered with plotters as `sans-serif` on first use (no system font is needed).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result, anyhow, bail};
use marl_core::experiment::{
    Algorithm, AlgorithmSummary, Q_PROBE_ACTION, Q_PROBE_STATE, RunRecord, Scheme, Summary,
    algorithms, mean_std,
};
use marl_core::{ActorKind, CriticPreset};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// Pixel size of every figure.
const SIZE: (u32, u32) = (900, 560);
/// The one font family used by every text.
const FONT: &str = "sans-serif";
/// Margin around the chart, in pixels.
const MARGIN: u32 = 14;
/// Height of the x label area of the curve figures, in pixels.
const X_LABEL_AREA: u32 = 50;
/// Width of the y label area, in pixels.
const Y_LABEL_AREA: u32 = 84;
/// Height reserved for the caption (title), in pixels (approximate).
const CAPTION_HEIGHT: u32 = 34;

/// Networked runs: a blue.
const NETWORKED_COLOR: RGBColor = RGBColor(31, 119, 180);
/// Centralized runs: an orange.
const CENTRALIZED_COLOR: RGBColor = RGBColor(230, 110, 0);
/// Colours of the tracked agents of Fig. 1b (black is reserved for the centralized critic).
const AGENT_PALETTE: [RGBColor; 9] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];
/// Colours of the critic presets in `fig_j`.
const PRESET_PALETTE: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
];
/// Opacity of the ±1 std bands.
const BAND_ALPHA: f64 = 0.2;

/// Writes every figure as SVG and PNG into `out`; returns the paths written.
///
/// `out` is created if it does not exist. For every critic preset `P` of
/// `summary.config.critics` the files `fig1a_{P}`, `fig1b_{P}` and `fig1c_{P}` are
/// written (each skipped when its runs are missing), then `fig_j` across presets; every
/// figure as `{name}.svg` and `{name}.png`.
pub fn write_figures(out: &Path, summary: &Summary, runs: &[RunRecord]) -> Result<Vec<PathBuf>> {
    ensure_font()?;
    std::fs::create_dir_all(out)
        .with_context(|| format!("creating the figure directory {}", out.display()))?;
    let mut figures: Vec<(String, Figure)> = Vec::new();
    for &critic in &summary.config.critics {
        let curves = [
            ("fig1a", "Fig. 1a", ActorKind::Epg),
            ("fig1b", "Fig. 1b", ActorKind::Epg),
            ("fig1c", "Fig. 1c", ActorKind::Spg),
        ];
        for (file, label, actor) in curves {
            let fig = if file == "fig1b" {
                q_figure(summary, runs, critic, label)
            } else {
                reward_figure(summary, runs, critic, actor, label)
            };
            if let Some(fig) = fig {
                figures.push((format!("{file}_{critic}"), Figure::Lines(fig)));
            }
        }
    }
    if let Some(fig) = j_figure(summary) {
        figures.push(("fig_j".to_owned(), Figure::J(fig)));
    }
    let mut written = Vec::with_capacity(2 * figures.len());
    for (name, fig) in &figures {
        written.extend(render(out, name, fig)?);
    }
    Ok(written)
}

/// Registers DejaVu Sans as plotters' `sans-serif` font, once per process.
fn ensure_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok()
    });
    if !ok {
        bail!("the bundled DejaVu Sans font could not be registered with plotters");
    }
    Ok(())
}

/// Draws `fig` into `{out}/{name}.svg` and `{out}/{name}.png`.
fn render(out: &Path, name: &str, fig: &Figure) -> Result<Vec<PathBuf>> {
    let svg = out.join(format!("{name}.svg"));
    {
        let root = SVGBackend::new(&svg, SIZE).into_drawing_area();
        fig.draw(&root)
            .map_err(|e| anyhow!("{e}"))
            .with_context(|| format!("drawing {}", svg.display()))?;
    }
    let png = out.join(format!("{name}.png"));
    {
        let root = BitMapBackend::new(&png, SIZE).into_drawing_area();
        fig.draw(&root)
            .map_err(|e| anyhow!("{e}"))
            .with_context(|| format!("drawing {}", png.display()))?;
    }
    Ok(vec![svg, png])
}

/// Result of a drawing call on backend `DB`.
type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// A figure, independent of the backend it is drawn on.
enum Figure {
    /// Curves against the learning step.
    Lines(LineFigure),
    /// Final `J` per preset and algorithm.
    J(JFigure),
}

impl Figure {
    /// Draws the figure on `root` (the whole canvas) and presents it.
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        match self {
            Figure::Lines(fig) => draw_lines(root, fig),
            Figure::J(fig) => draw_j(root, fig),
        }
    }
}

/// One curve of a [`LineFigure`].
struct Line {
    /// Legend text.
    label: String,
    /// Colour of the line (and band).
    color: RGBColor,
    /// Stroke width in pixels.
    width: u32,
    /// `(learning step, value)`, finite only.
    points: Vec<(f64, f64)>,
    /// `(learning step, mean - std, mean + std)`, if the line is a mean over seeds.
    band: Option<Vec<(f64, f64, f64)>>,
}

/// A legend entry without data (an explanation).
struct Note {
    /// Legend text.
    text: String,
    /// A filled swatch drawn in front of the text, if any.
    swatch: Option<RGBAColor>,
}

/// Curves against the learning step (Fig. 1a, 1b, 1c).
struct LineFigure {
    /// Caption.
    title: String,
    /// Y axis description.
    y_desc: String,
    /// Last learning step (x range is `0..x_max`).
    x_max: f64,
    /// The curves, drawn in order.
    lines: Vec<Line>,
    /// Extra legend entries after the curves.
    notes: Vec<Note>,
}

/// One category of [`JFigure`].
struct JPoint {
    /// Tick label (abbreviated algorithm).
    label: String,
    /// Index into [`JFigure::groups`].
    group: usize,
    /// Mean final `J` (NaN when no seed survived).
    mean: f64,
    /// Its standard deviation across seeds.
    std: f64,
    /// Annotation above the point (diverged seeds), if any.
    note: Option<String>,
}

/// The group of categories of one critic preset.
struct JGroup {
    /// Preset name as shown under the axis.
    name: String,
    /// Legend text.
    legend: String,
    /// Colour of its points.
    color: RGBColor,
}

/// A horizontal reference line of [`JFigure`].
struct Reference {
    /// Legend text.
    label: String,
    /// Its value.
    value: f64,
    /// Its colour.
    color: RGBColor,
}

/// Final `J(θ)` per preset and algorithm, with reference lines.
struct JFigure {
    /// Caption.
    title: String,
    /// The presets, in order.
    groups: Vec<JGroup>,
    /// The categories, grouped by preset, in order.
    points: Vec<JPoint>,
    /// Horizontal reference lines.
    references: Vec<Reference>,
}

/// The part of every title that names the setup.
fn setup_text(summary: &Summary) -> String {
    format!(
        "reward: {}, N={}, {} seeds",
        summary.config.base.reward, summary.config.base.n, summary.config.seeds
    )
}

/// Learning steps per curve point, as in the experiment runner.
fn bucket(summary: &Summary) -> u64 {
    (summary.config.steps / summary.config.curve_points.max(1) as u64).max(1)
}

/// Learning step at which curve point `k` ends.
fn step_of(k: usize, bucket: u64, steps: u64) -> f64 {
    ((k as u64 + 1).saturating_mul(bucket)).min(steps) as f64
}

/// `Networked-AC-EPG`, `Centralized-AC-SPG`, ...
fn display_name(algorithm: Algorithm) -> String {
    let scheme = match algorithm.scheme {
        Scheme::Networked => "Networked",
        Scheme::Centralized => "Centralized",
    };
    format!("{scheme}-AC-{}", algorithm.actor.to_string().to_uppercase())
}

/// `networked-epg` -> `net-EPG`; unknown names are returned unchanged.
fn short_name(name: &str) -> String {
    match name.split_once('-') {
        Some((scheme, actor)) => {
            let scheme = match scheme {
                "networked" => "net",
                "centralized" => "cen",
                other => other,
            };
            let actor = match actor {
                "natural" => "NAT".to_owned(),
                other => other.to_uppercase(),
            };
            format!("{scheme}-{actor}")
        }
        None => name.to_owned(),
    }
}

/// Fig. 1a / 1c: mean averaged reward with ±1 std bands, networked against centralized.
fn reward_figure(
    summary: &Summary,
    runs: &[RunRecord],
    critic: CriticPreset,
    actor: ActorKind,
    label: &str,
) -> Option<LineFigure> {
    let bucket = bucket(summary);
    let steps = summary.config.steps;
    let mut lines = Vec::new();
    let mut any_excluded = false;
    for (scheme, color) in [
        (Scheme::Networked, NETWORKED_COLOR),
        (Scheme::Centralized, CENTRALIZED_COLOR),
    ] {
        let algorithm = Algorithm { scheme, actor };
        let mine: Vec<&RunRecord> = runs
            .iter()
            .filter(|r| r.critic == critic && r.algorithm == algorithm)
            .collect();
        let ok: Vec<&RunRecord> = mine
            .iter()
            .copied()
            .filter(|r| r.diverged_at.is_none())
            .collect();
        let excluded = mine.len() - ok.len();
        any_excluded |= excluded > 0;
        let stats = mean_band(&ok, bucket, steps);
        if stats.is_empty() {
            continue;
        }
        let seeds = plural(ok.len(), "seed");
        let label = if excluded > 0 {
            format!(
                "{} ({seeds}; {excluded} diverged, excluded)",
                display_name(algorithm)
            )
        } else {
            format!("{} ({seeds})", display_name(algorithm))
        };
        lines.push(Line {
            label,
            color,
            width: 2,
            points: stats.iter().map(|&(x, m, _)| (x, m)).collect(),
            band: Some(stats.iter().map(|&(x, m, s)| (x, m - s, m + s)).collect()),
        });
    }
    if lines.is_empty() {
        return None;
    }
    let mut notes = vec![Note {
        text: "shaded: mean ± 1 std across seeds".to_owned(),
        swatch: Some(RGBColor(120, 120, 120).mix(BAND_ALPHA + 0.1)),
    }];
    if any_excluded {
        notes.push(Note {
            text: "diverged runs (truncated curves) are excluded".to_owned(),
            swatch: None,
        });
    }
    Some(LineFigure {
        title: format!(
            "{label}: AC-{}, {critic} critic, {}",
            actor.to_string().to_uppercase(),
            setup_text(summary)
        ),
        y_desc: "globally averaged reward (1/N)·Σ_i r_i".to_owned(),
        x_max: steps.max(1) as f64,
        lines,
        notes,
    })
}

/// Per curve point `(learning step, mean, std)` over `records`, up to the shortest curve;
/// points without a finite value are left out.
fn mean_band(records: &[&RunRecord], bucket: u64, steps: u64) -> Vec<(f64, f64, f64)> {
    let len = records
        .iter()
        .map(|r| r.reward_curve.len())
        .min()
        .unwrap_or(0);
    (0..len)
        .filter_map(|k| {
            let values: Vec<f64> = records
                .iter()
                .map(|r| r.reward_curve[k])
                .filter(|v| v.is_finite())
                .collect();
            let (mean, std) = mean_std(&values);
            (mean.is_finite() && std.is_finite()).then(|| (step_of(k, bucket, steps), mean, std))
        })
        .collect()
}

/// Fig. 1b: the Q estimates at the probe point of the first seed's runs.
fn q_figure(
    summary: &Summary,
    runs: &[RunRecord],
    critic: CriticPreset,
    label: &str,
) -> Option<LineFigure> {
    let bucket = bucket(summary);
    let steps = summary.config.steps;
    let find = |scheme| {
        runs.iter().find(|r| {
            r.critic == critic
                && r.seed == summary.seed
                && r.algorithm
                    == Algorithm {
                        scheme,
                        actor: ActorKind::Epg,
                    }
        })
    };
    let curve = |values: &[f64]| -> Vec<(f64, f64)> {
        values
            .iter()
            .enumerate()
            .filter(|(_, v)| v.is_finite())
            .map(|(k, &v)| (step_of(k, bucket, steps), v))
            .collect()
    };
    let mut lines = Vec::new();
    let mut notes = Vec::new();
    if let Some(net) = find(Scheme::Networked) {
        for (k, values) in net.q_curves.iter().enumerate() {
            let points = curve(values);
            if points.is_empty() {
                continue;
            }
            let label = match net.q_agents.get(k) {
                Some(i) => format!("agent {i}"),
                None => format!("agent #{k}"),
            };
            lines.push(Line {
                label,
                color: AGENT_PALETTE[k % AGENT_PALETTE.len()],
                width: 2,
                points,
                band: None,
            });
        }
        if let Some(t) = net.diverged_at {
            notes.push(Note {
                text: format!("networked run diverged at step {t}"),
                swatch: None,
            });
        }
    }
    if let Some(cen) = find(Scheme::Centralized) {
        let points = cen.q_curves.first().map(|c| curve(c)).unwrap_or_default();
        if !points.is_empty() {
            lines.push(Line {
                label: "centralized".to_owned(),
                color: BLACK,
                width: 4,
                points,
                band: None,
            });
        }
        if let Some(t) = cen.diverged_at {
            notes.push(Note {
                text: format!("centralized run diverged at step {t}"),
                swatch: None,
            });
        }
    }
    if lines.is_empty() {
        return None;
    }
    Some(LineFigure {
        title: format!(
            "{label}: Q at s* = {Q_PROBE_STATE}, a*_j = {Q_PROBE_ACTION} (AC-EPG, seed {}), {critic} critic, reward: {}, N={}",
            summary.seed, summary.config.base.reward, summary.config.base.n
        ),
        y_desc: "Q(s*, a*) estimate".to_owned(),
        x_max: steps.max(1) as f64,
        lines,
        notes,
    })
}

/// `fig_j`: final J per preset and algorithm, with the `J(θ=0)` and `J*` references.
fn j_figure(summary: &Summary) -> Option<JFigure> {
    let mut groups = Vec::new();
    let mut points = Vec::new();
    let mut diverged_total = 0;
    // Presets in the experiment's order, then any others the summary holds.
    let mut presets: Vec<CriticPreset> = summary
        .config
        .critics
        .iter()
        .copied()
        .filter(|p| summary.presets.contains_key(p))
        .collect();
    presets.extend(
        summary
            .presets
            .keys()
            .filter(|p| !presets.contains(p))
            .copied()
            .collect::<Vec<_>>(),
    );
    for preset in presets {
        let Some(algos) = summary.presets.get(&preset) else {
            continue;
        };
        // The experiment's algorithm order, then any other names.
        let mut names: Vec<String> = algorithms(preset)
            .into_iter()
            .map(|a| a.name())
            .filter(|n| algos.contains_key(n))
            .collect();
        names.extend(
            algos
                .keys()
                .filter(|n| !names.contains(n))
                .cloned()
                .collect::<Vec<_>>(),
        );
        if names.is_empty() {
            continue;
        }
        let group = groups.len();
        for name in names {
            let Some(row) = algos.get(&name) else {
                continue;
            };
            diverged_total += row.diverged;
            points.push(j_point(&name, group, row));
        }
        groups.push(JGroup {
            name: format!("{preset} critic"),
            legend: format!("{preset} critic: mean ± 1 std across seeds"),
            color: PRESET_PALETTE[group % PRESET_PALETTE.len()],
        });
    }
    let mut references = Vec::new();
    for (label, value, color) in [
        ("J(θ=0)", summary.j_zero_mean, RGBColor(110, 110, 110)),
        ("best linear J*", summary.j_star_mean, RGBColor(0, 140, 70)),
    ] {
        if value.is_finite() {
            references.push(Reference {
                label: format!("{label} = {}", fmt_num(value)),
                value,
                color,
            });
        }
    }
    let any_value = points.iter().any(|p| p.mean.is_finite()) || !references.is_empty();
    if points.is_empty() || !any_value {
        return None;
    }
    let presets_text = groups
        .iter()
        .map(|g| g.name.trim_end_matches(" critic").to_owned())
        .collect::<Vec<_>>()
        .join(" & ");
    let mut title = format!(
        "Final J(θ), {presets_text} critics, {}",
        setup_text(summary)
    );
    if diverged_total > 0 {
        title.push_str(&format!(
            "; {} excluded",
            plural(diverged_total, "diverged run")
        ));
    }
    Some(JFigure {
        title,
        groups,
        points,
        references,
    })
}

/// One category of `fig_j`.
fn j_point(name: &str, group: usize, row: &AlgorithmSummary) -> JPoint {
    let note = if row.seeds == 0 {
        Some("no runs".to_owned())
    } else if row.diverged >= row.seeds {
        Some("all diverged".to_owned())
    } else if row.diverged > 0 {
        Some(format!("{}/{} div.", row.diverged, row.seeds))
    } else {
        None
    };
    JPoint {
        label: short_name(name),
        group,
        mean: row.j_final_mean,
        std: if row.j_final_std.is_finite() {
            row.j_final_std
        } else {
            0.0
        },
        note,
    }
}

/// `1 seed`, `3 seeds`.
fn plural(n: usize, what: &str) -> String {
    if n == 1 {
        format!("{n} {what}")
    } else {
        format!("{n} {what}s")
    }
}

/// Compact label of a value (legends).
fn fmt_num(v: f64) -> String {
    fmt_tick(v, v.abs())
}

/// Compact tick label of `v` on an axis spanning `span`: as many decimals as the span
/// needs, scientific notation for very large or very small magnitudes, and exactly `0`
/// for values that are zero up to rounding.
fn fmt_tick(v: f64, span: f64) -> String {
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
fn padded_range(values: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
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
fn legend_size<'a>(labels: impl IntoIterator<Item = &'a str>) -> (f64, f64) {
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
fn place_legend(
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
fn plot_size(x_label_area: u32) -> (f64, f64) {
    (
        f64::from(SIZE.0 - 2 * MARGIN - Y_LABEL_AREA),
        f64::from(SIZE.1 - 2 * MARGIN - x_label_area - CAPTION_HEIGHT),
    )
}

/// Draws a [`LineFigure`].
fn draw_lines<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    fig: &LineFigure,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let samples: Vec<(f64, f64, f64)> = fig
        .lines
        .iter()
        .flat_map(|l| {
            let own: Box<dyn Iterator<Item = (f64, f64, f64)>> = match &l.band {
                Some(band) => Box::new(band.iter().copied()),
                None => Box::new(l.points.iter().map(|&(x, y)| (x, y, y))),
            };
            own
        })
        .filter(|s| s.1.is_finite() && s.2.is_finite())
        .collect();
    let Some(mut y) = padded_range(samples.iter().flat_map(|s| [s.1, s.2])) else {
        return root.present();
    };
    let x = (0.0, fig.x_max);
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
        .x_desc("learning step")
        .y_desc(fig.y_desc.as_str())
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 15))
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| fmt_tick(*v, y_span))
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()?;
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
    chart
        .configure_series_labels()
        .position(legend_pos)
        .margin(12)
        .legend_area_size(30)
        .background_style(WHITE.filled())
        .border_style(BLACK.stroke_width(1))
        .label_font((FONT, 13))
        .draw()?;
    root.present()
}

/// Draws a [`JFigure`].
fn draw_j<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, fig: &JFigure) -> DrawResult<DB> {
    /// The x label area holds the tick labels, the preset names and the axis description.
    const J_X_LABEL_AREA: u32 = 78;
    root.fill(&WHITE)?;
    let n = fig.points.len();
    let x = (-0.5, n as f64 - 0.5);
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
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()?;

    // Separators between the preset groups.
    let separator = RGBColor(150, 150, 150).stroke_width(1);
    for i in 1..n {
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
                bars.push(PathElement::new(
                    vec![(px - 0.12, lo), (px + 0.12, lo)],
                    bar,
                ));
                bars.push(PathElement::new(
                    vec![(px - 0.12, hi), (px + 0.12, hi)],
                    bar,
                ));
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
    // Annotations (diverged seeds) above the bars, or mid-plot for empty categories.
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

    chart
        .configure_series_labels()
        .position(legend_pos)
        .margin(12)
        .legend_area_size(30)
        .background_style(WHITE.filled())
        .border_style(BLACK.stroke_width(1))
        .label_font((FONT, 13))
        .draw()?;

    // Category labels and preset names under the axis, in canvas pixels.
    let base = root.get_base_pixel();
    let tick_style = TextStyle::from((FONT, 13).into_font())
        .color(&BLACK)
        .pos(Pos::new(HPos::Center, VPos::Top));
    for (i, p) in fig.points.iter().enumerate() {
        let (px, py) = chart.backend_coord(&(i as f64, y.0));
        root.draw(&Text::new(
            p.label.clone(),
            (px - base.0, py - base.1 + 6),
            tick_style.clone(),
        ))?;
    }
    for (g, group) in fig.groups.iter().enumerate() {
        let members: Vec<usize> = (0..n).filter(|&i| fig.points[i].group == g).collect();
        let (Some(&first), Some(&last)) = (members.first(), members.last()) else {
            continue;
        };
        let (px, py) = chart.backend_coord(&(0.5 * (first as f64 + last as f64), y.0));
        let style = TextStyle::from((FONT, 14).into_font())
            .color(&group.color)
            .pos(Pos::new(HPos::Center, VPos::Top));
        root.draw(&Text::new(
            group.name.clone(),
            (px - base.0, py - base.1 + 25),
            style,
        ))?;
    }
    root.present()
}

#[cfg(test)]
mod tests {
    use super::*;
    use marl_core::RunConfig;
    use marl_core::experiment::{BaselineRecord, ExperimentSpec, summarize};

    /// Points per curve, as the experiment runner produces them.
    fn curve_len(spec: &ExperimentSpec) -> usize {
        let bucket = (spec.steps / spec.curve_points as u64).max(1);
        (spec.steps / bucket + u64::from(spec.steps % bucket != 0)) as usize
    }

    fn synthetic() -> (Summary, Vec<RunRecord>) {
        let mut spec = ExperimentSpec::paper(RunConfig::default());
        spec.steps = 100;
        spec.curve_points = 10;
        spec.seeds = 3;
        spec.q_agents = 3;
        let len = curve_len(&spec);
        let mut runs = Vec::new();
        for &critic in &spec.critics {
            for (a, algorithm) in algorithms(critic).into_iter().enumerate() {
                for seed in spec.seed_list() {
                    let wobble = 0.03 * (seed as f64 - 2.0);
                    let reward: Vec<f64> = (0..len)
                        .map(|k| {
                            -2.0 + 1.2 * (1.0 - (-(k as f64) / 3.0).exp())
                                + wobble
                                + 0.05 * a as f64
                        })
                        .collect();
                    let (q_agents, q_count) = match algorithm.scheme {
                        Scheme::Networked => (vec![1, 4, 7], 3),
                        Scheme::Centralized => (Vec::new(), 1),
                    };
                    let q_curves = (0..q_count)
                        .map(|i| {
                            (0..len)
                                .map(|k| -5.0 + 0.3 * k as f64 + 0.2 * i as f64)
                                .collect()
                        })
                        .collect();
                    let mut rec = RunRecord {
                        critic,
                        algorithm,
                        seed,
                        diverged_at: None,
                        j_final: -1.0 + 0.1 * a as f64 + wobble,
                        tail_reward: -1.0,
                        disagreement_final: 0.0,
                        reward_curve: reward,
                        disagreement_curve: vec![0.0; len],
                        q_curves,
                        q_agents,
                    };
                    // One diverged, truncated run: excluded from the means.
                    if critic == CriticPreset::Compat
                        && algorithm.name() == "networked-epg"
                        && seed == spec.base.seed + 2
                    {
                        rec.diverged_at = Some(40);
                        rec.reward_curve.truncate(4);
                        rec.j_final = f64::NAN;
                        for c in &mut rec.q_curves {
                            c.truncate(4);
                        }
                    }
                    runs.push(rec);
                }
            }
        }
        let baselines: Vec<BaselineRecord> = spec
            .seed_list()
            .into_iter()
            .map(|seed| BaselineRecord {
                seed,
                j_zero: -1.3,
                j_star: -0.6 - 0.01 * seed as f64,
            })
            .collect();
        (summarize(&spec, &baselines, &runs), runs)
    }

    #[test]
    fn writes_every_figure_as_svg_and_png() {
        let (summary, runs) = synthetic();
        let dir = tempfile::tempdir().expect("temp dir");
        let written = write_figures(dir.path(), &summary, &runs).expect("figures");
        let mut names = Vec::new();
        for critic in ["paper", "compat"] {
            for fig in ["fig1a", "fig1b", "fig1c"] {
                names.push(format!("{fig}_{critic}"));
            }
        }
        names.push("fig_j".to_owned());
        assert_eq!(written.len(), 2 * names.len(), "{written:?}");
        for name in &names {
            for ext in ["svg", "png"] {
                let path = dir.path().join(format!("{name}.{ext}"));
                assert!(written.contains(&path), "{} not reported", path.display());
                let bytes = std::fs::read(&path).expect("figure file");
                assert!(!bytes.is_empty(), "{} is empty", path.display());
                if ext == "png" {
                    assert!(
                        bytes.starts_with(&[0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n']),
                        "{} is not a PNG",
                        path.display()
                    );
                }
            }
        }
        let svg = std::fs::read_to_string(dir.path().join("fig1a_compat.svg")).expect("svg");
        assert!(svg.contains("Networked-AC-EPG"));
        assert!(svg.contains("diverged, excluded"));
    }
}
