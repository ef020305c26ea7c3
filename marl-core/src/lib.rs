//! Sans-IO core of netmarl: the networked actor-critic of Zhang, Yang & Başar,
//! "Networked Multi-Agent Reinforcement Learning in Continuous Spaces" (CDC 2018).
//!
//! Plant model, features, Gaussian linear policies, the critic as a pluggable feature
//! map, consensus weights, the agent state machine, the centralized baseline, graph
//! schedules, a deterministic simulator, Monte-Carlo evaluation and the paper-replication
//! experiment.
//!
//! **Invariant: this crate never reads the clock, the network or a file, and never
//! spawns a thread.** Time (rounds) and randomness (named streams of one seed, see
//! [`rng`]) are inputs, so the simulator and the networked runtime run the same algorithm
//! and produce the same bits.

pub mod agent;
pub mod centralized;
pub mod config;
pub mod consensus;
pub mod critic;
pub mod env;
pub mod eval;
mod exp_table;
pub mod experiment;
pub mod features;
pub mod linalg;
pub mod model;
pub mod policy;
pub mod rng;
pub mod sim;
pub mod topology;

pub use agent::{
    Action, Agent, AgentError, AgentSnapshot, Gossip, MixReport, Observation, Received,
};
pub use centralized::Centralized;
pub use config::{
    ActorKind, ConfigError, CriticPreset, MixRule, RewardSign, RunConfig, StepRule, TopologySpec,
    WeightRule,
};
pub use model::Model;
/// Re-exported so that runtimes use the same vector type.
pub use nalgebra;
pub use sim::{CentralizedSim, NetworkedSim, RoundStats, SimNetwork};
