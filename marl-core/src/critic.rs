//! The critic `Q(s, a; w) = w · phi(s, a)` as a pluggable feature map (Assumption 5).
//!
//! A [`CriticPoint`] is `phi` at one `(s, a, means)` together with what the EPG gradient
//! needs, computed once and shared: in the simulator by every agent, in a daemon by the
//! round's TD step and actor step. It is a pure function of the observation message, so
//! every process that computes it gets the same bits.

use std::sync::Arc;

use nalgebra::DVector;

use crate::config::CriticPreset;
use crate::env::{Environment, PAPER_K, POLICY_FEATURES};
use crate::features::{self, rbf_into};
use crate::linalg;
use crate::model::Model;
use crate::policy::Theta;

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
        /// The upper triangle of `E(s)`, row by row (a buffer of the computation).
        tri: Vec<f64>,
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
    let mut p = CriticPoint::empty(preset, env.n);
    p.recompute(env, preset, sigma, s, a, means);
    p
}

/// The critic points of consecutive rounds without building one per round: round k's is
/// recomputed in the one round k-2 used, which no agent holds any more (an agent keeps
/// only its previous round's), so `Arc::make_mut` does not copy. If one is still held
/// (an agent skipped a round), it copies: the values are right either way.
#[derive(Clone, Debug)]
pub struct RoundPoints([Arc<CriticPoint>; 2]);

impl RoundPoints {
    /// Two empty points for `preset` at `n` agents.
    pub fn new(preset: CriticPreset, n: usize) -> Self {
        Self([
            Arc::new(CriticPoint::empty(preset, n)),
            Arc::new(CriticPoint::empty(preset, n)),
        ])
    }

    /// The point of `round` at `(s, a, means)`: `model.point(s, a, means)`, shared.
    pub fn at(
        &mut self,
        model: &Model,
        round: u64,
        s: f64,
        a: &[f64],
        means: &[f64],
    ) -> Arc<CriticPoint> {
        let slot = &mut self.0[(round % 2) as usize];
        Arc::make_mut(slot).recompute(&model.env, model.cfg.critic, model.cfg.sigma, s, a, means);
        slot.clone()
    }
}

impl CriticPoint {
    /// A point of the right shape for `preset` and `n` agents, to [`Self::recompute`].
    pub fn empty(preset: CriticPreset, n: usize) -> Self {
        let cache = match preset {
            CriticPreset::Paper => GradCache::Paper {
                ea: vec![0.0; n],
                e_diag: vec![0.0; n],
                a: vec![0.0; n],
                f: vec![0.0; n * (PAPER_K - 2)],
                tri: Vec::with_capacity(n * (n + 1) / 2),
            },
            CriticPreset::Compat => GradCache::Compat {
                psi: vec![[0.0; POLICY_FEATURES]; n],
            },
        };
        Self {
            s: 0.0,
            phi: DVector::zeros(dim(preset, n)),
            cache,
        }
    }

    /// [`point`] in place: the same values, and no allocation when this point already
    /// has the shape of `preset` at `env.n` agents.
    pub fn recompute(
        &mut self,
        env: &Environment,
        preset: CriticPreset,
        sigma: f64,
        s: f64,
        a: &[f64],
        means: &[f64],
    ) {
        let n = env.n;
        assert!(
            a.len() == n && means.len() == n,
            "one action and one mean per agent"
        );
        let fits = self.phi.len() == dim(preset, n)
            && match (&self.cache, preset) {
                (GradCache::Paper { ea, .. }, CriticPreset::Paper) => ea.len() == n,
                (GradCache::Compat { psi }, CriticPreset::Compat) => psi.len() == n,
                _ => false,
            };
        if !fits {
            *self = Self::empty(preset, n);
        }
        self.s = s;
        let phi = self.phi.as_mut_slice();
        match &mut self.cache {
            GradCache::Paper {
                ea,
                e_diag,
                a: at,
                f,
                tri,
            } => {
                // E(s) is symmetric: its upper triangle, row by row, packed into one
                // buffer so that the exponentials run four lanes at a time; then
                // E(s) a from the triangle (row j's sum, and column j's share of the rows
                // below, in one pass per row).
                tri.clear();
                for j in 0..n {
                    let row = &env.e_centres[j * n + j..(j + 1) * n];
                    tri.extend(row.iter().map(|&c| features::rbf_arg(s, c)));
                }
                features::exp_in_place(tri);
                ea.fill(0.0);
                let mut at_row = 0;
                for j in 0..n {
                    let row = &tri[at_row..at_row + n - j];
                    at_row += n - j;
                    e_diag[j] = row[0];
                    let aj = a[j];
                    // The row's off-diagonal part adds e_jl a_j to ea[l] (l > j).
                    linalg::axpy(&mut ea[j + 1..], aj, &row[1..]);
                    ea[j] += row[0] * aj + linalg::dot(&row[1..], &a[j + 1..]);
                }
                phi[0] = linalg::dot(a, ea);
                let m = PAPER_K - 2;
                rbf_into(s, &env.f_centres, f);
                for l in 0..m {
                    phi[1 + l] = (0..n).map(|j| f[j * m + l] * a[j]).sum();
                }
                phi[PAPER_K - 1] = 1.0;
                at.copy_from_slice(a);
            }
            GradCache::Compat { psi } => {
                rbf_into(s, env.policy_centres.as_flattened(), psi.as_flattened_mut());
                for j in 0..n {
                    let scale = (a[j] - means[j]) / sigma;
                    let block = &mut phi[j * POLICY_FEATURES..(j + 1) * POLICY_FEATURES];
                    for (x, p) in block.iter_mut().zip(&psi[j]) {
                        *x = scale * p;
                    }
                }
                rbf_into(s, &compat_state_centres(), &mut phi[n * POLICY_FEATURES..]);
            }
        }
    }

    /// `Q(s, a; w)`.
    pub fn q(&self, w: &DVector<f64>) -> f64 {
        linalg::dot(self.phi.as_slice(), w.as_slice())
    }

    /// Corollary 1: `dQ/da_i (s, a_i = eta_i, a_{-i} = a^{-i}; w)`.
    ///
    /// `paper`: `2 w1 [E(s) ã]_i + F_i(s)·w[2..K-1]` with `ã = a` except `ã_i = eta_i`.
    /// `compat`: `psi_i(s)·w[block i] / sigma` (Q is linear in `a_i`).
    pub fn dq_da(&self, i: usize, eta_i: f64, w: &DVector<f64>, sigma: f64) -> f64 {
        match &self.cache {
            GradCache::Paper {
                ea, e_diag, a, f, ..
            } => {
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
