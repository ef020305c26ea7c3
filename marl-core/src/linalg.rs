//! The few vector kernels a round is made of, over contiguous `f64` slices.
//!
//! Each loop has a fixed shape over four-lane vectors: element-wise loops over four
//! coordinates at a time, and reductions over [`LANES`] independent partial sums combined
//! in a fixed order at the end. A reduction's result therefore depends only on the inputs
//! and their length, never on the instruction set, so every process of a run computes
//! the same bits.
//!
//! Each kernel is written once, generic over [`Lanes`], and runs in one of two forms:
//! baseline x86-64 (`wide::f64x4`, two SSE2 registers), or, on a CPU with AVX2 and
//! vectors of at least [`WIDE_FROM`] entries, one 256-bit register (`pulp`'s `V3` token,
//! detected once at run time). Only additions, subtractions and multiplications are
//! used, never a fused multiply-add, so the two forms take the same IEEE operations in
//! the same order and give the same bits (tested for every kernel): a field board
//! without AVX and a workstation with it compute the same run.

#[cfg(target_arch = "x86_64")]
use pulp::{Simd, x86::V3};
use std::ops::{Add, AddAssign, Mul, Sub};
use wide::{CmpGt, f64x4, u64x4};

/// Independent partial sums of a reduction (two four-lane vectors).
pub const LANES: usize = 8;

/// The shortest vector worth the AVX2 form: entering it costs a call, which the paper
/// critic's five coordinates would not repay.
pub const WIDE_FROM: usize = 32;

/// Four `f64` lanes: element-wise `+`, `-`, `*`, and conversions from and to arrays.
pub trait Lanes:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + AddAssign
{
    /// The proof that the instructions are available (`()` for the baseline).
    type Isa: Copy;
    /// Every lane `x`.
    fn splat(isa: Self::Isa, x: f64) -> Self;
    /// The four lanes of `x`.
    fn from_array(isa: Self::Isa, x: [f64; 4]) -> Self;
    /// The lanes as an array.
    fn to_array(self) -> [f64; 4];
    /// The exponential's last step (`features::exp_lanes`): `y * 2^m` with `m` from the
    /// low mantissa bits of `kt` (`(kt_bits & !255) << 44` added to `y`'s bits, wrapping),
    /// and 0 (all bits clear) where `x <= -708.39` or `x` is NaN.
    fn scale_exp(kt: Self, y: Self, x: Self) -> Self;
}

impl Lanes for f64x4 {
    type Isa = ();
    #[inline(always)]
    fn splat(_: (), x: f64) -> Self {
        f64x4::splat(x)
    }
    #[inline(always)]
    fn from_array(_: (), x: [f64; 4]) -> Self {
        f64x4::from(x)
    }
    #[inline(always)]
    fn to_array(self) -> [f64; 4] {
        f64x4::to_array(self)
    }
    #[inline(always)]
    fn scale_exp(kt: Self, y: Self, x: Self) -> Self {
        let scale = (bytemuck::cast::<f64x4, u64x4>(kt) & u64x4::splat(!255)) << 44;
        let out: f64x4 = bytemuck::cast(bytemuck::cast::<f64x4, u64x4>(y) + scale);
        out & x.cmp_gt(f64x4::splat(-708.39))
    }
}

/// Four lanes in one AVX register, with the token that proves AVX2 is there.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub struct Avx(V3, pulp::f64x4);

#[cfg(target_arch = "x86_64")]
macro_rules! avx_op {
    ($trait:ident, $method:ident, $simd:ident) => {
        impl $trait for Avx {
            type Output = Avx;
            #[inline(always)]
            fn $method(self, o: Avx) -> Avx {
                Avx(self.0, self.0.$simd(self.1, o.1))
            }
        }
    };
}
#[cfg(target_arch = "x86_64")]
avx_op!(Add, add, add_f64s);
#[cfg(target_arch = "x86_64")]
avx_op!(Sub, sub, sub_f64s);
#[cfg(target_arch = "x86_64")]
avx_op!(Mul, mul, mul_f64s);

#[cfg(target_arch = "x86_64")]
impl AddAssign for Avx {
    #[inline(always)]
    fn add_assign(&mut self, o: Avx) {
        *self = *self + o;
    }
}

#[cfg(target_arch = "x86_64")]
impl Lanes for Avx {
    type Isa = V3;
    #[inline(always)]
    fn splat(isa: V3, x: f64) -> Self {
        Avx(isa, isa.splat_f64s(x))
    }
    #[inline(always)]
    fn from_array(isa: V3, x: [f64; 4]) -> Self {
        Avx(isa, pulp::cast(x))
    }
    #[inline(always)]
    fn to_array(self) -> [f64; 4] {
        pulp::cast(self.1)
    }
    #[inline(always)]
    fn scale_exp(kt: Self, y: Self, x: Self) -> Self {
        let isa = kt.0;
        let (kt, y, x) = (kt.to_array(), y.to_array(), x.to_array());
        let out = std::array::from_fn(|l| {
            let scale = (kt[l].to_bits() & !255) << 44;
            let v = f64::from_bits(y[l].to_bits().wrapping_add(scale));
            if x[l] > -708.39 { v } else { 0.0 }
        });
        Avx::from_array(isa, out)
    }
}

/// Defines `$name`, a kernel in both forms with the choice between them: vectors shorter
/// than [`WIDE_FROM`] (`$len`) run `$body` inline with `$l = f64x4`; longer ones enter a
/// copy compiled by `multiversion` for baseline x86-64 and with AVX2 enabled, chosen once
/// at run time from the CPU's features, where `$body` runs with `$l = Avx` (256-bit
/// registers) when `pulp` confirms the rest of x86-64-v3, and with `$l = f64x4`
/// otherwise. A body that does not name `$l` (an element-wise loop) is vectorised by the
/// compiler at the width of the copy it is in.
#[cfg(target_arch = "x86_64")]
macro_rules! wide_form {
    ($name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)?, len $len:expr, |$isa:ident: $l:ident| $body:expr) => {
        #[inline]
        fn $name($($arg: $ty),*) $(-> $ret)? {
            #[::multiversion::multiversion(targets("x86_64+avx2"))]
            fn either_copy($($arg: $ty),*) $(-> $ret)? {
                match ::pulp::x86::V3::try_new() {
                    Some($isa) => {
                        type $l = $crate::linalg::Avx;
                        $body
                    }
                    None => {
                        type $l = ::wide::f64x4;
                        let $isa = ();
                        $body
                    }
                }
            }
            if $len >= $crate::linalg::WIDE_FROM {
                either_copy($($arg),*)
            } else {
                type $l = ::wide::f64x4;
                let $isa = ();
                $body
            }
        }
    };
}

/// Off x86-64 there is one form, the portable one.
#[cfg(not(target_arch = "x86_64"))]
macro_rules! wide_form {
    ($name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)?, len $len:expr, |$isa:ident: $l:ident| $body:expr) => {
        #[inline]
        fn $name($($arg: $ty),*) $(-> $ret)? {
            type $l = ::wide::f64x4;
            let $isa = ();
            $body
        }
    };
}

pub(crate) use wide_form;

/// Four consecutive entries from `x[i..]`.
#[inline(always)]
fn load<L: Lanes>(isa: L::Isa, x: &[f64], i: usize) -> L {
    let c: &[f64; 4] = x[i..i + 4].try_into().expect("four entries");
    L::from_array(isa, *c)
}

/// Adds the lanes in a fixed tree order.
#[inline(always)]
fn combine<L: Lanes>(a: L, b: L, tail: f64) -> f64 {
    let (a, b) = (a.to_array(), b.to_array());
    (((a[0] + b[0]) + (a[2] + b[2])) + ((a[1] + b[1]) + (a[3] + b[3]))) + tail
}

/// A reduction `sum_i f(i)` over blocks of [`LANES`] (f gets the block start and returns
/// the block's two lane sums) and a scalar tail.
#[inline(always)]
fn reduce<L: Lanes>(
    isa: L::Isa,
    len: usize,
    mut block: impl FnMut(usize) -> (L, L),
    tail: impl Fn(usize) -> f64,
) -> f64 {
    let (mut a, mut b) = (L::splat(isa, 0.0), L::splat(isa, 0.0));
    let full = len - len % LANES;
    let mut i = 0;
    while i < full {
        let (x, y) = block(i);
        a += x;
        b += y;
        i += LANES;
    }
    combine(a, b, (full..len).map(tail).sum())
}

/// `a · b`.
#[inline]
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "dot of vectors of different lengths");
    dot_forms(a, b)
}

wide_form!(dot_forms(a: &[f64], b: &[f64]) -> f64, len a.len(), |isa: L| dot_in::<L>(isa, a, b));

/// [`dot`] in the form `L`.
#[inline(always)]
pub fn dot_in<L: Lanes>(isa: L::Isa, a: &[f64], b: &[f64]) -> f64 {
    reduce::<L>(
        isa,
        a.len(),
        #[inline(always)]
        |i| {
            let x = load::<L>(isa, a, i) * load(isa, b, i);
            (x, load::<L>(isa, a, i + 4) * load(isa, b, i + 4))
        },
        |i| a[i] * b[i],
    )
}

/// `(a · w, b · w)` in one pass over `w`.
#[inline]
pub fn dot2(a: &[f64], b: &[f64], w: &[f64]) -> (f64, f64) {
    assert!(
        a.len() == w.len() && b.len() == w.len(),
        "dot of vectors of different lengths"
    );
    dot2_forms(a, b, w)
}

wide_form!(dot2_forms(a: &[f64], b: &[f64], w: &[f64]) -> (f64, f64), len w.len(), |isa: L| dot2_in::<L>(isa, a, b, w));

/// [`dot2`] in the form `L`.
#[inline(always)]
pub fn dot2_in<L: Lanes>(isa: L::Isa, a: &[f64], b: &[f64], w: &[f64]) -> (f64, f64) {
    let zero = L::splat(isa, 0.0);
    let (mut pa, mut pb, mut qa, mut qb) = (zero, zero, zero, zero);
    let len = w.len();
    let full = len - len % LANES;
    let mut i = 0;
    while i < full {
        let (w0, w1): (L, L) = (load(isa, w, i), load(isa, w, i + 4));
        pa += load::<L>(isa, a, i) * w0;
        pb += load::<L>(isa, a, i + 4) * w1;
        qa += load::<L>(isa, b, i) * w0;
        qb += load::<L>(isa, b, i + 4) * w1;
        i += LANES;
    }
    let tp = (full..len).map(|i| a[i] * w[i]).sum();
    let tq = (full..len).map(|i| b[i] * w[i]).sum();
    (combine(pa, pb, tp), combine(qa, qb, tq))
}

/// `||a - b||²`.
#[inline]
pub fn dist2(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "distance of vectors of different lengths");
    dist2_forms(a, b)
}

wide_form!(dist2_forms(a: &[f64], b: &[f64]) -> f64, len a.len(), |isa: L| dist2_in::<L>(isa, a, b));

/// [`dist2`] in the form `L`.
#[inline(always)]
pub fn dist2_in<L: Lanes>(isa: L::Isa, a: &[f64], b: &[f64]) -> f64 {
    reduce::<L>(
        isa,
        a.len(),
        #[inline(always)]
        |i| {
            let d0 = load::<L>(isa, a, i) - load(isa, b, i);
            let d1 = load::<L>(isa, a, i + 4) - load(isa, b, i + 4);
            (d0 * d0, d1 * d1)
        },
        |i| (a[i] - b[i]) * (a[i] - b[i]),
    )
}

/// `||a - b * inv||²`.
#[inline]
pub fn dist2_scaled(a: &[f64], b: &[f64], inv: f64) -> f64 {
    assert_eq!(a.len(), b.len(), "distance of vectors of different lengths");
    dist2_scaled_forms(a, b, inv)
}

wide_form!(dist2_scaled_forms(a: &[f64], b: &[f64], inv: f64) -> f64, len a.len(), |isa: L| dist2_scaled_in::<L>(isa, a, b, inv));

/// [`dist2_scaled`] in the form `L`.
#[inline(always)]
pub fn dist2_scaled_in<L: Lanes>(isa: L::Isa, a: &[f64], b: &[f64], inv: f64) -> f64 {
    let m = L::splat(isa, inv);
    reduce::<L>(
        isa,
        a.len(),
        #[inline(always)]
        |i| {
            let d0 = load::<L>(isa, a, i) - load::<L>(isa, b, i) * m;
            let d1 = load::<L>(isa, a, i + 4) - load::<L>(isa, b, i + 4) * m;
            (d0 * d0, d1 * d1)
        },
        |i| (a[i] - b[i] * inv) * (a[i] - b[i] * inv),
    )
}

/// `out = c * v`.
#[inline]
pub fn scale(out: &mut [f64], c: f64, v: &[f64]) {
    assert_eq!(out.len(), v.len(), "lengths differ");
    scale_forms(out, c, v)
}

wide_form!(scale_forms(out: &mut [f64], c: f64, v: &[f64]), len out.len(), |_isa: _L| scale_loop(out, c, v));

/// The loop of [`scale`].
#[inline(always)]
fn scale_loop(out: &mut [f64], c: f64, v: &[f64]) {
    for (o, v) in out.iter_mut().zip(v) {
        *o = c * v;
    }
}

/// `out += c * v`.
#[inline]
pub fn axpy(out: &mut [f64], c: f64, v: &[f64]) {
    assert_eq!(out.len(), v.len(), "lengths differ");
    axpy_forms(out, c, v)
}

wide_form!(axpy_forms(out: &mut [f64], c: f64, v: &[f64]), len out.len(), |_isa: _L| axpy_loop(out, c, v));

/// The loop of [`axpy`].
#[inline(always)]
fn axpy_loop(out: &mut [f64], c: f64, v: &[f64]) {
    for (o, v) in out.iter_mut().zip(v) {
        *o += c * v;
    }
}

/// A consensus step in one pass over the coordinates: `out = sum_t c_t v_t` over `terms`
/// in order (`terms[own]` is the agent's own vector), and, beside it, `||v_own - mean||²`
/// with `mean = (sum_t v_t) * inv`, both sums taken in the order of `terms`.
///
/// Up to eight terms (an agent and seven neighbours: nearly every round of the paper's
/// random graph) run in a loop unrolled for their count, with the coefficients splatted
/// once; more run the general loop. Both take the same operations in the same order, so
/// the result has the same bits either way (tested).
pub fn mix_fused(out: &mut [f64], terms: &[(f64, &[f64])], own: usize, inv: f64) -> f64 {
    assert!(
        !terms.is_empty() && own < terms.len(),
        "own vector among the terms"
    );
    assert!(
        terms.iter().all(|(_, v)| v.len() == out.len()),
        "lengths differ"
    );
    mix_forms(out, terms, own, inv)
}

wide_form!(
    mix_forms(out: &mut [f64], terms: &[(f64, &[f64])], own: usize, inv: f64) -> f64,
    len out.len(),
    |isa: L| mix_in::<L>(isa, out, terms, own, inv)
);

/// [`mix_fused`] in the form `L` (lengths checked by the caller).
#[inline(always)]
pub fn mix_in<L: Lanes>(
    isa: L::Isa,
    out: &mut [f64],
    terms: &[(f64, &[f64])],
    own: usize,
    inv: f64,
) -> f64 {
    match terms.len() {
        1 => mix_fixed::<L, 1>(isa, out, terms, own, inv),
        2 => mix_fixed::<L, 2>(isa, out, terms, own, inv),
        3 => mix_fixed::<L, 3>(isa, out, terms, own, inv),
        4 => mix_fixed::<L, 4>(isa, out, terms, own, inv),
        5 => mix_fixed::<L, 5>(isa, out, terms, own, inv),
        6 => mix_fixed::<L, 6>(isa, out, terms, own, inv),
        7 => mix_fixed::<L, 7>(isa, out, terms, own, inv),
        8 => mix_fixed::<L, 8>(isa, out, terms, own, inv),
        _ => mix_general::<L>(isa, out, terms, own, inv),
    }
}

/// The mix for exactly `T` terms (lengths checked by the caller).
#[inline(always)]
fn mix_fixed<L: Lanes, const T: usize>(
    isa: L::Isa,
    out: &mut [f64],
    terms: &[(f64, &[f64])],
    own: usize,
    inv: f64,
) -> f64 {
    let k = out.len();
    let vs: [&[f64]; T] = std::array::from_fn(|t| &terms[t].1[..k]);
    let cs: [L; T] = std::array::from_fn(|t| L::splat(isa, terms[t].0));
    mix_passes::<L>(
        isa,
        out,
        terms,
        own,
        inv,
        #[inline(always)]
        |i| {
            let v: L = load(isa, vs[0], i);
            let (mut o, mut s) = (cs[0] * v, v);
            for t in 1..T {
                let v: L = load(isa, vs[t], i);
                o += cs[t] * v;
                s += v;
            }
            (o, s)
        },
    )
}

/// The mix for any number of terms (lengths checked by the caller).
#[inline(always)]
fn mix_general<L: Lanes>(
    isa: L::Isa,
    out: &mut [f64],
    terms: &[(f64, &[f64])],
    own: usize,
    inv: f64,
) -> f64 {
    let ((c0, v0), rest) = (terms[0], &terms[1..]);
    let c0v = L::splat(isa, c0);
    mix_passes::<L>(
        isa,
        out,
        terms,
        own,
        inv,
        #[inline(always)]
        |i| {
            let v: L = load(isa, v0, i);
            let (mut o, mut s) = (c0v * v, v);
            for &(c, v) in rest {
                let v: L = load(isa, v, i);
                o += L::splat(isa, c) * v;
                s += v;
            }
            (o, s)
        },
    )
}

/// The pass both forms share: `chunk(i)` gives coordinates `i..i + 4` of the mix and of
/// the terms' sum; this writes the mix, adds the distance to the mean, and finishes the
/// coordinates past the last whole chunk one at a time.
#[inline(always)]
fn mix_passes<L: Lanes>(
    isa: L::Isa,
    out: &mut [f64],
    terms: &[(f64, &[f64])],
    own: usize,
    inv: f64,
    mut chunk: impl FnMut(usize) -> (L, L),
) -> f64 {
    let k = out.len();
    let own_v = &terms[own].1[..k];
    let m = L::splat(isa, inv);
    let mut acc = L::splat(isa, 0.0);
    let full = k - k % 4;
    let mut i = 0;
    while i < full {
        let (o, s) = chunk(i);
        out[i..i + 4].copy_from_slice(&o.to_array());
        let d = load::<L>(isa, own_v, i) - s * m;
        acc += d * d;
        i += 4;
    }
    let tail = mix_tail(out, terms, own, inv, full);
    let a = acc.to_array();
    ((a[0] + a[2]) + (a[1] + a[3])) + tail
}

/// The coordinates from `from` on of [`mix_fused`], one at a time; returns their share
/// of the squared distance.
#[inline(always)]
fn mix_tail(out: &mut [f64], terms: &[(f64, &[f64])], own: usize, inv: f64, from: usize) -> f64 {
    let ((c0, v0), rest) = (terms[0], &terms[1..]);
    let own_v = terms[own].1;
    let mut tail = 0.0;
    for x in from..out.len() {
        let mut o = c0 * v0[x];
        let mut s = v0[x];
        for &(c, v) in rest {
            o += c * v[x];
            s += v[x];
        }
        out[x] = o;
        let d = own_v[x] - s * inv;
        tail += d * d;
    }
    tail
}

/// `out = w + alpha * x`, and how many entries of `out` are NaN or beyond `limit` in
/// absolute value (a TD step and its divergence check in one pass).
#[inline]
pub fn add_scaled_checked(out: &mut [f64], w: &[f64], alpha: f64, x: &[f64], limit: f64) -> usize {
    assert!(
        out.len() == w.len() && out.len() == x.len(),
        "lengths differ"
    );
    add_scaled_checked_forms(out, w, alpha, x, limit)
}

wide_form!(add_scaled_checked_forms(out: &mut [f64], w: &[f64], alpha: f64, x: &[f64], limit: f64) -> usize, len out.len(), |_isa: _L| add_scaled_checked_loop(out, w, alpha, x, limit));

/// The loop of [`add_scaled_checked`].
#[inline(always)]
fn add_scaled_checked_loop(out: &mut [f64], w: &[f64], alpha: f64, x: &[f64], limit: f64) -> usize {
    let mut bad = 0u64;
    for ((o, w), x) in out.iter_mut().zip(w).zip(x) {
        let v = w + alpha * x;
        *o = v;
        bad += u64::from(v.is_nan() | (v.abs() > limit));
    }
    bad as usize
}

/// `sum += v`.
#[inline]
pub fn add(sum: &mut [f64], v: &[f64]) {
    assert_eq!(sum.len(), v.len(), "lengths differ");
    add_forms(sum, v)
}

wide_form!(add_forms(sum: &mut [f64], v: &[f64]), len sum.len(), |_isa: _L| add_loop(sum, v));

/// The loop of [`add`].
#[inline(always)]
fn add_loop(sum: &mut [f64], v: &[f64]) {
    for (s, v) in sum.iter_mut().zip(v) {
        *s += v;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random(len: usize, rng: &mut impl Rng) -> Vec<f64> {
        (0..len).map(|_| rng.random_range(-3.0..3.0)).collect()
    }

    #[test]
    fn kernels_agree_with_the_plain_loops_at_every_length() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for len in [0, 1, 5, 7, 8, 9, 16, 29, 109, 509] {
            let (a, b, w) = (
                random(len, &mut rng),
                random(len, &mut rng),
                random(len, &mut rng),
            );
            let close = |x: f64, y: f64| (x - y).abs() <= 1e-12 * (1.0 + y.abs());
            let plain: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert!(close(dot(&a, &b), plain), "len {len}");
            let (p, q) = dot2(&a, &b, &w);
            assert!(close(p, dot(&a, &w)) && close(q, dot(&b, &w)));
            assert_eq!(p.to_bits(), dot(&a, &w).to_bits(), "one pass, same sums");
            let d: f64 = a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum();
            assert!(close(dist2(&a, &b), d));
            let ds: f64 = a.iter().zip(&b).map(|(x, y)| (x - y * 0.25).powi(2)).sum();
            assert!(close(dist2_scaled(&a, &b, 0.25), ds));

            let out: Vec<f64> = w.iter().zip(&a).map(|(w, a)| w + 0.5 * a).collect();
            for terms in [1, 2, 3, 4, 5, 6, 7, 8, 9, 19] {
                let vs: Vec<Vec<f64>> = (0..terms).map(|_| random(len, &mut rng)).collect();
                let cs: Vec<f64> = (0..terms).map(|_| rng.random()).collect();
                for own in [0, terms / 2, terms - 1] {
                    let t: Vec<(f64, &[f64])> = cs
                        .iter()
                        .zip(&vs)
                        .map(|(c, v)| (*c, v.as_slice()))
                        .collect();
                    let mut fused = vec![0.0; len];
                    let d = mix_fused(&mut fused, &t, own, 1.0 / terms as f64);
                    let mut multi = vec![0.0; len];
                    let mut sum = vec![0.0; len];
                    for (i, (c, v)) in t.iter().enumerate() {
                        if i == 0 {
                            scale(&mut multi, *c, v)
                        } else {
                            axpy(&mut multi, *c, v)
                        }
                        add(&mut sum, v);
                    }
                    assert_eq!(fused, multi, "len {len} terms {terms}");
                    let mut general = vec![0.0; len];
                    let dg = mix_general::<f64x4>((), &mut general, &t, own, 1.0 / terms as f64);
                    assert_eq!(d.to_bits(), dg.to_bits(), "unrolled and general agree");
                    assert_eq!(fused, general);
                    let d2 = dist2_scaled(&vs[own], &sum, 1.0 / terms as f64);
                    assert!(close(d, d2), "{d} vs {d2}");
                }
            }
            let mut checked = vec![0.0; len];
            let bad = add_scaled_checked(&mut checked, &w, 0.5, &a, 2.0);
            assert_eq!(checked, out);
            assert_eq!(bad, out.iter().filter(|x| x.abs() > 2.0).count());
        }
    }

    /// Both forms of every kernel, on every length the AVX2 form takes (a whole number of
    /// blocks and every tail): the same bits, so a run does not depend on the CPU.
    #[test]
    fn the_avx2_form_has_the_bits_of_the_baseline_form() {
        #[cfg(target_arch = "x86_64")]
        let v3 = V3::try_new();
        #[cfg(not(target_arch = "x86_64"))]
        let v3: Option<()> = None;
        if v3.is_none() {
            eprintln!("no AVX2 on this CPU: both forms below are the baseline one");
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        for len in [
            WIDE_FROM, 33, 34, 35, 36, 37, 38, 39, 40, 109, 259, 509, 1001,
        ] {
            let (a, b, w) = (
                random(len, &mut rng),
                random(len, &mut rng),
                random(len, &mut rng),
            );
            let base = dot_in::<f64x4>((), &a, &b);
            assert_eq!(dot(&a, &b).to_bits(), base.to_bits(), "dot, len {len}");
            let (p, q) = dot2(&a, &b, &w);
            let (bp, bq) = dot2_in::<f64x4>((), &a, &b, &w);
            assert_eq!((p.to_bits(), q.to_bits()), (bp.to_bits(), bq.to_bits()));
            let d = dist2_in::<f64x4>((), &a, &b).to_bits();
            assert_eq!(dist2(&a, &b).to_bits(), d, "dist2, len {len}");
            let ds = dist2_scaled_in::<f64x4>((), &a, &b, 0.3).to_bits();
            assert_eq!(dist2_scaled(&a, &b, 0.3).to_bits(), ds);
            #[cfg(target_arch = "x86_64")]
            if let Some(v3) = v3 {
                assert_eq!(dot_in::<Avx>(v3, &a, &b).to_bits(), base.to_bits());
                assert_eq!(dist2_in::<Avx>(v3, &a, &b).to_bits(), d);
            }

            for terms in [1, 2, 3, 4, 5, 6, 7, 8, 9, 12] {
                let vs: Vec<Vec<f64>> = (0..terms).map(|_| random(len, &mut rng)).collect();
                let cs: Vec<f64> = (0..terms).map(|_| rng.random()).collect();
                let t: Vec<(f64, &[f64])> = cs
                    .iter()
                    .zip(&vs)
                    .map(|(c, v)| (*c, v.as_slice()))
                    .collect();
                let inv = 1.0 / terms as f64;
                let (mut fast, mut slow) = (vec![0.0; len], vec![0.0; len]);
                let df = mix_fused(&mut fast, &t, terms / 2, inv);
                let ds = mix_in::<f64x4>((), &mut slow, &t, terms / 2, inv);
                assert_eq!(df.to_bits(), ds.to_bits(), "mix, len {len}, {terms} terms");
                assert_eq!(bits(&fast), bits(&slow), "mix, len {len}, {terms} terms");
            }

            let (mut fast, mut slow) = (vec![0.0; len], vec![0.0; len]);
            scale(&mut fast, 0.7, &a);
            scale_loop(&mut slow, 0.7, &a);
            assert_eq!(bits(&fast), bits(&slow), "scale, len {len}");
            axpy(&mut fast, -1.3, &b);
            axpy_loop(&mut slow, -1.3, &b);
            assert_eq!(bits(&fast), bits(&slow), "axpy, len {len}");
            add(&mut fast, &w);
            add_loop(&mut slow, &w);
            assert_eq!(bits(&fast), bits(&slow), "add, len {len}");
            let nf = add_scaled_checked(&mut fast, &w, 0.9, &a, 2.5);
            let ns = add_scaled_checked_loop(&mut slow, &w, 0.9, &a, 2.5);
            assert_eq!((nf, bits(&fast)), (ns, bits(&slow)), "TD step, len {len}");
        }
    }
}
