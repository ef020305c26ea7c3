//! Intended communication graphs, the same on every agent without talking.
//!
//! `random` is the paper's: each round an i.i.d. undirected graph with exactly
//! `E = min(round(2(N-1)), N(N-1)/2)` edges (connectivity ratio `2E/(N(N-1)) = 4/N`),
//! drawn uniformly from [`Stream::Topology(round)`](crate::rng::Stream::Topology). Because
//! each round has its own stream, an agent that rejoins at round t computes round t's graph
//! without replaying earlier rounds.

use crate::config::TopologySpec;
use rand::Rng;

use crate::rng::{self, Stream};

/// An undirected graph as sorted adjacency lists, stored flat (compressed rows) so that
/// rebuilding it every round ([`Topology::graph_into`]) reuses its buffers.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    /// `nbrs[offsets[i]..offsets[i + 1]]` are the sorted neighbours of `i`.
    offsets: Vec<usize>,
    nbrs: Vec<usize>,
    /// Next free slot of each row while rebuilding (not part of the graph).
    cursor: Vec<usize>,
    /// Buffers of the random draw (not part of the graph).
    draw: Draw,
}

#[derive(Clone, Debug, Default)]
struct Draw {
    /// The identity permutation of `0..pairs` between draws (the partial Fisher–Yates
    /// swaps of a draw are undone after it).
    perm: Vec<u32>,
    /// The swap partner of each drawn position, to undo the draw.
    swaps: Vec<u32>,
    /// The picked pair indices.
    picked: Vec<u32>,
}

impl PartialEq for Graph {
    fn eq(&self, other: &Self) -> bool {
        self.offsets == other.offsets && self.nbrs == other.nbrs
    }
}
impl Eq for Graph {}

impl Graph {
    /// The graph with the given undirected edges (duplicates ignored).
    pub fn from_edges(n: usize, edges: impl IntoIterator<Item = (usize, usize)>) -> Self {
        let edges: Vec<(usize, usize)> = edges.into_iter().collect();
        let mut g = Self::default();
        rebuild(
            &mut g.offsets,
            &mut g.nbrs,
            &mut g.cursor,
            n,
            edges.len(),
            |k| edges[k],
        );
        g
    }

    /// Number of nodes.
    pub fn n(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    /// Sorted neighbours of `i`.
    pub fn neighbours(&self, i: usize) -> &[usize] {
        &self.nbrs[self.offsets[i]..self.offsets[i + 1]]
    }

    /// Whether `a -- b` is an edge.
    pub fn has_edge(&self, a: usize, b: usize) -> bool {
        self.neighbours(a).binary_search(&b).is_ok()
    }

    /// Edges `(a, b)` with `a < b`, sorted.
    pub fn edges(&self) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for a in 0..self.n() {
            out.extend(
                self.neighbours(a)
                    .iter()
                    .filter(|&&b| b > a)
                    .map(|&b| (a, b)),
            );
        }
        out
    }

    /// Whether every node reaches every other.
    pub fn is_connected(&self) -> bool {
        let mut seen = vec![false; self.n()];
        let mut stack = vec![0];
        seen[0] = true;
        while let Some(v) = stack.pop() {
            for &u in self.neighbours(v) {
                if !seen[u] {
                    seen[u] = true;
                    stack.push(u);
                }
            }
        }
        seen.iter().all(|&s| s)
    }
}

/// Rebuilds a graph's rows in place from `count` edges, `edge(k)` the k-th (duplicates
/// ignored). Allocates nothing once the buffers have held a graph this large.
fn rebuild(
    offsets: &mut Vec<usize>,
    nbrs: &mut Vec<usize>,
    cursor: &mut Vec<usize>,
    n: usize,
    count: usize,
    edge: impl Fn(usize) -> (usize, usize),
) {
    offsets.clear();
    offsets.resize(n + 1, 0);
    for k in 0..count {
        let (a, b) = edge(k);
        assert!(
            a < n && b < n && a != b,
            "edge {a}-{b} is invalid for {n} agents"
        );
        offsets[a + 1] += 1;
        offsets[b + 1] += 1;
    }
    for i in 0..n {
        offsets[i + 1] += offsets[i];
    }
    cursor.clear();
    cursor.extend_from_slice(&offsets[..n]);
    nbrs.clear();
    nbrs.resize(2 * count, 0);
    for k in 0..count {
        let (a, b) = edge(k);
        nbrs[cursor[a]] = b;
        cursor[a] += 1;
        nbrs[cursor[b]] = a;
        cursor[b] += 1;
    }
    // Sort every row and drop duplicate edges, compacting the rows leftwards (nothing to
    // do when every row is already strictly ascending).
    if (0..n).all(|i| {
        nbrs[offsets[i]..offsets[i + 1]]
            .windows(2)
            .all(|w| w[0] < w[1])
    }) {
        return;
    }
    let mut write = 0;
    for i in 0..n {
        let (start, end) = (offsets[i], offsets[i + 1]);
        nbrs[start..end].sort_unstable();
        offsets[i] = write;
        for k in start..end {
            if write == offsets[i] || nbrs[write - 1] != nbrs[k] {
                nbrs[write] = nbrs[k];
                write += 1;
            }
        }
    }
    offsets[n] = write;
    nbrs.truncate(write);
}

/// A schedule of intended graphs, one per round.
#[derive(Clone, Debug)]
pub struct Topology {
    n: usize,
    seed: u64,
    spec: TopologySpec,
    fixed: Option<Graph>,
    /// All pairs `(a, b)`, `a < b`, in lexicographic order (random graphs index into it).
    pairs: Vec<(usize, usize)>,
}

/// Edges of the paper's random graph for `n` agents: `round(2(n-1))`, at most all pairs.
pub fn random_edge_count(n: usize) -> usize {
    (2 * (n - 1)).min(n * (n - 1) / 2)
}

/// Draws `amount` distinct indices of `0..length` into `scratch.picked`, consuming the
/// stream exactly as `rand::seq::index::sample(rng, length, amount)` of rand 0.9 does and
/// picking the same set (tested against it), without allocating once `scratch` has held a
/// draw this large. Floyd's algorithm below 12 indices, a partial Fisher–Yates shuffle
/// (undone afterwards, so the buffer stays the identity) where rand uses one; rand's own
/// function in its remaining regime (more than about 1,000 agents, beyond the run limit).
fn sample_indices(rng: &mut impl Rng, length: usize, amount: usize, scratch: &mut Draw) {
    let picked = &mut scratch.picked;
    picked.clear();
    let (len32, amt32) = (length as u32, amount as u32);
    let inplace = if amount < 163 {
        amount > 11 && (length as f32) < (1.6 * amount as f32 + 10.0) * amount as f32
    } else {
        (length as f32) < 270.0 * amount as f32
    };
    if length > u32::MAX as usize || (amount >= 163 && !inplace) {
        picked.extend(
            rand::seq::index::sample(rng, length, amount)
                .iter()
                .map(|i| i as u32),
        );
    } else if inplace {
        let (perm, swaps) = (&mut scratch.perm, &mut scratch.swaps);
        if perm.len() != length {
            perm.clear();
            perm.extend(0..len32);
        }
        swaps.clear();
        for i in 0..amt32 {
            let j: u32 = rng.random_range(i..len32);
            perm.swap(i as usize, j as usize);
            swaps.push(j);
        }
        picked.extend_from_slice(&perm[..amount]);
        for (i, &j) in swaps.iter().enumerate().rev() {
            perm.swap(i, j as usize);
        }
    } else {
        for j in len32 - amt32..len32 {
            let t = rng.random_range(..=j);
            if let Some(pos) = picked.iter().position(|&x| x == t) {
                picked[pos] = j;
            }
            picked.push(t);
        }
    }
}

impl Topology {
    /// The schedule for `n` agents and run seed `seed`.
    pub fn new(n: usize, seed: u64, spec: &TopologySpec) -> Self {
        let fixed = match spec {
            TopologySpec::Full => Some(Graph::from_edges(
                n,
                (0..n).flat_map(|a| (a + 1..n).map(move |b| (a, b))),
            )),
            TopologySpec::Ring => Some(Graph::from_edges(
                n,
                (0..n).map(|a| (a, (a + 1) % n)).filter(|(a, b)| a != b),
            )),
            TopologySpec::Edges(e) => Some(Graph::from_edges(n, e.iter().copied())),
            TopologySpec::Random => None,
        };
        let pairs = if fixed.is_none() {
            (0..n)
                .flat_map(|a| (a + 1..n).map(move |b| (a, b)))
                .collect()
        } else {
            Vec::new()
        };
        Self {
            n,
            seed,
            spec: spec.clone(),
            fixed,
            pairs,
        }
    }

    /// The spec this schedule was built from.
    pub fn spec(&self) -> &TopologySpec {
        &self.spec
    }

    /// The intended graph of `round`.
    pub fn graph(&self, round: u64) -> Graph {
        let mut g = Graph::default();
        self.graph_into(round, &mut g);
        g
    }

    /// The intended graph of `round`, rebuilt in `out` (no allocation once `out` has held
    /// one of this schedule's graphs).
    pub fn graph_into(&self, round: u64, out: &mut Graph) {
        match &self.fixed {
            Some(g) => {
                out.offsets.clone_from(&g.offsets);
                out.nbrs.clone_from(&g.nbrs);
            }
            None => {
                let mut rng = rng::stream(self.seed, Stream::Topology(round));
                let e = random_edge_count(self.n);
                let Graph {
                    offsets,
                    nbrs,
                    cursor,
                    draw,
                } = out;
                sample_indices(&mut rng, self.pairs.len(), e, draw);
                // In pair order every row fills in ascending order (a row x gets first the
                // pairs (w, x), w < x, in ascending w, then (x, y) in ascending y), and the
                // pairs are distinct: no row needs sorting or deduplicating.
                draw.picked.sort_unstable();
                let picked = &draw.picked;
                rebuild(offsets, nbrs, cursor, self.n, e, |k| {
                    self.pairs[picked[k] as usize]
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_graphs_have_the_papers_connectivity_ratio_and_differ_per_round() {
        let t = Topology::new(20, 5, &TopologySpec::Random);
        let g0 = t.graph(0);
        let e = g0.edges().len();
        assert_eq!(e, 38);
        assert!((2.0 * e as f64 / (20.0 * 19.0) - 4.0 / 20.0).abs() < 1e-12);
        assert_ne!(g0, t.graph(1));
        assert_eq!(g0, Topology::new(20, 5, &TopologySpec::Random).graph(0));
        for i in 0..20 {
            for &j in g0.neighbours(i) {
                assert!(g0.has_edge(j, i));
            }
        }
    }

    #[test]
    fn the_reusable_draw_picks_what_rand_picks_and_leaves_the_stream_where_rand_does() {
        let mut scratch = Draw::default();
        for n in [2, 3, 4, 5, 6, 7, 8, 13, 20, 50, 100, 400, 1000] {
            let length = n * (n - 1) / 2;
            let amount = random_edge_count(n);
            for seed in 0..8 {
                let mut ours = rng::stream(seed, Stream::Topology(seed));
                let mut theirs = ours.clone();
                sample_indices(&mut ours, length, amount, &mut scratch);
                let mut a: Vec<u32> = scratch.picked.clone();
                let mut b: Vec<u32> = rand::seq::index::sample(&mut theirs, length, amount)
                    .iter()
                    .map(|i| i as u32)
                    .collect();
                a.sort_unstable();
                b.sort_unstable();
                assert_eq!(a, b, "n {n} seed {seed}");
                assert_eq!(ours.random::<u64>(), theirs.random::<u64>());
                assert!(
                    scratch
                        .perm
                        .iter()
                        .enumerate()
                        .all(|(i, &p)| p as usize == i)
                );
            }
        }
    }

    #[test]
    fn a_graph_rebuilt_in_place_equals_a_fresh_one() {
        for spec in [TopologySpec::Random, TopologySpec::Ring, TopologySpec::Full] {
            let t = Topology::new(30, 2, &spec);
            let mut g = Graph::default();
            for round in 0..50 {
                t.graph_into(round, &mut g);
                let edges = g.edges();
                assert_eq!(g, Graph::from_edges(30, edges.iter().copied()));
                assert_eq!(g, t.graph(round));
            }
        }
        let dup = Graph::from_edges(4, [(0, 1), (1, 0), (2, 3), (0, 1), (3, 1)]);
        assert_eq!(dup.edges(), vec![(0, 1), (1, 3), (2, 3)]);
        assert_eq!(dup.neighbours(1), &[0, 3]);
    }

    #[test]
    fn fixed_graphs() {
        let ring = Topology::new(5, 1, &TopologySpec::Ring).graph(9);
        assert_eq!(ring.edges(), vec![(0, 1), (0, 4), (1, 2), (2, 3), (3, 4)]);
        let full = Topology::new(4, 1, &TopologySpec::Full).graph(0);
        assert_eq!(full.edges().len(), 6);
        assert!(full.is_connected());
        assert!(!Graph::from_edges(4, [(0, 1), (2, 3)]).is_connected());
        assert_eq!(random_edge_count(3), 3);
    }
}
