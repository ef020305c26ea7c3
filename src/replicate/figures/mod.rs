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
//! The code is split by what it knows: [`model`] turns the experiment's records into
//! figures (data only), [`layout`] holds the arithmetic of axes and legends (ranges,
//! ticks, legend corners, plot size, curve buckets; unit-tested), and [`draw`] draws a
//! figure with plotters, generic over the backend, run once for the SVG and once for the
//! PNG backend. Text is set in the bundled DejaVu Sans, which
//! is registered with plotters as `sans-serif` on first use (no system font is needed).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result, anyhow, bail};
use marl_core::{ActorKind, CriticPreset};

use super::sweep::Scaling;
use marl_core::experiment::{RunRecord, Summary};
use plotters::coord::Shift;
use plotters::prelude::*;

mod draw;
mod layout;
mod model;

use model::{JFigure, LineFigure};

/// Pixel size of every figure.
const SIZE: (u32, u32) = (900, 560);
/// The one font family used by every text.
const FONT: &str = "sans-serif";
/// Margin around the chart, in pixels.
const MARGIN: u32 = 14;
/// Height of the x label area of the curve figures, in pixels.
const X_LABEL_AREA: u32 = 50;
/// Height of the x label area of `fig_j`: tick labels, preset names and the axis
/// description.
const J_X_LABEL_AREA: u32 = 78;
/// Width of the y label area, in pixels.
const Y_LABEL_AREA: u32 = 84;
/// Height reserved for the caption (title), in pixels (approximate).
const CAPTION_HEIGHT: u32 = 34;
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
                model::q_figure(summary, runs, critic, label)
            } else {
                model::reward_figure(summary, runs, critic, actor, label)
            };
            if let Some(fig) = fig {
                figures.push((format!("{file}_{critic}"), Figure::Lines(fig)));
            }
        }
    }
    if let Some(fig) = model::j_figure(summary) {
        figures.push(("fig_j".to_owned(), Figure::J(fig)));
    }
    let mut written = Vec::with_capacity(2 * figures.len());
    for (name, fig) in &figures {
        written.extend(render(out, name, fig)?);
    }
    Ok(written)
}

/// Writes `fig_scaling_<critic>` (SVG and PNG) for every critic of the sweep; returns
/// the paths written.
pub fn write_scaling_figures(out: &Path, scaling: &Scaling) -> Result<Vec<PathBuf>> {
    ensure_font()?;
    let critics: Vec<CriticPreset> = scaling
        .rows
        .first()
        .map(|r| r.cells.keys().copied().collect())
        .unwrap_or_default();
    let mut written = Vec::new();
    for critic in critics {
        if let Some(fig) = model::scaling_figure(scaling, critic) {
            written.extend(render(
                out,
                &format!("fig_scaling_{critic}"),
                &Figure::Lines(fig),
            )?);
        }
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

/// A figure, independent of the backend it is drawn on.
enum Figure {
    /// Curves against the learning step.
    Lines(LineFigure),
    /// Final `J` per preset and algorithm.
    J(JFigure),
}

impl Figure {
    /// Draws the figure on `root` (the whole canvas) and presents it.
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> draw::DrawResult<DB> {
        match self {
            Figure::Lines(fig) => draw::draw_lines(root, fig),
            Figure::J(fig) => draw::draw_j(root, fig),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use marl_core::RunConfig;
    use marl_core::experiment::{BaselineRecord, ExperimentSpec, Scheme, algorithms, summarize};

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
