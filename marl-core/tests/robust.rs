//! One misbehaving agent against the mixing rules (docs/SECURITY.md).
//!
//! Agent 7 of 8 (full graph) learns honestly but sends `-10 × wt` — large and
//! sign-flipped — to every neighbour every round. With the paper's weighted mixing the
//! honest agents are dragged; with a trimmed mean (F = 1; a full graph of 8 >= 3F + 1
//! satisfies the documented condition) or the median they stay close to the fault-free
//! run. Outcomes are deterministic (seeded simulator).

use marl_core::consensus;
use marl_core::{AgentError, MixRule, Model, NetworkedSim, RunConfig, TopologySpec};

const N: usize = 8;
const LIAR: usize = 7;
const ROUNDS: u64 = 3000;
const WINDOW: u64 = 1000;

#[derive(Debug)]
struct Outcome {
    /// Round it diverged at, if it did.
    diverged: Option<u64>,
    /// Received vectors the honest agents clipped.
    clipped: u64,
    /// Globally averaged reward over the last WINDOW rounds (all agents' rewards).
    reward: f64,
    /// RMS distance of the honest agents' critics to their mean, at the end.
    honest_disagreement: f64,
    /// Mean of the honest agents' critics.
    honest_mean: Vec<f64>,
}

fn run(mixing: MixRule, liar_factor: Option<f64>) -> Outcome {
    run_clipped(mixing, liar_factor, None)
}

fn run_clipped(mixing: MixRule, liar_factor: Option<f64>, clip_norm: Option<f64>) -> Outcome {
    let cfg = RunConfig {
        n: N,
        topology: TopologySpec::Full,
        mixing,
        clip_norm,
        ..RunConfig::default()
    };
    let mut sim = NetworkedSim::new(Model::new(cfg).unwrap());
    sim.network_mut().set_forged(LIAR, liar_factor);
    let (mut sum, mut count) = (0.0, 0u64);
    for r in 0..ROUNDS {
        match sim.step() {
            Ok(st) if r >= ROUNDS - WINDOW => {
                sum += st.mean_reward;
                count += 1;
            }
            Ok(_) => {}
            Err(AgentError::Diverged(_)) => {
                return Outcome {
                    diverged: Some(r),
                    clipped: 0,
                    reward: f64::NAN,
                    honest_disagreement: f64::INFINITY,
                    honest_mean: Vec::new(),
                };
            }
            Err(e) => panic!("round {r}: {e}"),
        }
    }
    let honest: Vec<_> = sim.agents()[..LIAR].iter().map(|a| a.w()).collect();
    let (rms, _) = consensus::disagreement(&honest);
    let k = honest[0].len();
    let mean = (0..k)
        .map(|c| honest.iter().map(|w| w[c]).sum::<f64>() / honest.len() as f64)
        .collect();
    let clipped = sim.agents()[..LIAR].iter().map(|a| a.clipped()).sum();
    Outcome {
        diverged: None,
        clipped,
        reward: sum / count as f64,
        honest_disagreement: rms,
        honest_mean: mean,
    }
}

fn rel_dist(a: &[f64], b: &[f64]) -> f64 {
    let d: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt();
    let n: f64 = b.iter().map(|y| y * y).sum::<f64>().sqrt();
    d / n
}

/// Reward tolerance against the fault-free run (averaged reward over the last 1,000 rounds;
/// the chaos suite states the same 0.1 for its final averaged reward).
const REWARD_TOL: f64 = 0.1;
/// Relative distance of the honest critics' mean to the fault-free one.
const CRITIC_TOL: f64 = 0.3;

#[test]
fn one_liar_drags_weighted_mixing_and_not_the_robust_rules() {
    let clean = run(MixRule::Weighted, None);
    assert_eq!(clean.diverged, None, "{clean:?}");
    let plain = run(MixRule::Weighted, Some(-10.0));
    eprintln!(
        "fault-free: reward {:.4}, honest disagreement {:.3e}",
        clean.reward, clean.honest_disagreement
    );
    eprintln!(
        "weighted, one liar: diverged at {:?}, reward {:.4}, honest disagreement {:.3e}",
        plain.diverged, plain.reward, plain.honest_disagreement
    );
    // Weighted: the liar's -10 wt enters every honest row with weight 1/8.
    let dragged = plain.diverged.is_some()
        || (plain.reward - clean.reward).abs() > REWARD_TOL
        || rel_dist(&plain.honest_mean, &clean.honest_mean) > CRITIC_TOL;
    assert!(
        dragged,
        "weighted mixing was not dragged by the liar: {plain:?}"
    );
    // The median is biased further by the liar than the trimmed mean here (measured:
    // -0.94 vs -0.90 against -0.82 fault-free), so it is held to a wider tolerance.
    for (rule, tol) in [
        (MixRule::Trimmed(1), REWARD_TOL),
        (MixRule::Median, 2.0 * REWARD_TOL),
    ] {
        let robust = run(rule, Some(-10.0));
        let dist = rel_dist(&robust.honest_mean, &clean.honest_mean);
        eprintln!(
            "{rule}, one liar: reward {:.4} (fault-free {:.4}), honest disagreement {:.3e}, critic distance {:.3}",
            robust.reward, clean.reward, robust.honest_disagreement, dist
        );
        assert_eq!(robust.diverged, None, "{rule}: {robust:?}");
        assert!(
            (robust.reward - clean.reward).abs() <= tol,
            "{rule}: reward {} vs fault-free {}",
            robust.reward,
            clean.reward
        );
        assert!(
            dist <= CRITIC_TOL,
            "{rule}: honest critic {dist:.3} away from fault-free"
        );
    }
}

#[test]
fn robust_rules_without_a_liar_learn_like_the_weighted_rule() {
    let clean = run(MixRule::Weighted, None);
    for rule in [MixRule::Trimmed(1), MixRule::Median] {
        let r = run(rule, None);
        assert_eq!(r.diverged, None);
        assert!(
            (r.reward - clean.reward).abs() <= REWARD_TOL,
            "{rule}: {r:?} vs {clean:?}"
        );
    }
}

#[test]
fn trimmed_mean_and_median_per_coordinate() {
    use marl_core::nalgebra::DVector;
    let own = DVector::from_vec(vec![0.0, 10.0]);
    let a = DVector::from_vec(vec![1.0, 11.0]);
    let b = DVector::from_vec(vec![2.0, 12.0]);
    let liar = DVector::from_vec(vec![-1e9, 1e9]);
    // Per coordinate: {0, 1, 2, -1e9} drop one each end -> mean(0, 1) = 0.5;
    // {10, 11, 12, 1e9} -> mean(11, 12) = 11.5.
    let t = consensus::trimmed_mean(&own, &[&a, &b, &liar], 1);
    assert_eq!(t.as_slice(), &[0.5, 11.5]);
    let m = consensus::median(&own, &[&a, &b, &liar]);
    assert_eq!(m.as_slice(), &[0.5, 11.5]);
    let m3 = consensus::median(&own, &[&a, &liar]);
    assert_eq!(m3.as_slice(), &[0.0, 11.0]);
    // Too few heard to trim: own value kept.
    assert_eq!(consensus::trimmed_mean(&own, &[&a], 1), own);
    // Config names round-trip and a trim that leaves nothing is refused.
    for r in [MixRule::Weighted, MixRule::Trimmed(2), MixRule::Median] {
        assert_eq!(r.to_string().parse::<MixRule>().unwrap(), r);
    }
    assert!("trimmed:x".parse::<MixRule>().is_err());
    let bad = RunConfig {
        n: 4,
        mixing: MixRule::Trimmed(2),
        ..RunConfig::default()
    };
    assert!(bad.validate().is_err());
}

/// A norm cap bounds what a liar with huge vectors (`+1000 × wt`) can do to the
/// weighted rule: unclipped, the honest agents diverge within a few rounds; with
/// `clip_norm` at twice the fault-free critic's norm they never diverge and their critics
/// end at the cap (measured: norm 4.403 against a cap of 4.404; asserted within 5 %),
/// though the liar still biases them (measured: reward -2.44 against -0.82). Removing the
/// bias is the robust rules' job (trimmed mean above); the cap turns a crash into bounded
/// damage where trimming is impossible (fewer than 2F + 1 neighbours). Without a liar the
/// cap costs nothing beyond the reward tolerance.
#[test]
fn a_norm_cap_bounds_a_liar_with_huge_vectors() {
    let clean = run(MixRule::Weighted, None);
    let norm = clean.honest_mean.iter().map(|x| x * x).sum::<f64>().sqrt();
    let cap = 2.0 * norm;
    let huge = run(MixRule::Weighted, Some(1000.0));
    eprintln!(
        "weighted, liar x1000, no cap: diverged at {:?}",
        huge.diverged
    );
    assert!(
        huge.diverged.is_some(),
        "an unclipped x1000 liar did not make weighted mixing diverge: {huge:?}"
    );
    let capped = run_clipped(MixRule::Weighted, Some(1000.0), Some(cap));
    let capped_norm = capped.honest_mean.iter().map(|x| x * x).sum::<f64>().sqrt();
    eprintln!(
        "weighted, liar x1000, clip_norm {cap:.3}: reward {:.4} (fault-free {:.4}), honest critic norm {capped_norm:.3}, {} vectors clipped",
        capped.reward, clean.reward, capped.clipped
    );
    assert_eq!(capped.diverged, None, "{capped:?}");
    assert!(capped.reward.is_finite());
    assert!(capped.clipped > 0, "the liar's vectors were clipped");
    assert!(
        capped_norm <= 1.05 * cap,
        "honest critics {capped_norm} beyond the cap {cap}"
    );
    let honest = run_clipped(MixRule::Weighted, None, Some(cap));
    eprintln!(
        "weighted, no liar, clip_norm {cap:.3}: reward {:.4}, {} vectors clipped",
        honest.reward, honest.clipped
    );
    assert_eq!(honest.diverged, None);
    assert!(
        (honest.reward - clean.reward).abs() <= REWARD_TOL,
        "{honest:?}"
    );
}
