//! The figures as data: which curves, bands, points and legend entries each figure
//! shows, built from the experiment's records. Nothing here draws.

use marl_core::experiment::{
    Algorithm, AlgorithmSummary, RunRecord, Scheme, Summary, algorithms, mean_std,
};
use marl_core::model::{Q_PROBE_ACTION, Q_PROBE_STATE};
use marl_core::{ActorKind, CriticPreset};
use plotters::style::{BLACK, Color, RGBAColor, RGBColor};

use super::BAND_ALPHA;
use super::layout::{bucket, fmt_num, step_of};
use crate::replicate::sweep::{Row, Scaling};

/// Networked runs: a blue.
pub(super) const NETWORKED_COLOR: RGBColor = RGBColor(31, 119, 180);
/// Centralized runs: an orange.
pub(super) const CENTRALIZED_COLOR: RGBColor = RGBColor(230, 110, 0);
/// Colours of the tracked agents of Fig. 1b (black is reserved for the centralized critic).
pub(super) const AGENT_PALETTE: [RGBColor; 9] = [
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
pub(super) const PRESET_PALETTE: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
];
/// One curve of a [`LineFigure`].
pub(super) struct Line {
    /// Legend text.
    pub(super) label: String,
    /// Colour of the line (and band).
    pub(super) color: RGBColor,
    /// Stroke width in pixels.
    pub(super) width: u32,
    /// `(learning step, value)`, finite only.
    pub(super) points: Vec<(f64, f64)>,
    /// `(learning step, mean - std, mean + std)`, if the line is a mean over seeds.
    pub(super) band: Option<Vec<(f64, f64, f64)>>,
}

/// A legend entry without data (an explanation).
pub(super) struct Note {
    /// Legend text.
    pub(super) text: String,
    /// A filled swatch drawn in front of the text, if any.
    pub(super) swatch: Option<RGBAColor>,
}

/// Curves against the learning step (Fig. 1a, 1b, 1c) or against N (the sweep's figure).
pub(super) struct LineFigure {
    /// Caption.
    pub(super) title: String,
    /// X axis description.
    pub(super) x_desc: String,
    /// Y axis description.
    pub(super) y_desc: String,
    /// The x range.
    pub(super) x: (f64, f64),
    /// Whether every point is marked with a dot (few points, as in the sweep).
    pub(super) markers: bool,
    /// The curves, drawn in order.
    pub(super) lines: Vec<Line>,
    /// Extra legend entries after the curves.
    pub(super) notes: Vec<Note>,
}

/// One category of [`JFigure`].
pub(super) struct JPoint {
    /// Tick label (abbreviated algorithm).
    pub(super) label: String,
    /// Index into [`JFigure::groups`].
    pub(super) group: usize,
    /// Mean final `J` (NaN when no seed survived).
    pub(super) mean: f64,
    /// Its standard deviation across seeds.
    pub(super) std: f64,
    /// Annotation above the point (diverged seeds), if any.
    pub(super) note: Option<String>,
}

/// The group of categories of one critic preset.
pub(super) struct JGroup {
    /// Preset name as shown under the axis.
    pub(super) name: String,
    /// Legend text.
    pub(super) legend: String,
    /// Colour of its points.
    pub(super) color: RGBColor,
}

/// A horizontal reference line of [`JFigure`].
pub(super) struct Reference {
    /// Legend text.
    pub(super) label: String,
    /// Its value.
    pub(super) value: f64,
    /// Its colour.
    pub(super) color: RGBColor,
}

/// Final `J(θ)` per preset and algorithm, with reference lines.
pub(super) struct JFigure {
    /// Caption.
    pub(super) title: String,
    /// The presets, in order.
    pub(super) groups: Vec<JGroup>,
    /// The categories, grouped by preset, in order.
    pub(super) points: Vec<JPoint>,
    /// Horizontal reference lines.
    pub(super) references: Vec<Reference>,
}

/// The part of every title that names the setup.
fn setup_text(summary: &Summary) -> String {
    format!(
        "reward: {}, N={}, {} seeds",
        summary.config.base.reward, summary.config.base.n, summary.config.seeds
    )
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
pub(super) fn reward_figure(
    summary: &Summary,
    runs: &[RunRecord],
    critic: CriticPreset,
    actor: ActorKind,
    label: &str,
) -> Option<LineFigure> {
    let bucket = bucket(summary.config.steps, summary.config.curve_points);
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
        x_desc: "learning step".into(),
        x: (0.0, steps.max(1) as f64),
        markers: false,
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
pub(super) fn q_figure(
    summary: &Summary,
    runs: &[RunRecord],
    critic: CriticPreset,
    label: &str,
) -> Option<LineFigure> {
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
    let curve = QCurve {
        bucket: bucket(summary.config.steps, summary.config.curve_points),
        steps: summary.config.steps,
    };
    let mut lines = Vec::new();
    let mut notes = Vec::new();
    if let Some(net) = find(Scheme::Networked) {
        lines.extend(networked_q_lines(net, curve));
        notes.extend(diverged_note("networked", net));
    }
    if let Some(cen) = find(Scheme::Centralized) {
        let points = cen
            .q_curves
            .first()
            .map(|c| curve.points(c))
            .unwrap_or_default();
        if !points.is_empty() {
            lines.push(Line {
                label: "centralized".to_owned(),
                color: BLACK,
                width: 4,
                points,
                band: None,
            });
        }
        notes.extend(diverged_note("centralized", cen));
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
        x_desc: "learning step".into(),
        x: (0.0, summary.config.steps.max(1) as f64),
        markers: false,
        lines,
        notes,
    })
}

/// Curve points to `(learning step, value)`.
#[derive(Clone, Copy)]
struct QCurve {
    bucket: u64,
    steps: u64,
}

impl QCurve {
    /// The finite values of a curve at the learning steps they stand for.
    fn points(self, values: &[f64]) -> Vec<(f64, f64)> {
        values
            .iter()
            .enumerate()
            .filter(|(_, v)| v.is_finite())
            .map(|(k, &v)| (step_of(k, self.bucket, self.steps), v))
            .collect()
    }
}

/// One line per tracked agent of the networked run.
fn networked_q_lines(net: &RunRecord, curve: QCurve) -> Vec<Line> {
    let mut lines = Vec::new();
    for (k, values) in net.q_curves.iter().enumerate() {
        let points = curve.points(values);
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
    lines
}

/// `networked run diverged at step T`, when it did.
fn diverged_note(scheme: &str, run: &RunRecord) -> Option<Note> {
    run.diverged_at.map(|t| Note {
        text: format!("{scheme} run diverged at step {t}"),
        swatch: None,
    })
}

/// `fig_j`: final J per preset and algorithm, with the `J(θ=0)` and `J*` references.
pub(super) fn j_figure(summary: &Summary) -> Option<JFigure> {
    let mut groups = Vec::new();
    let mut points = Vec::new();
    let mut diverged_total = 0;
    for preset in preset_order(summary) {
        let Some(algos) = summary.presets.get(&preset) else {
            continue;
        };
        let names = algorithm_order(preset, algos);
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
    let references = references(summary);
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

/// Presets in the experiment's order, then any others the summary holds.
fn preset_order(summary: &Summary) -> Vec<CriticPreset> {
    let mut presets: Vec<CriticPreset> = summary
        .config
        .critics
        .iter()
        .copied()
        .filter(|p| summary.presets.contains_key(p))
        .collect();
    let others: Vec<CriticPreset> = summary
        .presets
        .keys()
        .filter(|p| !presets.contains(p))
        .copied()
        .collect();
    presets.extend(others);
    presets
}

/// The experiment's algorithm order for `preset`, then any other names `algos` holds.
fn algorithm_order<V>(
    preset: CriticPreset,
    algos: &std::collections::BTreeMap<String, V>,
) -> Vec<String> {
    let mut names: Vec<String> = algorithms(preset)
        .into_iter()
        .map(|a| a.name())
        .filter(|n| algos.contains_key(n))
        .collect();
    let others: Vec<String> = algos
        .keys()
        .filter(|n| !names.contains(n))
        .cloned()
        .collect();
    names.extend(others);
    names
}

/// The `J(θ=0)` and best-linear `J*` lines, those with a finite value.
fn references(summary: &Summary) -> Vec<Reference> {
    [
        ("J(θ=0)", summary.j_zero_mean, RGBColor(110, 110, 110)),
        ("best linear J*", summary.j_star_mean, RGBColor(0, 140, 70)),
    ]
    .into_iter()
    .filter(|(_, value, _)| value.is_finite())
    .map(|(label, value, color)| Reference {
        label: format!("{label} = {}", fmt_num(value)),
        value,
        color,
    })
    .collect()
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
pub(super) fn plural(n: usize, what: &str) -> String {
    if n == 1 {
        format!("{n} {what}")
    } else {
        format!("{n} {what}s")
    }
}

/// `fig_scaling_<critic>`: every algorithm's mean final J (±1 std band) against N, with
/// `J(θ=0)` and the best linear `J*` at each N. Networked algorithms are drawn solid and
/// wide, centralized ones thin; one colour per actor.
pub(super) fn scaling_figure(scaling: &Scaling, critic: CriticPreset) -> Option<LineFigure> {
    let rows: Vec<&Row> = scaling
        .rows
        .iter()
        .filter(|r| r.cells.contains_key(&critic))
        .collect();
    if rows.len() < 2 {
        return None;
    }
    let mut lines = Vec::new();
    for (actor, color) in [("epg", 0), ("natural", 2), ("spg", 3)] {
        for (scheme, width) in [("networked", 3), ("centralized", 1)] {
            let name = format!("{scheme}-{actor}");
            let pts: Vec<(f64, f64, f64)> = rows
                .iter()
                .filter_map(|r| {
                    let c = r.cells.get(&critic)?.get(&name)?;
                    c.j_final_mean.is_finite().then_some((
                        r.n as f64,
                        c.j_final_mean,
                        c.j_final_std.max(0.0),
                    ))
                })
                .collect();
            if pts.is_empty() {
                continue;
            }
            lines.push(Line {
                label: short_name(&name),
                color: AGENT_PALETTE[color],
                width,
                points: pts.iter().map(|&(n, m, _)| (n, m)).collect(),
                band: (width > 1).then(|| pts.iter().map(|&(n, m, s)| (n, m - s, m + s)).collect()),
            });
        }
    }
    type Value = fn(&Row) -> f64;
    let references: [(&str, RGBColor, Value); 2] = [
        ("J(θ=0)", RGBColor(110, 110, 110), |r| r.j_zero_mean),
        ("best linear J*", RGBColor(0, 0, 0), |r| r.j_star_mean),
    ];
    for (label, color, value) in references {
        let points = rows
            .iter()
            .map(|r| (r.n as f64, value(r)))
            .filter(|p| p.1.is_finite())
            .collect();
        lines.push(Line {
            label: label.to_owned(),
            color,
            width: 1,
            points,
            band: None,
        });
    }
    let last = rows.last().map(|r| r.n).unwrap_or(1) as f64;
    Some(LineFigure {
        title: format!(
            "final J(θ) against N, {critic} critic, {} seeds × {} steps, step rule {}",
            scaling.seeds, scaling.steps, scaling.step_rule
        ),
        x_desc: "number of agents N".into(),
        y_desc: "J(θ) of the final policy (mean over seeds)".into(),
        x: (0.0, last * 1.05),
        markers: true,
        lines,
        notes: vec![Note {
            text: "shaded: networked, mean ± 1 std across seeds".to_owned(),
            swatch: Some(RGBColor(120, 120, 120).mix(BAND_ALPHA + 0.1)),
        }],
    })
}
