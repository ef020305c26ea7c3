//! Named random streams, all derived from the one run seed.
//!
//! Every stream is a ChaCha8 generator keyed by the run seed (`seed_from_u64`) on its own
//! ChaCha *stream id*, so streams never overlap and any process can rebuild any stream
//! from `(seed, stream)` alone, without talking to anyone:
//!
//! | stream | id | used by |
//! |---|---|---|
//! | [`Stream::Environment`] | 1 | the draw of B, reward coefficients, feature centres |
//! | [`Stream::PlantNoise`] | 2 | s0, reward observation noise, state noise xi (the plant) |
//! | [`Stream::Network`] | 3 | simulated message drops (simulator only) |
//! | [`Stream::Search`] | 4 | rollouts of the direct policy search |
//! | [`Stream::Topology(t)`](Stream::Topology) | `5<<56 \| t` | the random graph of round t |
//! | [`Stream::Exploration(i)`](Stream::Exploration) | `6<<56 \| i` | agent i's action noise |
//! | [`Stream::Evaluation(k)`](Stream::Evaluation) | `7<<56 \| k` | Monte-Carlo rollout k of J(theta) |
//! | [`Stream::Pick`] | 8 | choices made for reports (which agents Fig. 1b shows) |
//!
//! The order of draws inside a stream is part of the contract and is documented where
//! the draws are made ([`crate::env`], [`crate::agent`]).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The generator used for every stream (serialisable, so checkpoints can hold it).
pub type StreamRng = ChaCha8Rng;

/// A named stream of the run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stream {
    /// Environment draw.
    Environment,
    /// Plant noise: s0, reward noise, state noise.
    PlantNoise,
    /// Simulated message loss.
    Network,
    /// Direct-search rollouts.
    Search,
    /// Random graph of one round.
    Topology(u64),
    /// Exploration noise of one agent.
    Exploration(usize),
    /// One evaluation rollout.
    Evaluation(u64),
    /// Report choices.
    Pick,
}

impl Stream {
    /// The ChaCha stream id of this stream (see the module table).
    pub fn id(self) -> u64 {
        const INDEX_MASK: u64 = (1 << 56) - 1;
        match self {
            Self::Environment => 1,
            Self::PlantNoise => 2,
            Self::Network => 3,
            Self::Search => 4,
            Self::Topology(t) => (5 << 56) | (t & INDEX_MASK),
            Self::Exploration(i) => (6 << 56) | (i as u64 & INDEX_MASK),
            Self::Evaluation(k) => (7 << 56) | (k & INDEX_MASK),
            Self::Pick => 8,
        }
    }
}

/// The generator of `stream` for the run seeded with `seed`.
pub fn stream(seed: u64, stream: Stream) -> StreamRng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream.id());
    rng
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: u64 = stream(7, Stream::Exploration(3)).random();
        let b: u64 = stream(7, Stream::Exploration(3)).random();
        let c: u64 = stream(7, Stream::Exploration(4)).random();
        let d: u64 = stream(8, Stream::Exploration(3)).random();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
        assert_ne!(Stream::Topology(0).id(), Stream::Evaluation(0).id());
    }
}
