//! The few vector kernels a round is made of, over contiguous `f64` slices.
//!
//! Each loop has a fixed shape the compiler turns into SIMD code: element-wise loops over
//! zipped slices (no index, no bounds check), and reductions over [`LANES`] independent
//! partial sums combined in a fixed order at the end. A reduction's result therefore
//! depends only on the inputs and their length, never on the instruction set the
//! compiler picked, so every process of a run computes the same bits.

use wide::f64x4;

/// Independent partial sums of a reduction (two four-lane vectors).
pub const LANES: usize = 8;

/// Four consecutive entries from `x[i..]`.
#[inline(always)]
fn load(x: &[f64], i: usize) -> f64x4 {
    let c: &[f64; 4] = x[i..i + 4].try_into().expect("four entries");
    f64x4::from(*c)
}

/// Adds the lanes in a fixed tree order.
#[inline(always)]
fn combine(a: f64x4, b: f64x4, tail: f64) -> f64 {
    let (a, b) = (a.to_array(), b.to_array());
    (((a[0] + b[0]) + (a[2] + b[2])) + ((a[1] + b[1]) + (a[3] + b[3]))) + tail
}

/// A reduction `sum_i f(i)` over blocks of [`LANES`] (f gets the block start and returns
/// the block's two lane sums) and a scalar tail.
#[inline(always)]
fn reduce(
    len: usize,
    mut block: impl FnMut(usize) -> (f64x4, f64x4),
    tail: impl Fn(usize) -> f64,
) -> f64 {
    let (mut a, mut b) = (f64x4::ZERO, f64x4::ZERO);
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
    reduce(
        a.len(),
        |i| (load(a, i) * load(b, i), load(a, i + 4) * load(b, i + 4)),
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
    let (mut pa, mut pb, mut qa, mut qb) = (f64x4::ZERO, f64x4::ZERO, f64x4::ZERO, f64x4::ZERO);
    let len = w.len();
    let full = len - len % LANES;
    let mut i = 0;
    while i < full {
        let (w0, w1) = (load(w, i), load(w, i + 4));
        pa += load(a, i) * w0;
        pb += load(a, i + 4) * w1;
        qa += load(b, i) * w0;
        qb += load(b, i + 4) * w1;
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
    reduce(
        a.len(),
        |i| {
            let (d0, d1) = (load(a, i) - load(b, i), load(a, i + 4) - load(b, i + 4));
            (d0 * d0, d1 * d1)
        },
        |i| (a[i] - b[i]) * (a[i] - b[i]),
    )
}

/// `||a - b * inv||²`.
#[inline]
pub fn dist2_scaled(a: &[f64], b: &[f64], inv: f64) -> f64 {
    assert_eq!(a.len(), b.len(), "distance of vectors of different lengths");
    let m = f64x4::splat(inv);
    reduce(
        a.len(),
        |i| {
            let d0 = load(a, i) - load(b, i) * m;
            let d1 = load(a, i + 4) - load(b, i + 4) * m;
            (d0 * d0, d1 * d1)
        },
        |i| (a[i] - b[i] * inv) * (a[i] - b[i] * inv),
    )
}

/// `out = c * v`.
#[inline]
pub fn scale(out: &mut [f64], c: f64, v: &[f64]) {
    assert_eq!(out.len(), v.len(), "lengths differ");
    for (o, v) in out.iter_mut().zip(v) {
        *o = c * v;
    }
}

/// `out += c * v`.
#[inline]
pub fn axpy(out: &mut [f64], c: f64, v: &[f64]) {
    assert_eq!(out.len(), v.len(), "lengths differ");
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
    match terms.len() {
        1 => mix_fixed::<1>(out, terms, own, inv),
        2 => mix_fixed::<2>(out, terms, own, inv),
        3 => mix_fixed::<3>(out, terms, own, inv),
        4 => mix_fixed::<4>(out, terms, own, inv),
        5 => mix_fixed::<5>(out, terms, own, inv),
        6 => mix_fixed::<6>(out, terms, own, inv),
        7 => mix_fixed::<7>(out, terms, own, inv),
        8 => mix_fixed::<8>(out, terms, own, inv),
        _ => mix_general(out, terms, own, inv),
    }
}

/// [`mix_fused`] for exactly `T` terms (lengths checked by the caller).
#[inline(always)]
fn mix_fixed<const T: usize>(
    out: &mut [f64],
    terms: &[(f64, &[f64])],
    own: usize,
    inv: f64,
) -> f64 {
    let k = out.len();
    let vs: [&[f64]; T] = std::array::from_fn(|t| &terms[t].1[..k]);
    let cs: [f64x4; T] = std::array::from_fn(|t| f64x4::splat(terms[t].0));
    mix_passes(out, terms, own, inv, |i| {
        let v = load(vs[0], i);
        let (mut o, mut s) = (cs[0] * v, v);
        for t in 1..T {
            let v = load(vs[t], i);
            o += cs[t] * v;
            s += v;
        }
        (o, s)
    })
}

/// [`mix_fused`] for any number of terms (lengths checked by the caller).
fn mix_general(out: &mut [f64], terms: &[(f64, &[f64])], own: usize, inv: f64) -> f64 {
    let ((c0, v0), rest) = (terms[0], &terms[1..]);
    let c0v = f64x4::splat(c0);
    mix_passes(out, terms, own, inv, |i| {
        let v = load(v0, i);
        let (mut o, mut s) = (c0v * v, v);
        for &(c, v) in rest {
            let v = load(v, i);
            o += f64x4::splat(c) * v;
            s += v;
        }
        (o, s)
    })
}

/// The pass both forms share: `chunk(i)` gives coordinates `i..i + 4` of the mix and of
/// the terms' sum; this writes the mix, adds the distance to the mean, and finishes the
/// coordinates past the last whole chunk one at a time.
#[inline(always)]
fn mix_passes(
    out: &mut [f64],
    terms: &[(f64, &[f64])],
    own: usize,
    inv: f64,
    mut chunk: impl FnMut(usize) -> (f64x4, f64x4),
) -> f64 {
    let k = out.len();
    let own_v = &terms[own].1[..k];
    let m = f64x4::splat(inv);
    let mut acc = f64x4::ZERO;
    let full = k - k % 4;
    let mut i = 0;
    while i < full {
        let (o, s) = chunk(i);
        out[i..i + 4].copy_from_slice(&o.to_array());
        let d = load(own_v, i) - s * m;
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
                    let dg = mix_general(&mut general, &t, own, 1.0 / terms as f64);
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
}
