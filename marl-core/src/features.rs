//! Gaussian radial basis functions, the only feature primitive of the paper.

/// Variance of every RBF of the paper (policy and critic features): 0.1.
pub const RBF_VARIANCE: f64 = 0.1;

/// `exp(-(s - c)^2 / (2 * 0.1))`.
#[inline]
pub fn rbf(s: f64, c: f64) -> f64 {
    let d = s - c;
    (-(d * d) / (2.0 * RBF_VARIANCE)).exp()
}

/// Derivative of [`rbf`] in `s`.
#[inline]
pub fn rbf_ds(s: f64, c: f64) -> f64 {
    -(s - c) / RBF_VARIANCE * rbf(s, c)
}

/// `[rbf(s, c) for c in centres]`.
pub fn rbf_vector<const M: usize>(s: f64, centres: &[f64; M]) -> [f64; M] {
    std::array::from_fn(|k| rbf(s, centres[k]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rbf_peaks_at_its_centre_and_its_derivative_matches_a_finite_difference() {
        assert_eq!(rbf(0.3, 0.3), 1.0);
        assert!(rbf(1.3, 0.3) < rbf(0.8, 0.3));
        let h = 1e-6;
        let fd = (rbf(0.7 + h, 0.2) - rbf(0.7 - h, 0.2)) / (2.0 * h);
        assert!((fd - rbf_ds(0.7, 0.2)).abs() < 1e-8);
    }
}
