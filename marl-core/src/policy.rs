//! Agent i's Gaussian linear policy `a_i ~ N(theta_i·psi_i(s), sigma^2)` and its projection.

use rand_distr::{Distribution, StandardNormal};

use crate::env::{Environment, POLICY_FEATURES};
use crate::features::rbf_vector;
use crate::rng::StreamRng;

/// Policy parameters of one agent.
pub type Theta = [f64; POLICY_FEATURES];

/// `psi_i(s)`: agent i's policy features.
pub fn psi(env: &Environment, i: usize, s: f64) -> Theta {
    rbf_vector(s, &env.policy_centres[i])
}

/// `eta_i(s) = theta_i · psi_i(s)`.
pub fn mean(theta: &Theta, psi: &Theta) -> f64 {
    theta.iter().zip(psi).map(|(t, p)| t * p).sum()
}

/// Samples `a = eta + sigma * z` with one standard normal draw from `rng`.
pub fn sample(eta: f64, sigma: f64, rng: &mut StreamRng) -> f64 {
    let z: f64 = StandardNormal.sample(rng);
    eta + sigma * z
}

/// Projection `Gamma` of Assumption 2: clip every coordinate to `[-max, max]`.
pub fn project(theta: &mut Theta, max: f64) {
    for t in theta.iter_mut() {
        *t = t.clamp(-max, max);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_keeps_theta_in_the_box() {
        let mut t = [12.0, -30.0, 0.5, f64::MAX, -10.0];
        project(&mut t, 10.0);
        assert_eq!(t, [10.0, -10.0, 0.5, 10.0, -10.0]);
        assert!(t.iter().all(|x| x.abs() <= 10.0));
    }
}
