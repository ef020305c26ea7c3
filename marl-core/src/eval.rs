//! Quality anchors of a run: Monte-Carlo `J(theta)` with fixed evaluation seeds, and a
//! direct search for the best linear policy of an environment.
//!
//! `J(theta)` is the long-run average of the expected averaged reward `R̄(s, a)` under the
//! stochastic policy `pi_theta` (exploration noise included), estimated by `rollouts`
//! rollouts of [`Stream::Evaluation(k)`](crate::rng::Stream::Evaluation) after a burn-in.
//! Every policy is evaluated on the same noise (common random numbers), so differences
//! between policies are measured with much less variance than the values themselves.
//! Draw order per rollout: `s0 ~ N(0,1)`; per step one `N(0,1)` per agent (actions), then `xi`.

use multiversion::multiversion;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::env::{Environment, POLICY_FEATURES};
use crate::features::{RBF_VARIANCE, rbf_into};
use crate::policy::{self, Theta};
use crate::rng::{self, Stream, StreamRng};

/// How `J(theta)` is estimated.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalSpec {
    /// Independent rollouts (stream `Evaluation(0..rollouts)`).
    pub rollouts: u64,
    /// Steps averaged per rollout, after the burn-in.
    pub steps: usize,
    /// Steps discarded at the start of each rollout.
    pub burn_in: usize,
}

impl Default for EvalSpec {
    fn default() -> Self {
        Self {
            rollouts: 16,
            steps: 2000,
            burn_in: 200,
        }
    }
}

/// Monte-Carlo estimate of `J(theta)` for the joint policy `thetas` (one per agent).
pub fn evaluate(env: &Environment, sigma: f64, seed: u64, thetas: &[Theta], spec: EvalSpec) -> f64 {
    assert_eq!(thetas.len(), env.n);
    let mut total = 0.0;
    let mut a = vec![0.0; env.n];
    // Every agent's features at the current state, computed in one batch per step.
    let centres = env.policy_centres.as_flattened();
    let mut psis = vec![[0.0; POLICY_FEATURES]; env.n];
    for k in 0..spec.rollouts {
        let mut rng = rng::stream(seed, Stream::Evaluation(k));
        let mut s: f64 = StandardNormal.sample(&mut rng);
        let mut sum = 0.0;
        for step in 0..spec.burn_in + spec.steps {
            rbf_into(s, centres, psis.as_flattened_mut());
            for i in 0..env.n {
                let eta = policy::mean(&thetas[i], &psis[i]);
                a[i] = policy::sample(eta, sigma, &mut rng);
            }
            if step >= spec.burn_in {
                sum += env.mean_reward(s, &a);
            }
            let xi: f64 = StandardNormal.sample(&mut rng);
            s = env.drift(s, &a) + env.noise_scale() * xi;
        }
        total += sum / spec.steps as f64;
    }
    total / spec.rollouts as f64
}

/// How the direct search runs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SearchSpec {
    /// Gradient iterations.
    pub iterations: usize,
    /// Initial step size of the backtracking ascent.
    pub learning_rate: f64,
    /// Rollouts per gradient (stream `Search`, the same every iteration).
    pub rollouts: usize,
    /// Steps per rollout after the burn-in.
    pub steps: usize,
    /// Burn-in steps.
    pub burn_in: usize,
    /// Truncation of the pathwise gradient: the state's sensitivity to theta is reset every
    /// `horizon` steps (0 = never). The closed loop is expansive for most policies (RBF
    /// slopes summed over N agents), so the untruncated sensitivity explodes and the
    /// fixed-noise objective is rough at small scales; a truncated gradient is a usable
    /// ascent direction.
    pub horizon: usize,
}

impl Default for SearchSpec {
    fn default() -> Self {
        Self {
            iterations: 300,
            learning_rate: 0.05,
            rollouts: 8,
            steps: 600,
            burn_in: 100,
            horizon: 5,
        }
    }
}

/// Pathwise (reparameterised) gradient of the common-random-numbers estimate of `J`
/// with respect to every theta, by forward-mode differentiation through the dynamics.
/// Returns `(J estimate, gradient)`, the gradient flattened agent-major.
///
/// Inside, every per-feature quantity is held feature-major (index `m * n + i`), so each
/// pass over them is one contiguous loop over the agents that the compiler vectorises;
/// only the sums over agents that feed the dynamics stay scalar, in agent order. It is
/// compiled for baseline x86-64 and for AVX2, the copy chosen at run time: the loops are
/// the same IEEE operations in the same order at either width (no fused multiply-add),
/// so both copies give the same bits (ARCHITECTURE.md, "Speed of the core").
#[multiversion(targets("x86_64+avx2"))]
fn pathwise_gradient(
    env: &Environment,
    sigma: f64,
    thetas: &[Theta],
    noise: &[Vec<f64>],
    spec: SearchSpec,
) -> (f64, Vec<f64>) {
    let n = env.n;
    let dim = n * POLICY_FEATURES;
    let sign = env.reward.factor();
    let ks_sum: f64 = env.k.iter().map(|k| k[2]).sum();
    let inv_variance = 1.0 / RBF_VARIANCE;
    let feature_major = |f: &dyn Fn(usize, usize) -> f64| -> Vec<f64> {
        (0..dim).map(|x| f(x % n, x / n)).collect()
    };
    let centres = feature_major(&|i, m| env.policy_centres[i][m]);
    let theta = feature_major(&|i, m| thetas[i][m]);
    // Buffers of one step: the features, the state's sensitivity to theta, the gradient
    // (summed without its constant factor `sign / n`, applied at the end); per agent, its
    // mean, the mean's slope in s (times the variance) and the reward's derivative in its
    // action.
    let (mut psi, mut ds, mut grad) = (vec![0.0; dim], vec![0.0; dim], vec![0.0; dim]);
    let (mut eta, mut deta, mut r_direct) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let mut value = 0.0;
    let per_step = n + 1;
    // Before the last reset of the sensitivity at or before the burn-in, the sensitivity
    // never reaches the gradient: those steps only move the state.
    let track_from = match spec.horizon {
        0 => 0,
        h => spec.burn_in / h * h,
    };
    for rollout in noise {
        let mut s = rollout[0];
        ds.fill(0.0);
        for step in 0..spec.burn_in + spec.steps {
            if spec.horizon > 0 && step % spec.horizon == 0 {
                ds.fill(0.0);
            }
            let z = &rollout[1 + step * per_step..1 + (step + 1) * per_step];
            rbf_into(s, &centres, &mut psi);
            if step < track_from {
                means_into(&theta, &psi, &mut eta);
                let drift_a = (0..n).fold(0.0, |d, i| d + env.b[i] * (eta[i] + sigma * z[i]));
                s = env.phi * s.abs() + drift_a + env.noise_scale() * z[n];
                continue;
            }
            means_and_slopes_into(&theta, &psi, &centres, s, &mut eta, &mut deta);
            let (mut r_coeff_s, mut s_coeff, mut drift_a, mut reward) = (0.0, 0.0, 0.0, 0.0);
            for i in 0..n {
                let a = eta[i] + sigma * z[i];
                let de = deta[i] * inv_variance;
                let [k0, ka, ks] = env.k[i];
                reward += k0 + ka * a * a + ks * s * s;
                r_direct[i] = 2.0 * ka * a;
                r_coeff_s += 2.0 * ka * a * de;
                s_coeff += env.b[i] * de;
                drift_a += env.b[i] * a;
            }
            let alpha = env.phi * s.signum() + s_coeff;
            let counted = step >= spec.burn_in;
            let coeff_ds = r_coeff_s + 2.0 * ks_sum * s;
            let grad_step = counted.then_some((&mut grad[..], &r_direct[..], coeff_ds));
            advance_sensitivity(grad_step, &mut ds, &psi, &env.b, alpha);
            if counted {
                value += sign * reward / n as f64;
            }
            s = env.phi * s.abs() + drift_a + env.noise_scale() * z[n];
        }
    }
    let count = (noise.len() * spec.steps) as f64;
    let scale = sign / n as f64 / count;
    let agent_major =
        (0..dim).map(|x| scale * grad[(x % POLICY_FEATURES) * n + x / POLICY_FEATURES]);
    (value / count, agent_major.collect())
}

/// `eta[i] = sum_m theta[m n + i] psi[m n + i]` (feature-major), summed in feature order.
fn means_into(theta: &[f64], psi: &[f64], eta: &mut [f64]) {
    let n = eta.len();
    eta.fill(0.0);
    for (t, p) in theta.chunks_exact(n).zip(psi.chunks_exact(n)) {
        for (e, (t, p)) in eta.iter_mut().zip(t.iter().zip(p)) {
            *e += t * p;
        }
    }
}

/// [`means_into`] and, in the same pass, `deta[i] = sum_m theta psi (c - s)`: the slope
/// of agent i's mean in s, times the RBF variance (feature-major, in feature order).
fn means_and_slopes_into(
    theta: &[f64],
    psi: &[f64],
    centres: &[f64],
    s: f64,
    eta: &mut [f64],
    deta: &mut [f64],
) {
    let n = eta.len();
    eta.fill(0.0);
    deta.fill(0.0);
    for ((t, p), c) in theta
        .chunks_exact(n)
        .zip(psi.chunks_exact(n))
        .zip(centres.chunks_exact(n))
    {
        for ((e, de), (t, (p, c))) in eta
            .iter_mut()
            .zip(deta.iter_mut())
            .zip(t.iter().zip(p.iter().zip(c)))
        {
            let tp = t * p;
            *e += tp;
            *de += tp * (c - s);
        }
    }
}

/// One pass over the feature-major sensitivity `ds`: with `grad = Some((g, r, c))` the
/// gradient first takes this step's share `r_i psi + c ds`, then the sensitivity moves
/// on, `ds = alpha ds + b_i psi`.
fn advance_sensitivity(
    grad: Option<(&mut [f64], &[f64], f64)>,
    ds: &mut [f64],
    psi: &[f64],
    b: &[f64],
    alpha: f64,
) {
    let n = b.len();
    let (mut grad, r_direct, coeff_ds) = match grad {
        Some((g, r, c)) => (Some(g.chunks_exact_mut(n)), r, c),
        None => (None, &[][..], 0.0),
    };
    for (d, p) in ds.chunks_exact_mut(n).zip(psi.chunks_exact(n)) {
        if let Some(g) = grad.as_mut().and_then(|g| g.next()) {
            for ((g, d), (p, r)) in g.iter_mut().zip(&*d).zip(p.iter().zip(r_direct)) {
                *g += r * p + coeff_ds * d;
            }
        }
        for ((d, p), b) in d.iter_mut().zip(p).zip(b) {
            *d = alpha * *d + b * p;
        }
    }
}

/// Result of the direct search.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SearchResult {
    /// The best policy found (one theta per agent).
    pub thetas: Vec<Theta>,
    /// Its J on the search noise (not the evaluation noise).
    pub j_search: f64,
}

/// Direct search for the best linear policy: Adam ascent along the truncated pathwise
/// gradient of the common-random-numbers estimate of J (rollouts from [`Stream::Search`]
/// of `seed`, the same noise every iteration), with the box projection; the best iterate
/// on that fixed-noise objective is returned.
pub fn best_linear_policy(
    env: &Environment,
    sigma: f64,
    theta_max: f64,
    seed: u64,
    spec: SearchSpec,
) -> SearchResult {
    let n = env.n;
    let mut rng: StreamRng = rng::stream(seed, Stream::Search);
    let len = 1 + (spec.burn_in + spec.steps) * (n + 1);
    let noise: Vec<Vec<f64>> = (0..spec.rollouts)
        .map(|_| (0..len).map(|_| StandardNormal.sample(&mut rng)).collect())
        .collect();
    let dim = n * POLICY_FEATURES;
    let mut thetas = vec![[0.0; POLICY_FEATURES]; n];
    let (mut m1, mut m2) = (vec![0.0; dim], vec![0.0; dim]);
    let (b1, b2, eps) = (0.9, 0.999, 1e-8);
    let mut best = (f64::NEG_INFINITY, thetas.clone());
    for it in 1..=spec.iterations + 1 {
        let (j, g) = pathwise_gradient(env, sigma, &thetas, &noise, spec);
        if j > best.0 {
            best = (j, thetas.clone());
        }
        if it > spec.iterations || !g.iter().all(|x| x.is_finite()) {
            break;
        }
        for idx in 0..dim {
            m1[idx] = b1 * m1[idx] + (1.0 - b1) * g[idx];
            m2[idx] = b2 * m2[idx] + (1.0 - b2) * g[idx] * g[idx];
            let mh = m1[idx] / (1.0 - b1.powi(it as i32));
            let vh = m2[idx] / (1.0 - b2.powi(it as i32));
            let th = &mut thetas[idx / POLICY_FEATURES][idx % POLICY_FEATURES];
            *th = (*th + spec.learning_rate * mh / (vh.sqrt() + eps)).clamp(-theta_max, theta_max);
        }
    }
    SearchResult {
        thetas: best.1,
        j_search: best.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RunConfig;

    #[test]
    fn evaluation_is_deterministic_and_pathwise_gradient_matches_finite_differences() {
        let cfg = RunConfig {
            n: 3,
            ..RunConfig::default()
        };
        let env = Environment::draw(&cfg);
        let thetas = vec![[0.3, -0.2, 0.1, 0.0, -0.5]; 3];
        let spec = EvalSpec {
            rollouts: 2,
            steps: 200,
            burn_in: 20,
        };
        assert_eq!(
            evaluate(&env, 0.1, 1, &thetas, spec),
            evaluate(&env, 0.1, 1, &thetas, spec)
        );
        let search = SearchSpec {
            rollouts: 2,
            steps: 50,
            burn_in: 5,
            horizon: 0,
            ..SearchSpec::default()
        };
        let mut rng = rng::stream(4, Stream::Search);
        let noise: Vec<Vec<f64>> = (0..2)
            .map(|_| {
                (0..1 + 55 * 4)
                    .map(|_| StandardNormal.sample(&mut rng))
                    .collect()
            })
            .collect();
        let (_, g) = pathwise_gradient(&env, 0.1, &thetas, &noise, search);
        let h = 1e-6;
        for idx in [0, 4, 7, 13] {
            let mut plus = thetas.clone();
            plus[idx / 5][idx % 5] += h;
            let mut minus = thetas.clone();
            minus[idx / 5][idx % 5] -= h;
            let fd = (pathwise_gradient(&env, 0.1, &plus, &noise, search).0
                - pathwise_gradient(&env, 0.1, &minus, &noise, search).0)
                / (2.0 * h);
            assert!(
                (fd - g[idx]).abs() < 1e-5 * (1.0 + fd.abs()),
                "coordinate {idx}: {} vs {fd}",
                g[idx]
            );
        }
    }

    #[test]
    fn direct_search_beats_the_zero_policy() {
        let cfg = RunConfig {
            n: 4,
            ..RunConfig::default()
        };
        let env = Environment::draw(&cfg);
        let spec = SearchSpec {
            iterations: 60,
            rollouts: 4,
            steps: 300,
            ..SearchSpec::default()
        };
        let found = best_linear_policy(&env, cfg.sigma, cfg.theta_max, cfg.seed, spec);
        let e = EvalSpec {
            rollouts: 8,
            steps: 1000,
            burn_in: 100,
        };
        let j0 = evaluate(&env, cfg.sigma, cfg.seed, &[[0.0; 5]; 4], e);
        let js = evaluate(&env, cfg.sigma, cfg.seed, &found.thetas, e);
        assert!(js > j0, "search J {js} vs J(0) {j0}");
        assert!(
            found
                .thetas
                .iter()
                .flatten()
                .all(|t| t.abs() <= cfg.theta_max)
        );
    }
}
