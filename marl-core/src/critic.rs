//! The critic `Q(s, a; w) = w · phi(s, a)` as a pluggable feature map (Assumption 5).
//!
//! A [`CriticPoint`] is `phi` at one `(s, a, means)` together with what the EPG gradient
//! needs, computed once and shared: in the simulator by every agent, in a daemon by the
//! round's TD step and actor step. It is a pure function of the observation message, so
//! every process that computes it gets the same bits.

use nalgebra::DVector;

use crate::config::CriticPreset;
use crate::env::{Environment, PAPER_K, POLICY_FEATURES};
use crate::features::rbf;
use crate::policy::{Theta, psi};

/// Number of state-value RBFs of the `compat` preset.
pub const COMPAT_STATE_FEATURES: usize = 9;

/// Centres of the `compat` state basis `rho(s)`: `linspace(-1, 3, 9)`.
pub fn compat_state_centres() -> [f64; COMPAT_STATE_FEATURES] {
    std::array::from_fn(|k| -1.0 + 0.5 * k as f64)
}

/// Dimension K of the critic parameter for `n` agents.
pub fn dim(preset: CriticPreset, n: usize) -> usize {
    match preset {
        CriticPreset::Paper => PAPER_K,
        CriticPreset::Compat => POLICY_FEATURES * n + COMPAT_STATE_FEATURES,
    }
}

/// `phi(s, a)` and the pieces of `dQ/da` at one point.
#[derive(Clone, Debug)]
pub struct CriticPoint {
    /// The state.
    pub s: f64,
    /// The feature vector `phi(s, a)`, length K.
    pub phi: DVector<f64>,
    cache: GradCache,
}

#[derive(Clone, Debug)]
enum GradCache {
    Paper {
        /// `E(s) a`, length N.
        ea: Vec<f64>,
        /// `E(s)_{ii}`.
        e_diag: Vec<f64>,
        /// The joint action the point was taken at.
        a: Vec<f64>,
        /// `F(s)`, N×(K-2) row-major.
        f: Vec<f64>,
    },
    Compat {
        /// `psi_j(s)` for every agent j.
        psi: Vec<Theta>,
    },
}

/// Computes the critic point at state `s`, joint action `a`, and the policy means
/// `means[j] = eta_j(s)` of the policies that drew `a` (only `compat` reads them).
pub fn point(
    env: &Environment,
    preset: CriticPreset,
    sigma: f64,
    s: f64,
    a: &[f64],
    means: &[f64],
) -> CriticPoint {
    let n = env.n;
    assert!(
        a.len() == n && means.len() == n,
        "one action and one mean per agent"
    );
    match preset {
        CriticPreset::Paper => {
            let e_row = |j: usize, l: usize| rbf(s, env.e_centres[j * n + l]);
            let mut ea = vec![0.0; n];
            let mut e_diag = vec![0.0; n];
            for j in 0..n {
                let mut acc = 0.0;
                for l in 0..n {
                    let e = e_row(j, l);
                    if l == j {
                        e_diag[j] = e;
                    }
                    acc += e * a[l];
                }
                ea[j] = acc;
            }
            let quad: f64 = a.iter().zip(&ea).map(|(x, y)| x * y).sum();
            let m = PAPER_K - 2;
            let f: Vec<f64> = env.f_centres.iter().map(|&c| rbf(s, c)).collect();
            let mut phi = DVector::zeros(PAPER_K);
            phi[0] = quad;
            for l in 0..m {
                phi[1 + l] = (0..n).map(|j| f[j * m + l] * a[j]).sum();
            }
            phi[PAPER_K - 1] = 1.0;
            CriticPoint {
                s,
                phi,
                cache: GradCache::Paper {
                    ea,
                    e_diag,
                    a: a.to_vec(),
                    f,
                },
            }
        }
        CriticPreset::Compat => {
            let k = dim(preset, n);
            let mut phi = DVector::zeros(k);
            let psis: Vec<Theta> = (0..n).map(|j| psi(env, j, s)).collect();
            for j in 0..n {
                let scale = (a[j] - means[j]) / sigma;
                for (m, p) in psis[j].iter().enumerate() {
                    phi[j * POLICY_FEATURES + m] = scale * p;
                }
            }
            for (m, c) in compat_state_centres().iter().enumerate() {
                phi[n * POLICY_FEATURES + m] = rbf(s, *c);
            }
            CriticPoint {
                s,
                phi,
                cache: GradCache::Compat { psi: psis },
            }
        }
    }
}

impl CriticPoint {
    /// `Q(s, a; w)`.
    pub fn q(&self, w: &DVector<f64>) -> f64 {
        self.phi.dot(w)
    }

    /// Corollary 1: `dQ/da_i (s, a_i = eta_i, a_{-i} = a^{-i}; w)`.
    ///
    /// `paper`: `2 w1 [E(s) ã]_i + F_i(s)·w[2..K-1]` with `ã = a` except `ã_i = eta_i`.
    /// `compat`: `psi_i(s)·w[block i] / sigma` (Q is linear in `a_i`).
    pub fn dq_da(&self, i: usize, eta_i: f64, w: &DVector<f64>, sigma: f64) -> f64 {
        match &self.cache {
            GradCache::Paper { ea, e_diag, a, f } => {
                let m = PAPER_K - 2;
                let e_tilde_i = ea[i] + e_diag[i] * (eta_i - a[i]);
                let lin: f64 = (0..m).map(|l| f[i * m + l] * w[1 + l]).sum();
                2.0 * w[0] * e_tilde_i + lin
            }
            GradCache::Compat { psi } => {
                let block = w.rows(i * POLICY_FEATURES, POLICY_FEATURES);
                psi[i]
                    .iter()
                    .zip(block.iter())
                    .map(|(p, w)| p * w)
                    .sum::<f64>()
                    / sigma
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RunConfig;
    use rand::{Rng, SeedableRng};

    fn setup(n: usize) -> (Environment, Vec<f64>, Vec<f64>, rand_chacha::ChaCha8Rng) {
        let env = Environment::draw(&RunConfig {
            n,
            ..RunConfig::default()
        });
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let a = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let m = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        (env, a, m, rng)
    }

    #[test]
    fn dimensions_match_the_presets() {
        assert_eq!(dim(CriticPreset::Paper, 20), 5);
        assert_eq!(dim(CriticPreset::Compat, 20), 109);
        let (env, a, m, _) = setup(4);
        assert_eq!(
            point(&env, CriticPreset::Compat, 0.1, 0.3, &a, &m)
                .phi
                .len(),
            29
        );
    }

    #[test]
    fn corollary_1_gradient_equals_a_finite_difference_of_q() {
        let (env, a, m, mut rng) = setup(6);
        let sigma = 0.1;
        for preset in [CriticPreset::Paper, CriticPreset::Compat] {
            let k = dim(preset, 6);
            let w = DVector::from_fn(k, |_, _| rng.random_range(-2.0..2.0));
            for s in [-0.7, 0.2, 1.4] {
                for i in 0..6 {
                    let eta = 0.37 - 0.1 * i as f64;
                    let p = point(&env, preset, sigma, s, &a, &m);
                    let g = p.dq_da(i, eta, &w, sigma);
                    let h = 1e-5;
                    let q_at = |x: f64| {
                        let mut b = a.clone();
                        b[i] = x;
                        point(&env, preset, sigma, s, &b, &m).q(&w)
                    };
                    let fd = (q_at(eta + h) - q_at(eta - h)) / (2.0 * h);
                    assert!(
                        (g - fd).abs() < 1e-6 * (1.0 + fd.abs()),
                        "{preset} s={s} i={i}: {g} vs {fd}"
                    );
                }
            }
        }
    }

    #[test]
    fn epg_equals_a_monte_carlo_estimate_of_the_integral_in_eq_11() {
        // I = E_{a_i ~ N(eta, sigma^2)} [ (a_i - eta)/sigma^2 * psi_i(s) * Q(s, a_i, a_{-i}) ]
        // must equal psi_i(s) * dQ/da_i at a_i = eta (Corollary 1).
        let (env, a, m, mut rng) = setup(5);
        let sigma = 0.3;
        let (s, i, eta) = (0.4, 2, 0.25);
        for preset in [CriticPreset::Paper, CriticPreset::Compat] {
            let w = DVector::from_fn(dim(preset, 5), |_, _| rng.random_range(-2.0..2.0));
            let closed = point(&env, preset, sigma, s, &a, &m).dq_da(i, eta, &w, sigma);
            let samples = 400_000;
            let (mut sum, mut sum2) = (0.0, 0.0);
            let mut explore = crate::rng::stream(11, crate::rng::Stream::Exploration(0));
            for _ in 0..samples {
                let x = crate::policy::sample(eta, sigma, &mut explore);
                let mut b = a.clone();
                b[i] = x;
                let v = (x - eta) / (sigma * sigma) * point(&env, preset, sigma, s, &b, &m).q(&w);
                sum += v;
                sum2 += v * v;
            }
            let mean = sum / samples as f64;
            let se = ((sum2 / samples as f64 - mean * mean) / samples as f64).sqrt();
            // psi_i(s) multiplies both sides identically; compare the scalar part.
            assert!(
                (mean - closed).abs() < 4.0 * se,
                "{preset}: MC {mean} ± {se} vs closed form {closed}"
            );
        }
    }
}
