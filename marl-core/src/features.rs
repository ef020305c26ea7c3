//! Gaussian radial basis functions, the only feature primitive of the paper.
//!
//! Every RBF value of a run goes through one exponential, [`exp`], evaluated four lanes at
//! a time by [`rbf_into`] and [`exp_in_place`] and one lane at a time by [`rbf`]. All paths
//! run the same operations ([`exp4`]), so a value has the same bits whichever path
//! computed it (tested), and with no fused multiply-add in the default target it has the
//! same bits on every x86-64 machine.
//!
//! The exponential is table-driven: `x = (256 m + j) ln2/256 + r` with `|r| <= ln2/512`,
//! so `e^x = 2^m * 2^(j/256) * e^r`, with `2^(j/256)` from a 256-entry table (each entry
//! the nearest double, `scripts/exp-table.py`) and `e^r - 1` from its degree-4 Taylor
//! polynomial (truncation below 4e-17 relative on that interval). It is about twice as
//! fast as the degree-13 polynomial of `wide` it replaced (docs/PERFORMANCE.md). Its error
//! against the correctly rounded `f64::exp` on the arguments an RBF can take (`[-745, 0]`)
//! is at most 2 ulp (measured over 10^6 arguments by the test below; results below
//! `exp(-708.39)`, subnormal or zero in `f64::exp`, are 0).

use wide::f64x4;

use crate::linalg::Lanes;

use crate::exp_table::EXP2_TABLE;

/// Variance of every RBF of the paper (policy and critic features): 0.1.
pub const RBF_VARIANCE: f64 = 0.1;

/// The scale of the RBF exponent: `-(s - c)^2 * RBF_GAIN`.
const RBF_GAIN: f64 = 1.0 / (2.0 * RBF_VARIANCE);

/// `e^x` in four lanes: the exponential every RBF uses (see the module docs). Exact to
/// 2 ulp on `(-708.39, 708.39)`; 0 at or below -708.39 and for NaN. Above 708.39 the
/// result is not `e^x` (the exponent field overflows): RBF arguments are never positive.
#[inline]
pub fn exp4(x: f64x4) -> f64x4 {
    exp_lanes::<f64x4>((), x)
}

/// [`exp4`] in either four-lane form of [`linalg`]: the same operations, the same bits.
#[inline(always)]
pub fn exp_lanes<L: Lanes>(isa: L::Isa, x: L) -> L {
    // 256 / ln 2, and ln 2 / 256 split so that k * L_HI is exact for |k| < 2^35.
    const INV_L: f64 = 256.0 / std::f64::consts::LN_2;
    const L_HI: f64 = 0.693145751953125 / 256.0;
    const L_LO: f64 = 1.428_606_820_309_417_3e-6 / 256.0;
    // 1.5 * 2^52: adding it rounds to an integer held in the low mantissa bits.
    const SHIFTER: f64 = 6_755_399_441_055_744.0;
    let c = |v: f64| L::splat(isa, v);
    let kt = x * c(INV_L) + c(SHIFTER);
    let k = kt - c(SHIFTER);
    let r = x - k * c(L_HI);
    let r = r - k * c(L_LO);
    // e^r - 1 = r + r^2 (1/2 + r (1/6 + r/24)), |r| <= ln2/512 (+ rounding).
    let q = r * c(1.0 / 24.0) + c(1.0 / 6.0);
    let q = q * r + c(0.5);
    let p = r + (r * r) * q;
    // The low bits of kt's mantissa are k = 256 m + j (two's complement).
    let t = kt
        .to_array()
        .map(|v| f64::from_bits(EXP2_TABLE[(v.to_bits() & 255) as usize]));
    let t = L::from_array(isa, t);
    // 2^m: (k - j) << 44 is m << 52 (the shifter's own bits shift out), added to y's
    // exponent field; y is in (0.997, 2) and m >= -1022 on the accepted range, with
    // j >= 4 where m = -1022, so the result stays normal. 0 where x <= -708.39 or x is
    // NaN.
    L::scale_exp(kt, t + t * p, x)
}

/// `e^x`, the one-lane form of [`exp4`] (the same bits).
#[inline]
pub fn exp(x: f64) -> f64 {
    exp4(f64x4::splat(x)).to_array()[0]
}

/// `exp` of every entry of `xs`, in place, four lanes at a time (same bits as [`exp`]).
pub fn exp_in_place(xs: &mut [f64]) {
    exp_in_place_forms(xs)
}

crate::linalg::wide_form!(exp_in_place_forms(xs: &mut [f64]), len xs.len(), |isa: L| exp_in_place_in::<L>(isa, xs));

/// [`exp_in_place`] in the form `L`.
#[inline(always)]
pub(crate) fn exp_in_place_in<L: Lanes>(isa: L::Isa, xs: &mut [f64]) {
    let mut x4 = xs.chunks_exact_mut(4);
    for x in &mut x4 {
        let e = exp_lanes::<L>(isa, L::from_array(isa, [x[0], x[1], x[2], x[3]]));
        x.copy_from_slice(&e.to_array());
    }
    for x in x4.into_remainder() {
        *x = exp(*x);
    }
}

/// The exponent of [`rbf`]: `-(s - c)^2 / (2 * 0.1)`.
#[inline]
pub fn rbf_arg(s: f64, c: f64) -> f64 {
    let d = s - c;
    -(d * d) * RBF_GAIN
}

/// `exp(-(s - c)^2 / (2 * 0.1))`.
#[inline]
pub fn rbf(s: f64, c: f64) -> f64 {
    exp(rbf_arg(s, c))
}

/// Derivative of [`rbf`] in `s`.
#[inline]
pub fn rbf_ds(s: f64, c: f64) -> f64 {
    -(s - c) / RBF_VARIANCE * rbf(s, c)
}

/// `out[k] = rbf(s, centres[k])` for every k, four lanes at a time (same bits as [`rbf`]).
pub fn rbf_into(s: f64, centres: &[f64], out: &mut [f64]) {
    assert_eq!(centres.len(), out.len(), "one output per centre");
    rbf_into_forms(s, centres, out)
}

crate::linalg::wide_form!(
    rbf_into_forms(s: f64, centres: &[f64], out: &mut [f64]), len out.len(),
    |isa: L| rbf_into_in::<L>(isa, s, centres, out)
);

/// [`rbf_into`] in the form `L`.
#[inline(always)]
pub(crate) fn rbf_into_in<L: Lanes>(isa: L::Isa, s: f64, centres: &[f64], out: &mut [f64]) {
    let sv = L::splat(isa, s);
    let gain = L::splat(isa, RBF_GAIN);
    let zero = L::splat(isa, 0.0);
    let mut c4 = centres.chunks_exact(4);
    let mut o4 = out.chunks_exact_mut(4);
    for (c, o) in (&mut c4).zip(&mut o4) {
        let d = sv - L::from_array(isa, [c[0], c[1], c[2], c[3]]);
        // 0 - d² is -d² bit for bit but at d = 0 (+0 for -0), where both give e^0 = 1.
        let e = exp_lanes::<L>(isa, zero - (d * d) * gain).to_array();
        o.copy_from_slice(&e);
    }
    for (c, o) in c4.remainder().iter().zip(o4.into_remainder()) {
        *o = rbf(s, *c);
    }
}

/// `[rbf(s, c) for c in centres]`.
pub fn rbf_vector<const M: usize>(s: f64, centres: &[f64; M]) -> [f64; M] {
    let mut out = [0.0; M];
    rbf_into(s, centres, &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn rbf_peaks_at_its_centre_and_its_derivative_matches_a_finite_difference() {
        assert_eq!(rbf(0.3, 0.3), 1.0);
        assert!(rbf(1.3, 0.3) < rbf(0.8, 0.3));
        let h = 1e-6;
        let fd = (rbf(0.7 + h, 0.2) - rbf(0.7 - h, 0.2)) / (2.0 * h);
        assert!((fd - rbf_ds(0.7, 0.2)).abs() < 1e-8);
    }

    /// Distance in units in the last place between two positive finite doubles.
    fn ulps(a: f64, b: f64) -> u64 {
        a.to_bits().abs_diff(b.to_bits())
    }

    #[test]
    fn the_exponential_is_within_2_ulp_of_std_on_every_rbf_argument() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut worst = (0, 0.0);
        for k in 0..1_000_000 {
            // Half the arguments where RBFs live in practice (|s - c| < 3), half anywhere.
            let x: f64 = if k % 2 == 0 {
                rng.random_range(-45.0..=0.0)
            } else {
                rng.random_range(-708.0..=0.0)
            };
            let u = ulps(exp(x), x.exp());
            if u > worst.0 {
                worst = (u, x);
            }
        }
        assert!(worst.0 <= 2, "{} ulp at x = {}", worst.0, worst.1);
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-800.0), 0.0);
        assert_eq!(exp(f64::NEG_INFINITY), 0.0);
        assert_eq!(exp(f64::NAN), 0.0);
        assert!(ulps(exp(700.0), 700f64.exp()) <= 2);
        assert!(ulps(exp(-708.3), (-708.3f64).exp()) <= 2);
        // Sums of the features of a 20-agent step are unchanged to 1e-15 relative.
        let centres: Vec<f64> = (0..100).map(|_| rng.random()).collect();
        let ours: f64 = centres.iter().map(|&c| rbf(0.4, c)).sum();
        let std: f64 = centres
            .iter()
            .map(|&c| (-(0.4 - c) * (0.4 - c) * 5.0).exp())
            .sum();
        assert!((ours - std).abs() <= 1e-15 * std, "{ours} vs {std}");
    }

    #[test]
    fn the_table_holds_two_to_the_j_over_256() {
        for (j, &bits) in EXP2_TABLE.iter().enumerate() {
            let exact = (j as f64 / 256.0).exp2();
            assert!(ulps(f64::from_bits(bits), exact) <= 1, "entry {j}");
        }
        // Lanes are independent: four different arguments give each one's own value.
        let xs = [-0.3, -700.0, 0.0, -12.5];
        let four = exp4(f64x4::from(xs)).to_array();
        for (x, e) in xs.iter().zip(four) {
            assert_eq!(e.to_bits(), exp(*x).to_bits());
        }
    }

    #[test]
    fn four_lanes_and_one_lane_give_the_same_bits() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for len in [0, 1, 3, 4, 5, 9, 17, 100] {
            let centres: Vec<f64> = (0..len).map(|_| rng.random_range(-2.0..3.0)).collect();
            let s = rng.random_range(-4.0..4.0);
            let mut out = vec![0.0; len];
            rbf_into(s, &centres, &mut out);
            for (o, c) in out.iter().zip(&centres) {
                assert_eq!(o.to_bits(), rbf(s, *c).to_bits(), "len {len} s {s} c {c}");
            }
            let mut args: Vec<f64> = centres.iter().map(|&c| rbf_arg(s, c)).collect();
            exp_in_place(&mut args);
            assert!(
                args.iter()
                    .zip(&out)
                    .all(|(a, o)| a.to_bits() == o.to_bits())
            );
        }
    }

    /// The AVX2 form (vectors of `WIDE_FROM` entries or more on a CPU with AVX2) and the
    /// baseline form of the exponential and of the RBFs give the same bits, edge cases
    /// included (the cut-off at -708.39, NaN, signed zeros, a centre hit exactly).
    #[test]
    fn the_avx2_form_of_the_exponential_has_the_bits_of_the_baseline_form() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut xs: Vec<f64> = (0..100_003)
            .map(|_| rng.random_range(-745.0..0.0))
            .collect();
        xs.extend([
            0.0,
            -0.0,
            -708.39,
            -708.389_999_999,
            -708.390_000_001,
            f64::NAN,
            -1e-300,
            -745.2,
            f64::NEG_INFINITY,
            -1e-17,
        ]);
        let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        let (mut fast, mut slow) = (xs.clone(), xs.clone());
        exp_in_place(&mut fast);
        exp_in_place_in::<f64x4>((), &mut slow);
        assert_eq!(bits(&fast), bits(&slow));
        let centres: Vec<f64> = (0..1001).map(|_| rng.random_range(-1.0..3.0)).collect();
        for s in [-1.0, 0.0, 0.3, 2.9, 5.0, centres[17]] {
            let (mut fast, mut slow) = (vec![0.0; 1001], vec![0.0; 1001]);
            rbf_into(s, &centres, &mut fast);
            rbf_into_in::<f64x4>((), s, &centres, &mut slow);
            assert_eq!(bits(&fast), bits(&slow), "s = {s}");
        }
    }
}
