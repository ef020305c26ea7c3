//! Run configuration: everything that defines one run of the algorithm, and its validation.
//!
//! A [`RunConfig`] plus its seed fully determines a run: the simulator and the networked
//! runtime build the same [`crate::Model`] from it and therefore compute the same numbers.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Upper bound on the number of agents a run may have (everything is sized from `n`).
pub const MAX_AGENTS: usize = 1000;

/// Sign convention of the rewards (docs/ALGORITHM.md).
///
/// The paper writes `R_i = k0 + ka*a_i^2 + ks*s^2` with positive coefficients and says
/// "maximize", which is unbounded; `Cost` negates it so the agents regulate the state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardSign {
    /// `R_i = -(k0 + ka*a_i^2 + ks*s^2)`: a cost to minimise (the default).
    Cost,
    /// `R_i = +(k0 + ka*a_i^2 + ks*s^2)`: the paper's text taken literally.
    PaperLiteral,
}

impl RewardSign {
    /// The factor the quadratic is multiplied by.
    pub fn factor(self) -> f64 {
        match self {
            Self::Cost => -1.0,
            Self::PaperLiteral => 1.0,
        }
    }
}

/// Critic feature map (docs/ALGORITHM.md, "Critic presets").
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CriticPreset {
    /// The paper's `Q = w1 a'E(s)a + a'F(s) w[2..K-1] + wK`, K = 5.
    Paper,
    /// Compatible features `(a_j - eta_j)/sigma * psi_j(s)` plus 9 state RBFs, K = 5N + 9.
    Compat,
}

/// Actor step (docs/ALGORITHM.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActorKind {
    /// Expected policy gradient, Corollary 1 closed form (the paper's).
    Epg,
    /// Stochastic policy gradient `delta * grad log pi`.
    Spg,
    /// Natural gradient with compatible features: `theta_i += beta * w_i[block i]` (compat only).
    Natural,
}

/// The number of agents the stepsize schedule was tuned at (the paper's Section V, N = 20).
pub const STEP_RULE_REFERENCE_N: usize = 20;

/// How the stepsizes scale with the number of agents (ARCHITECTURE.md, "Stepsizes across N").
///
/// With `kappa = max(1, N / 20)`, the ratio of N to the size the schedule was tuned at:
///
/// * the plant's joint input `B·a` sums N actuator gains, so one actor step moves the
///   closed loop about `kappa` times further than at N = 20: `Scaled` divides the actor
///   schedule by `kappa`;
/// * the compatible critic's squared feature norm grows like N, so the TD iteration's
///   gain `beta_w·||phi||^2` would start `kappa` times higher: `Scaled` shifts the critic
///   schedule's offset to `t0·kappa^(1/x)`, which starts the gain where N = 20 starts it
///   and never lets it exceed that, while the stepsize decays more slowly than `1/kappa`
///   times the paper's.
///
/// Both are the identity up to N = 20, and both keep Assumption 6 (sums diverge, squares
/// converge, the actor on the slower time scale).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StepRule {
    /// Critic `(t + t0·kappa^(1/x_w))^-x_w`, actor `(t + t0)^-x_theta / kappa` (the default).
    #[default]
    Scaled,
    /// The paper's `(t + t0)^-x` for both at every N.
    Paper,
}

impl StepRule {
    /// What a run spec or checkpoint stamp written before the rule existed meant.
    pub fn legacy() -> Self {
        Self::Paper
    }

    /// `kappa`: 1 under `Paper`, `max(1, n / 20)` under `Scaled`.
    pub fn kappa(self, n: usize) -> f64 {
        match self {
            Self::Paper => 1.0,
            Self::Scaled => (n as f64 / STEP_RULE_REFERENCE_N as f64).max(1.0),
        }
    }

    /// The critic schedule's offset at `n` agents, for the configured `t0` and exponent.
    pub fn critic_t0(self, n: usize, t0: f64, critic_exponent: f64) -> f64 {
        t0 * libm::pow(self.kappa(n), 1.0 / critic_exponent)
    }

    /// The factor the actor schedule is multiplied by at `n` agents.
    pub fn actor_factor(self, n: usize) -> f64 {
        1.0 / self.kappa(n)
    }
}

/// How an agent turns its neighbour set into consensus weights (computed locally).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WeightRule {
    /// `c(i,j) = 1/(1 + d_i)` over `N_i ∪ {i}`: row-stochastic.
    Uniform,
    /// `c(i,j) = 1/(1 + max(d_i, d_j))`, `c(i,i) = 1 - sum`: doubly stochastic on a symmetric graph.
    Metropolis,
}

/// How an agent combines its own `wt` with the ones it heard (docs/ALGORITHM.md, "Consensus weights"; robust rules in docs/SECURITY.md).
///
/// `weighted` is the paper's (8) with the [`WeightRule`]. The robust rules work per
/// coordinate over the m + 1 values (its own and the m heard): `trimmed:F` drops the F
/// largest and the F smallest and averages the rest; `median` takes the median. They bound
/// what F misbehaving neighbours can do to an honest agent only if it hears at least 2F + 1
/// others every round, and keep the honest agents in agreement only on a graph that is
/// (2F + 1)-robust (a full graph of N >= 3F + 1 is; a ring is not). With fewer than
/// 2F + 1 heard, `trimmed:F` keeps the agent's own `wt` for that round.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MixRule {
    /// The weight rule's convex combination, (8).
    #[default]
    Weighted,
    /// Coordinate-wise trimmed mean dropping F from each end.
    Trimmed(usize),
    /// Coordinate-wise median.
    Median,
}

impl fmt::Display for MixRule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Weighted => f.write_str("weighted"),
            Self::Trimmed(k) => write!(f, "trimmed:{k}"),
            Self::Median => f.write_str("median"),
        }
    }
}

impl FromStr for MixRule {
    type Err = ConfigError;
    /// `weighted`, `median`, or `trimmed:F`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let unknown = || ConfigError::UnknownName {
            what: "mixing rule",
            got: s.to_owned(),
            expected: "weighted, trimmed:F, median".to_owned(),
        };
        match s {
            "weighted" => Ok(Self::Weighted),
            "median" => Ok(Self::Median),
            _ => s
                .strip_prefix("trimmed:")
                .and_then(|f| f.parse().ok())
                .map(Self::Trimmed)
                .ok_or_else(unknown),
        }
    }
}

/// The intended communication graph.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TopologySpec {
    /// Every pair connected.
    Full,
    /// `i -- i+1 mod N`.
    Ring,
    /// The paper's i.i.d. per-round random graph with `round(2(N-1))` edges (connectivity ratio 4/N).
    Random,
    /// A fixed undirected edge list.
    Edges(Vec<(usize, usize)>),
}

macro_rules! name_enum {
    ($ty:ty, $what:literal, [$($variant:expr => $name:literal),+ $(,)?]) => {
        impl $ty {
            /// Every variant with its command-line / wire name.
            pub const ALL: &'static [($ty, &'static str)] = &[$(($variant, $name)),+];
            /// The command-line / wire name.
            pub fn name(self) -> &'static str {
                Self::ALL.iter().find(|(v, _)| *v == self).map(|(_, n)| *n).unwrap_or("?")
            }
        }
        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name())
            }
        }
        impl FromStr for $ty {
            type Err = ConfigError;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                Self::ALL
                    .iter()
                    .find(|(_, n)| *n == s)
                    .map(|(v, _)| *v)
                    .ok_or_else(|| ConfigError::UnknownName {
                        what: $what,
                        got: s.to_owned(),
                        expected: Self::ALL.iter().map(|(_, n)| *n).collect::<Vec<_>>().join(", "),
                    })
            }
        }
    };
}

name_enum!(RewardSign, "reward sign", [RewardSign::Cost => "cost", RewardSign::PaperLiteral => "paper-literal"]);
name_enum!(CriticPreset, "critic preset", [CriticPreset::Paper => "paper", CriticPreset::Compat => "compat"]);
name_enum!(ActorKind, "actor", [ActorKind::Epg => "epg", ActorKind::Spg => "spg", ActorKind::Natural => "natural"]);
name_enum!(WeightRule, "weight rule", [WeightRule::Uniform => "uniform", WeightRule::Metropolis => "metropolis"]);
name_enum!(StepRule, "step rule", [StepRule::Scaled => "scaled", StepRule::Paper => "paper"]);

impl FromStr for TopologySpec {
    type Err = ConfigError;
    /// `full`, `ring`, `random`, or an edge list `0-1,1-2,...`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "full" => Ok(Self::Full),
            "ring" => Ok(Self::Ring),
            "random" => Ok(Self::Random),
            list => list
                .split(',')
                .map(|e| {
                    let (a, b) = e
                        .split_once('-')
                        .ok_or_else(|| ConfigError::BadEdge(e.to_owned()))?;
                    let a = a
                        .trim()
                        .parse()
                        .map_err(|_| ConfigError::BadEdge(e.to_owned()))?;
                    let b = b
                        .trim()
                        .parse()
                        .map_err(|_| ConfigError::BadEdge(e.to_owned()))?;
                    Ok((a, b))
                })
                .collect::<Result<Vec<_>, _>>()
                .map(Self::Edges),
        }
    }
}

impl fmt::Display for TopologySpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Full => f.write_str("full"),
            Self::Ring => f.write_str("ring"),
            Self::Random => f.write_str("random"),
            Self::Edges(edges) => {
                let parts: Vec<String> = edges.iter().map(|(a, b)| format!("{a}-{b}")).collect();
                f.write_str(&parts.join(","))
            }
        }
    }
}

/// Everything that defines a run. Defaults are the paper's Section V setup with the
/// product presets (`compat` critic, `epg` actor, `uniform` weights, `random` graph).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Run seed: every random stream of the run is derived from it (see [`crate::rng`]).
    pub seed: u64,
    /// Number of agents N.
    pub n: usize,
    /// Plant coefficient `phi` in `s' = phi|s| + B·a + sqrt(1-phi^2) xi`.
    pub phi: f64,
    /// Exploration standard deviation of every agent's Gaussian policy.
    pub sigma: f64,
    /// Reward sign convention.
    pub reward: RewardSign,
    /// Critic feature map.
    pub critic: CriticPreset,
    /// Actor step.
    pub actor: ActorKind,
    /// Consensus weight rule.
    pub weights: WeightRule,
    /// How the heard critics are combined (robust rules against misbehaving neighbours).
    #[serde(default)]
    pub mixing: MixRule,
    /// Norm cap on every received critic vector: a neighbour's `wt` with `||wt|| > c` is
    /// scaled to norm `c` before mixing (counted in [`crate::agent::MixReport::clipped`]).
    /// `None` (the default) mixes what arrives.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip_norm: Option<f64>,
    /// Intended communication graph.
    pub topology: TopologySpec,
    /// Stepsize offset: `beta_t = (t + t0)^-x`; `t0 = 1` is the paper's literal schedule.
    pub t0: f64,
    /// Critic stepsize exponent (paper: 0.65).
    pub critic_exponent: f64,
    /// Actor stepsize exponent (paper: 0.85).
    pub actor_exponent: f64,
    /// Projection box for theta: every coordinate is clipped to `[-theta_max, theta_max]`.
    pub theta_max: f64,
    /// How the stepsizes scale with N. A spec written before the rule existed means
    /// [`StepRule::Paper`]; [`RunConfig::default`] is [`StepRule::Scaled`].
    #[serde(default = "StepRule::legacy")]
    pub step_rule: StepRule,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            n: 20,
            phi: 0.9,
            sigma: 0.1,
            reward: RewardSign::Cost,
            critic: CriticPreset::Compat,
            actor: ActorKind::Epg,
            weights: WeightRule::Uniform,
            mixing: MixRule::Weighted,
            clip_norm: None,
            topology: TopologySpec::Random,
            t0: 1000.0,
            critic_exponent: 0.65,
            actor_exponent: 0.85,
            theta_max: 10.0,
            step_rule: StepRule::Scaled,
        }
    }
}

/// Why a configuration was refused.
#[derive(Debug, Error, PartialEq)]
pub enum ConfigError {
    /// A name that is not one of the known values.
    #[error("unknown {what} {got:?} (expected one of: {expected})")]
    UnknownName {
        /// Which kind of name.
        what: &'static str,
        /// What was given.
        got: String,
        /// The valid names.
        expected: String,
    },
    /// An edge that is not `a-b`.
    #[error("bad edge {0:?}: expected `a-b` with agent ids")]
    BadEdge(String),
    /// A numeric field out of its range.
    #[error("{field} = {value} is out of range: {expected}")]
    OutOfRange {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
        /// What is allowed.
        expected: &'static str,
    },
    /// An explicit edge that names a missing agent or a self-loop.
    #[error("edge {0}-{1} is invalid for {2} agents (ids are 0..N, no self-loops)")]
    InvalidEdge(usize, usize, usize),
    /// The natural actor needs the compatible critic.
    #[error("actor `natural` needs critic `compat` (it reads w's per-agent blocks)")]
    NaturalNeedsCompat,
}

impl RunConfig {
    /// Checks every field; a config that passes cannot make the model panic.
    pub fn validate(&self) -> Result<(), ConfigError> {
        fn range(
            field: &'static str,
            value: f64,
            ok: bool,
            expected: &'static str,
        ) -> Result<(), ConfigError> {
            if ok && value.is_finite() {
                Ok(())
            } else {
                Err(ConfigError::OutOfRange {
                    field,
                    value,
                    expected,
                })
            }
        }
        range(
            "n",
            self.n as f64,
            (2..=MAX_AGENTS).contains(&self.n),
            "2 <= n <= 1000",
        )?;
        range(
            "phi",
            self.phi,
            (0.0..1.0).contains(&self.phi.abs()),
            "|phi| < 1",
        )?;
        range(
            "sigma",
            self.sigma,
            self.sigma > 0.0 && self.sigma <= 10.0,
            "0 < sigma <= 10",
        )?;
        range("t0", self.t0, self.t0 >= 1.0, "t0 >= 1")?;
        range(
            "critic_exponent",
            self.critic_exponent,
            self.critic_exponent > 0.5 && self.critic_exponent <= 1.0,
            "0.5 < x <= 1 (Assumption 6)",
        )?;
        range(
            "actor_exponent",
            self.actor_exponent,
            self.actor_exponent > self.critic_exponent && self.actor_exponent <= 1.0,
            "critic_exponent < x <= 1 (two time scales, Assumption 6)",
        )?;
        range(
            "theta_max",
            self.theta_max,
            self.theta_max > 0.0,
            "theta_max > 0",
        )?;
        if let TopologySpec::Edges(edges) = &self.topology {
            for &(a, b) in edges {
                if a >= self.n || b >= self.n || a == b {
                    return Err(ConfigError::InvalidEdge(a, b, self.n));
                }
            }
        }
        if self.actor == ActorKind::Natural && self.critic != CriticPreset::Compat {
            return Err(ConfigError::NaturalNeedsCompat);
        }
        if let Some(c) = self.clip_norm {
            range("clip norm", c, c.is_finite() && c > 0.0, "a finite c > 0")?;
        }
        if let MixRule::Trimmed(f) = self.mixing {
            range(
                "mixing trim F",
                f as f64,
                f >= 1 && 2 * f < self.n,
                "1 <= F and 2F < n",
            )?;
        }
        Ok(())
    }

    /// Critic stepsize `beta_w(t) = (t + t0')^-critic_exponent`, `t0'` from the step rule
    /// (`t0` itself up to N = 20).
    pub fn beta_w(&self, t: u64) -> f64 {
        let t0 = self
            .step_rule
            .critic_t0(self.n, self.t0, self.critic_exponent);
        libm::pow(t as f64 + t0, -self.critic_exponent)
    }

    /// Actor stepsize `beta_theta(t) = c (t + t0)^-actor_exponent`, `c` from the step rule
    /// (1 up to N = 20).
    pub fn beta_theta(&self, t: u64) -> f64 {
        self.step_rule.actor_factor(self.n) * libm::pow(t as f64 + self.t0, -self.actor_exponent)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_list_the_choices() {
        for (v, n) in ActorKind::ALL {
            assert_eq!(n.parse::<ActorKind>().unwrap(), *v);
            assert_eq!(v.to_string(), *n);
        }
        let err = "foo".parse::<CriticPreset>().unwrap_err();
        assert_eq!(
            err.to_string(),
            "unknown critic preset \"foo\" (expected one of: paper, compat)"
        );
        assert_eq!(
            "0-1,2-3".parse::<TopologySpec>().unwrap(),
            TopologySpec::Edges(vec![(0, 1), (2, 3)])
        );
        assert!("0-x".parse::<TopologySpec>().is_err());
    }

    #[test]
    fn validation_refuses_bad_fields() {
        assert_eq!(RunConfig::default().validate(), Ok(()));
        let bad = RunConfig {
            n: 1,
            ..RunConfig::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(ConfigError::OutOfRange { field: "n", .. })
        ));
        let bad = RunConfig {
            sigma: f64::NAN,
            ..RunConfig::default()
        };
        assert!(bad.validate().is_err());
        let bad = RunConfig {
            actor: ActorKind::Natural,
            critic: CriticPreset::Paper,
            ..RunConfig::default()
        };
        assert_eq!(bad.validate(), Err(ConfigError::NaturalNeedsCompat));
        let bad = RunConfig {
            topology: TopologySpec::Edges(vec![(0, 20)]),
            ..RunConfig::default()
        };
        assert_eq!(bad.validate(), Err(ConfigError::InvalidEdge(0, 20, 20)));
        let bad = RunConfig {
            actor_exponent: 0.6,
            ..RunConfig::default()
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn stepsizes_follow_the_schedule() {
        let c = RunConfig {
            t0: 1.0,
            ..RunConfig::default()
        };
        assert_eq!(c.beta_w(0), 1.0);
        assert!((c.beta_w(9) - 10f64.powf(-0.65)).abs() < 1e-15);
        assert!(c.beta_theta(100) < c.beta_w(100));
    }

    /// The step rule's values at several N: a change to the rule fails here.
    #[test]
    fn the_step_rule_is_the_paper_up_to_n_20_and_scales_beyond() {
        let at = |n: usize, rule: StepRule| RunConfig {
            n,
            step_rule: rule,
            ..RunConfig::default()
        };
        for n in [2, 5, 10, 20] {
            let (s, p) = (at(n, StepRule::Scaled), at(n, StepRule::Paper));
            for t in [0, 1, 999, 50_000] {
                assert_eq!(
                    s.beta_w(t).to_bits(),
                    p.beta_w(t).to_bits(),
                    "N = {n}, t = {t}"
                );
                assert_eq!(s.beta_theta(t).to_bits(), p.beta_theta(t).to_bits());
            }
        }
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs();
        for (n, kappa) in [(21, 1.05), (50, 2.5), (100, 5.0), (1000, 50.0)] {
            let (s, p) = (at(n, StepRule::Scaled), at(n, StepRule::Paper));
            assert!(close(StepRule::Scaled.kappa(n), kappa));
            // The actor: the paper's schedule divided by kappa, at every t.
            for t in [0, 10_000, 50_000] {
                assert!(
                    close(s.beta_theta(t), p.beta_theta(t) / kappa),
                    "N = {n}, t = {t}"
                );
            }
            // The critic starts kappa times lower, and decays more slowly than the
            // paper's (its ratio to the paper's grows toward 1)...
            assert!(close(s.beta_w(0), p.beta_w(0) / kappa), "N = {n}");
            let ratio = |t| s.beta_w(t) / p.beta_w(t);
            assert!(
                ratio(10_000) > ratio(0) && ratio(50_000) > ratio(10_000) && ratio(50_000) < 1.0
            );
            // ... so its TD gain, beta_w times a squared feature norm ~ N, never exceeds
            // the one the paper's schedule starts with at N = 20.
            let start_gain = at(20, StepRule::Paper).beta_w(0) * 20.0;
            for t in [0, 1, 100, 50_000] {
                assert!(
                    s.beta_w(t) * n as f64 <= start_gain * (1.0 + 1e-12),
                    "N = {n}, t = {t}"
                );
            }
        }
        // Pinned values at N = 100 (t0 = 1000, exponents 0.65 / 0.85).
        let s = at(100, StepRule::Scaled);
        assert!(close(
            StepRule::Scaled.critic_t0(100, 1000.0, 0.65),
            1000.0 * 5f64.powf(1.0 / 0.65)
        ));
        assert!(close(s.beta_w(0), 1000f64.powf(-0.65) / 5.0));
        assert!(close(s.beta_theta(0), 1000f64.powf(-0.85) / 5.0));
        assert_eq!(StepRule::Paper.kappa(100), 1.0);
        assert_eq!("paper".parse::<StepRule>().unwrap(), StepRule::Paper);
        assert_eq!(StepRule::default(), StepRule::Scaled);
    }
}
