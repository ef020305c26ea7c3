//! Consensus step (8): weights computed locally from neighbour counts, and the mix.
//!
//! Agent i knows only who it heard from this round (`N_i(t)`) and, for Metropolis, the
//! degree each of them announced in its gossip message. Rows sum to 1 and are zero off
//! the graph by construction; both are asserted. Sums run in ascending agent-id order so
//! that runs are bit-reproducible across processes.

use nalgebra::DVector;

use crate::config::WeightRule;
use crate::linalg;

/// What agent i knows about one neighbour it heard from this round.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Heard {
    /// Neighbour id.
    pub id: usize,
    /// The degree the neighbour announced (its intended degree this round).
    pub degree: usize,
}

/// Row i of `C_t`: `(j, c(i,j))` for `j ∈ N_i(t) ∪ {i}`, ascending in `j`.
///
/// `heard` must be sorted by id, without duplicates and without `me`. `my_degree` is
/// agent i's intended degree this round (Metropolis uses it; `uniform` uses `|heard|`).
pub fn weights(
    rule: WeightRule,
    me: usize,
    my_degree: usize,
    heard: &[Heard],
) -> Vec<(usize, f64)> {
    let mut row = Vec::with_capacity(heard.len() + 1);
    weights_into(rule, me, my_degree, heard, &mut row);
    row
}

/// [`weights`] written into `row` (cleared first; no allocation once it has held a row
/// this long).
pub fn weights_into(
    rule: WeightRule,
    me: usize,
    my_degree: usize,
    heard: &[Heard],
    row: &mut Vec<(usize, f64)>,
) {
    // The invariants below hold by construction (`Agent::mix_with` builds `heard`); they
    // are checked in debug builds, which every test runs, not in every release round.
    debug_assert!(
        heard.windows(2).all(|w| w[0].id < w[1].id),
        "neighbours sorted and distinct"
    );
    debug_assert!(heard.iter().all(|h| h.id != me), "self is not a neighbour");
    row.clear();
    // Self goes where its id sorts among the neighbours.
    let at = heard.partition_point(|h| h.id < me);
    match rule {
        WeightRule::Uniform => {
            let c = 1.0 / (1 + heard.len()) as f64;
            row.extend(heard.iter().map(|h| (h.id, c)));
            row.insert(at, (me, c));
        }
        WeightRule::Metropolis => {
            let mut off = 0.0;
            for h in heard {
                let c = 1.0 / (1 + my_degree.max(h.degree)) as f64;
                off += c;
                row.push((h.id, c));
            }
            row.insert(at, (me, 1.0 - off));
        }
    }
    debug_assert!(
        (row.iter().map(|(_, c)| c).sum::<f64>() - 1.0).abs() < 1e-12,
        "row sums to 1"
    );
    debug_assert!(
        row.iter().all(|(_, c)| *c > 0.0 && c.is_finite()),
        "weights positive on the graph"
    );
}

/// `sum_j c(i,j) * wt_j` over `row`, ascending in `j`; `vector(j)` yields `wt_j`.
pub fn mix<'a>(
    row: &[(usize, f64)],
    mut vector: impl FnMut(usize) -> &'a DVector<f64>,
) -> DVector<f64> {
    let (first, rest) = row.split_first().expect("row holds at least self");
    let mut out = vector(first.0) * first.1;
    for &(j, c) in rest {
        out.axpy(c, vector(j), 1.0);
    }
    out
}

/// Applies `reduce` to each coordinate's values of `own` and `others`, sorted ascending.
fn per_coordinate(
    own: &DVector<f64>,
    others: &[&DVector<f64>],
    mut reduce: impl FnMut(&[f64]) -> f64,
) -> DVector<f64> {
    let mut column = Vec::with_capacity(others.len() + 1);
    DVector::from_fn(own.len(), |c, _| {
        column.clear();
        column.push(own[c]);
        column.extend(others.iter().map(|w| w[c]));
        column.sort_unstable_by(f64::total_cmp);
        reduce(&column)
    })
}

/// Coordinate-wise trimmed mean of `own` and `others`: per coordinate the `f` largest and
/// `f` smallest of the `m + 1` values are dropped and the rest averaged. With
/// `m + 1 < 2f + 1` nothing can be trimmed safely and `own` is returned.
pub fn trimmed_mean(own: &DVector<f64>, others: &[&DVector<f64>], f: usize) -> DVector<f64> {
    let m = others.len() + 1;
    if m < 2 * f + 1 {
        return own.clone();
    }
    per_coordinate(own, others, |sorted| {
        let kept = &sorted[f..m - f];
        kept.iter().sum::<f64>() / kept.len() as f64
    })
}

/// Coordinate-wise median of `own` and `others` (the mean of the two middle values for an
/// even count).
pub fn median(own: &DVector<f64>, others: &[&DVector<f64>]) -> DVector<f64> {
    let m = others.len() + 1;
    per_coordinate(own, others, |sorted| {
        if m % 2 == 1 {
            sorted[m / 2]
        } else {
            0.5 * (sorted[m / 2 - 1] + sorted[m / 2])
        }
    })
}

/// Disagreement `sqrt(1/N * sum_i ||w_i - mean w||^2)` (what the chaos report and the dashboard call disagreement) and `max_i ||w_i - mean w||`.
pub fn disagreement(ws: &[&DVector<f64>]) -> (f64, f64) {
    let mut mean = DVector::zeros(ws[0].len());
    disagreement_with(ws.len(), |i| ws[i].as_slice(), mean.as_mut_slice())
}

/// [`disagreement`] of the `n` vectors `w(i)`, with `mean` (their length) as the buffer
/// of their mean: allocates nothing.
pub fn disagreement_with<'a>(
    n: usize,
    w: impl Fn(usize) -> &'a [f64],
    mean: &mut [f64],
) -> (f64, f64) {
    mean.fill(0.0);
    for i in 0..n {
        linalg::add(mean, w(i));
    }
    disagreement_from_sum(n, w, mean)
}

/// [`disagreement_with`] when `sum` already holds `sum_i w(i)` (added in ascending i, as
/// the simulator does while it mixes); `sum` is left holding the mean.
pub fn disagreement_from_sum<'a>(
    n: usize,
    w: impl Fn(usize) -> &'a [f64],
    sum: &mut [f64],
) -> (f64, f64) {
    let mean = sum;
    let inv = 1.0 / n as f64;
    mean.iter_mut().for_each(|m| *m *= inv);
    let (mut sq, mut max) = (0.0, 0.0f64);
    for i in 0..n {
        let d2 = linalg::dist2(w(i), mean);
        sq += d2;
        max = max.max(d2.sqrt());
    }
    ((sq * inv).sqrt(), max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TopologySpec;
    use crate::topology::{Graph, Topology};

    fn matrix(rule: WeightRule, g: &Graph) -> Vec<Vec<f64>> {
        let n = g.n();
        (0..n)
            .map(|i| {
                let heard: Vec<Heard> = g
                    .neighbours(i)
                    .iter()
                    .map(|&j| Heard {
                        id: j,
                        degree: g.neighbours(j).len(),
                    })
                    .collect();
                let mut row = vec![0.0; n];
                for (j, c) in weights(rule, i, g.neighbours(i).len(), &heard) {
                    row[j] = c;
                }
                row
            })
            .collect()
    }

    #[test]
    fn weights_are_row_stochastic_and_zero_off_the_graph() {
        let t = Topology::new(12, 3, &TopologySpec::Random);
        for round in 0..20 {
            let g = t.graph(round);
            for rule in [WeightRule::Uniform, WeightRule::Metropolis] {
                let c = matrix(rule, &g);
                for i in 0..12 {
                    assert!((c[i].iter().sum::<f64>() - 1.0).abs() < 1e-12);
                    for j in 0..12 {
                        if i != j && !g.has_edge(i, j) {
                            assert_eq!(c[i][j], 0.0, "{rule} c({i},{j}) off the graph");
                        }
                        assert!(c[i][j] >= 0.0);
                    }
                }
            }
        }
    }

    #[test]
    fn metropolis_weights_are_symmetric_on_a_symmetric_graph() {
        let g = Topology::new(15, 8, &TopologySpec::Random).graph(4);
        let c = matrix(WeightRule::Metropolis, &g);
        for i in 0..15 {
            for j in 0..15 {
                assert_eq!(c[i][j], c[j][i]);
            }
        }
        // Uniform is row- but in general not column-stochastic: say so with a graph that shows it.
        let star = Graph::from_edges(4, [(0, 1), (0, 2), (0, 3)]);
        let u = matrix(WeightRule::Uniform, &star);
        assert_ne!(u[0][1], u[1][0]);
    }

    #[test]
    fn repeated_mixing_on_a_connected_graph_converges_to_the_average() {
        let g = Topology::new(10, 2, &TopologySpec::Ring).graph(0);
        assert!(g.is_connected());
        let mut ws: Vec<DVector<f64>> = (0..10)
            .map(|i| DVector::from_vec(vec![i as f64, (i * i) as f64, -3.0]))
            .collect();
        let average = ws.iter().fold(DVector::zeros(3), |acc, w| acc + w) / 10.0;
        for _ in 0..2000 {
            ws = (0..10)
                .map(|i| {
                    let heard: Vec<Heard> = g
                        .neighbours(i)
                        .iter()
                        .map(|&j| Heard { id: j, degree: 2 })
                        .collect();
                    mix(&weights(WeightRule::Metropolis, i, 2, &heard), |j| &ws[j])
                })
                .collect();
        }
        for w in &ws {
            assert!((w - &average).norm() < 1e-9, "{w} vs {average}");
        }
        let refs: Vec<&DVector<f64>> = ws.iter().collect();
        assert!(disagreement(&refs).0 < 1e-9);
    }
}
