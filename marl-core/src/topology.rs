//! Intended communication graphs, the same on every agent without talking.
//!
//! `random` is the paper's: each round an i.i.d. undirected graph with exactly
//! `E = min(round(2(N-1)), N(N-1)/2)` edges (connectivity ratio `2E/(N(N-1)) = 4/N`),
//! drawn uniformly from [`Stream::Topology(round)`](crate::rng::Stream::Topology). Because
//! each round has its own stream, an agent that rejoins at round t computes round t's graph
//! without replaying earlier rounds.

use crate::config::TopologySpec;
use crate::rng::{self, Stream};

/// An undirected graph as sorted adjacency lists.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Graph {
    adj: Vec<Vec<usize>>,
}

impl Graph {
    /// The graph with the given undirected edges (duplicates ignored).
    pub fn from_edges(n: usize, edges: impl IntoIterator<Item = (usize, usize)>) -> Self {
        let mut adj = vec![Vec::new(); n];
        for (a, b) in edges {
            assert!(
                a < n && b < n && a != b,
                "edge {a}-{b} is invalid for {n} agents"
            );
            adj[a].push(b);
            adj[b].push(a);
        }
        for l in &mut adj {
            l.sort_unstable();
            l.dedup();
        }
        Self { adj }
    }

    /// Number of nodes.
    pub fn n(&self) -> usize {
        self.adj.len()
    }

    /// Sorted neighbours of `i`.
    pub fn neighbours(&self, i: usize) -> &[usize] {
        &self.adj[i]
    }

    /// Whether `a -- b` is an edge.
    pub fn has_edge(&self, a: usize, b: usize) -> bool {
        self.adj[a].binary_search(&b).is_ok()
    }

    /// Edges `(a, b)` with `a < b`, sorted.
    pub fn edges(&self) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for (a, l) in self.adj.iter().enumerate() {
            out.extend(l.iter().filter(|&&b| b > a).map(|&b| (a, b)));
        }
        out
    }

    /// Whether every node reaches every other.
    pub fn is_connected(&self) -> bool {
        let mut seen = vec![false; self.n()];
        let mut stack = vec![0];
        seen[0] = true;
        while let Some(v) = stack.pop() {
            for &u in &self.adj[v] {
                if !seen[u] {
                    seen[u] = true;
                    stack.push(u);
                }
            }
        }
        seen.iter().all(|&s| s)
    }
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
        match &self.fixed {
            Some(g) => g.clone(),
            None => {
                let mut rng = rng::stream(self.seed, Stream::Topology(round));
                let e = random_edge_count(self.n);
                let picked = rand::seq::index::sample(&mut rng, self.pairs.len(), e);
                Graph::from_edges(self.n, picked.iter().map(|p| self.pairs[p]))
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
