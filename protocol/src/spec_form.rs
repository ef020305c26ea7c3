//! The run spec as it crosses the wire (protocol version 5): what the agents need, in
//! `agents`, apart from what describes only the plant, in `plant`.
//!
//! ```json
//! {"v":5,"run":"demo",
//!  "agents":{"n":3,"state_dim":1,"action_dim":1,"seed":1,"sigma":0.1,"critic":"compat",…},
//!  "timing":{…},"checkpoint_every":100,
//!  "plant":{"model":"paper","phi":0.9,"reward":"cost"}}
//! ```
//!
//! In Rust a [`RunSpec`](crate::RunSpec) keeps one [`RunConfig`] (the simulator's and the
//! agents' configuration); this module is its serde form. `plant` is optional and any
//! JSON object: the agents never read it. Only the form of netmarl's own simulated plant,
//! `{"model": "paper", "phi": …, "reward": …}`, is parsed (strictly), into the
//! configuration's `phi` and `reward`; any other description (a plant of your own saying
//! what it is) is accepted and left aside, and `phi` and `reward` then keep their
//! defaults, which nothing in an agent reads.

use marl_core::RunConfig;
use marl_core::config::{
    ActorKind, CriticPreset, MixRule, RewardSign, StepRule, TopologySpec, WeightRule,
};
use serde::{Deserialize, Serialize};

use crate::wire::Timing;

/// The state's and each agent's action's dimension this build's agents take.
pub const SCALAR: usize = 1;

/// The `model` name of netmarl's simulated plant (the paper's Section V).
pub const PAPER_MODEL: &str = "paper";

/// `RunSpec` on the wire.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WireSpec {
    /// Protocol version.
    pub v: u32,
    /// Run id.
    pub run: String,
    /// What the agents need.
    pub agents: AgentsPart,
    /// Deadlines and pacing.
    pub timing: Timing,
    /// Agents checkpoint every this many rounds.
    pub checkpoint_every: u64,
    /// What describes the plant alone (the agents never read it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plant: Option<serde_json::Value>,
}

/// The agents' part of the run spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentsPart {
    /// Number of agents.
    pub n: usize,
    /// Dimension of the state every agent observes (1 in this protocol).
    pub state_dim: usize,
    /// Dimension of each agent's action (1 in this protocol).
    pub action_dim: usize,
    /// The run's seed: feature centres, each round's random graph, exploration noise.
    pub seed: u64,
    /// Exploration standard deviation.
    pub sigma: f64,
    /// Critic features.
    pub critic: CriticPreset,
    /// Actor.
    pub actor: ActorKind,
    /// Consensus weights.
    pub weights: WeightRule,
    /// Combination of the heard critics.
    #[serde(default)]
    pub mixing: MixRule,
    /// Norm cap on received critics.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip_norm: Option<f64>,
    /// The intended gossip graph.
    pub topology: TopologySpec,
    /// Stepsize offset.
    pub t0: f64,
    /// Critic stepsize exponent.
    pub critic_exponent: f64,
    /// Actor stepsize exponent.
    pub actor_exponent: f64,
    /// Projection box of the policy parameters.
    pub theta_max: f64,
    /// Stepsize scaling with N.
    pub step_rule: StepRule,
}

/// netmarl's simulated plant, as its `plant` section describes it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperPlant {
    /// [`PAPER_MODEL`].
    pub model: String,
    /// `phi` in `s' = phi·|s| + B·a + sqrt(1 − phi²)·ξ`.
    pub phi: f64,
    /// The sign convention of its reward.
    pub reward: RewardSign,
}

/// Why a wire spec does not make a run spec (the detail a `BadSpec` carries).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum FormError {
    /// A dimension this build's agents do not take.
    #[error(
        "{what} = {got}: this protocol's agents take a scalar state and a scalar action per agent ({what} = 1)"
    )]
    Dimension {
        /// `state_dim` or `action_dim`.
        what: &'static str,
        /// What the spec said.
        got: usize,
    },
    /// `plant` is not an object, or says `"model": "paper"` without that model's form.
    #[error("plant: {0}")]
    Plant(String),
}

impl WireSpec {
    /// The wire form of a run spec.
    pub fn from_spec(v: u32, run: &str, config: &RunConfig, timing: &Timing, every: u64) -> Self {
        let c = config;
        WireSpec {
            v,
            run: run.to_owned(),
            agents: AgentsPart {
                n: c.n,
                state_dim: SCALAR,
                action_dim: SCALAR,
                seed: c.seed,
                sigma: c.sigma,
                critic: c.critic,
                actor: c.actor,
                weights: c.weights,
                mixing: c.mixing,
                clip_norm: c.clip_norm,
                topology: c.topology.clone(),
                t0: c.t0,
                critic_exponent: c.critic_exponent,
                actor_exponent: c.actor_exponent,
                theta_max: c.theta_max,
                step_rule: c.step_rule,
            },
            timing: timing.clone(),
            checkpoint_every: every,
            plant: Some(
                serde_json::to_value(PaperPlant {
                    model: PAPER_MODEL.into(),
                    phi: c.phi,
                    reward: c.reward,
                })
                .expect("the plant section serialises"),
            ),
        }
    }

    /// The configuration it describes: the agents' part, and `phi` and `reward` from a
    /// `paper` plant section (defaults otherwise).
    pub fn config(&self) -> Result<RunConfig, FormError> {
        let a = &self.agents;
        for (what, got) in [("state_dim", a.state_dim), ("action_dim", a.action_dim)] {
            if got != SCALAR {
                return Err(FormError::Dimension { what, got });
            }
        }
        let defaults = RunConfig::default();
        let (phi, reward) = match &self.plant {
            None => (defaults.phi, defaults.reward),
            Some(serde_json::Value::Object(m)) => {
                if m.get("model").and_then(|x| x.as_str()) == Some(PAPER_MODEL) {
                    let p: PaperPlant =
                        serde_json::from_value(serde_json::Value::Object(m.clone()))
                            .map_err(|e| FormError::Plant(format!("model \"paper\": {e}")))?;
                    (p.phi, p.reward)
                } else {
                    (defaults.phi, defaults.reward)
                }
            }
            Some(other) => {
                return Err(FormError::Plant(format!(
                    "expected an object, got {}",
                    kind(other)
                )));
            }
        };
        Ok(RunConfig {
            seed: a.seed,
            n: a.n,
            phi,
            sigma: a.sigma,
            reward,
            critic: a.critic,
            actor: a.actor,
            weights: a.weights,
            mixing: a.mixing,
            clip_norm: a.clip_norm,
            topology: a.topology.clone(),
            t0: a.t0,
            critic_exponent: a.critic_exponent,
            actor_exponent: a.actor_exponent,
            theta_max: a.theta_max,
            step_rule: a.step_rule,
        })
    }
}

fn kind(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}
