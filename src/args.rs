//! The flags every role shares: zenoh networking ([`NetArgs`]) and the run spec
//! ([`SpecArgs`]), with the round trip flags → [`RunSpec`] → flags that `up --processes`
//! relies on to start a `netmarl plant` with the spec it was given.
//!
//! Every field of [`RunSpec`] (its [`RunConfig`] and [`Timing`] included) has exactly one
//! flag here and [`SpecArgs::to_args`] renders every flag; the tests below fail when a
//! field or a flag is added on one side only.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser};
use marl_core::config::{
    ActorKind, CriticPreset, MixRule, RewardSign, RunConfig, StepRule, TopologySpec, WeightRule,
};
use protocol::{NetOptions, PROTOCOL_VERSION, RunSpec, Timing};

/// Zenoh networking flags shared by every role.
#[derive(Debug, Clone, Args)]
pub struct NetArgs {
    /// Endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:7447.
    #[arg(short = 'l', long = "listen")]
    listen: Vec<String>,
    /// Endpoint to dial (repeatable). With discovery (the default) one is enough: the
    /// plant's, or the site's router's; the other processes are found through it. With
    /// --discovery off an agent dials the plant and every agent with a higher id: peers
    /// do not relay, so two agents without a session never hear each other (each then
    /// reports the other unreachable).
    #[arg(short = 'e', long = "connect")]
    connect: Vec<String>,
    /// How to find peers beyond the endpoints dialed: `gossip` (the default: learn the
    /// other processes from the peers dialed, so an agent needs only the plant's or a
    /// router's locator), `multicast` (gossip and LAN multicast, e.g. one docker bridge),
    /// `off` (explicit wiring: only the endpoints dialed; use it for a full endpoint list,
    /// as a pair that both sides dial can be left split).
    #[arg(long, value_enum, default_value_t = DiscoveryArg::Gossip, env = "NETMARL_DISCOVERY")]
    discovery: DiscoveryArg,
    /// Same as `--discovery multicast`.
    #[arg(long, env = "NETMARL_SCOUTING")]
    scouting: bool,
    /// Zenoh JSON5 config file applied before netmarl's settings.
    #[arg(long = "zenoh-config", env = "NETMARL_ZENOH_CONFIG")]
    zenoh_config: Option<PathBuf>,
    /// Link lease in ms (failure detection time); use one value everywhere.
    #[arg(long, default_value_t = 1000)]
    lease_ms: u64,
    /// Per-round messages on a best-effort companion link (a `udp/` one beside each
    /// `tcp/H:P` endpoint, same port; QUIC datagrams on `quic/`); `off`: every message
    /// on the reliable link.
    #[arg(long, value_enum, default_value_t = Lane::Off, env = "NETMARL_LOSSY_LANE")]
    lossy_lane: Lane,
}

/// Who may read a role's HTTP (`/state`, `/metrics`; the dashboard's page and API):
/// shared by every role that serves HTTP.
#[derive(Debug, Clone, Args)]
pub struct HttpAuthArgs {
    /// File holding the hex SHA-256 of the bearer token that HTTP reads require
    /// (`/healthz` stays open). Default: when --zenoh-config is a role config of a
    /// `netmarl keys` set, that set's http.sha256, so a secure role never serves its state
    /// openly; otherwise none.
    #[arg(long, env = "NETMARL_HTTP_AUTH")]
    http_auth: Option<PathBuf>,
}

impl HttpAuthArgs {
    /// The reader guard these flags (and `net`'s --zenoh-config) ask for.
    pub fn reader(&self, net: &NetArgs) -> Result<Option<runtime::http::ReaderAuth>> {
        let digest = match (&self.http_auth, &net.zenoh_config) {
            (Some(file), _) => {
                let text = std::fs::read_to_string(file)
                    .with_context(|| format!("cannot read --http-auth {}", file.display()))?;
                Some(parse_digest_file(file, &text)?)
            }
            (None, Some(config)) => protocol::secure::http_digest_for(config)?,
            (None, None) => None,
        };
        Ok(digest.map(runtime::http::ReaderAuth::new))
    }
}

fn parse_digest_file(file: &std::path::Path, text: &str) -> Result<[u8; 32]> {
    protocol::secure::parse_http_digest(text.trim()).with_context(|| {
        format!(
            "--http-auth {}: expected the 64 hex digits of a SHA-256 (e.g. the http.sha256 `netmarl keys` writes)",
            file.display()
        )
    })
}

/// `--discovery` (`protocol::net::Discovery`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DiscoveryArg {
    /// Explicit endpoints only.
    Off,
    /// Peers learned through the sessions a process has.
    Gossip,
    /// Gossip and LAN multicast.
    Multicast,
}

impl From<DiscoveryArg> for protocol::net::Discovery {
    fn from(d: DiscoveryArg) -> Self {
        match d {
            DiscoveryArg::Off => Self::Off,
            DiscoveryArg::Gossip => Self::Gossip,
            DiscoveryArg::Multicast => Self::Multicast,
        }
    }
}

/// The `--discovery` value that gives `d` (what `up --processes` passes its roles).
pub fn discovery_flag(d: protocol::net::Discovery) -> &'static str {
    match d {
        protocol::net::Discovery::Off => "off",
        protocol::net::Discovery::Gossip => "gossip",
        protocol::net::Discovery::Multicast => "multicast",
    }
}

/// `--lossy-lane`: whether per-round messages get a best-effort link of their own
/// (`protocol::net::lane_endpoints`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Lane {
    /// A best-effort companion beside every reliable link.
    On,
    /// Reliable links only.
    Off,
}

impl Lane {
    /// Whether the lane is on.
    pub fn on(self) -> bool {
        self == Lane::On
    }

    /// The flag value (`on`, `off`).
    pub fn as_str(self) -> &'static str {
        match self {
            Lane::On => "on",
            Lane::Off => "off",
        }
    }
}

impl std::fmt::Display for Lane {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl NetArgs {
    /// The networking options these flags describe.
    pub fn options(&self) -> NetOptions {
        NetOptions {
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            discovery: if self.scouting {
                protocol::net::Discovery::Multicast
            } else {
                self.discovery.into()
            },
            config_file: self.zenoh_config.clone(),
            lease_ms: self.lease_ms,
            lossy_lane: self.lossy_lane.on(),
        }
    }
}

/// The run spec the plant serves.
#[derive(Debug, Clone, Args)]
pub struct SpecArgs {
    /// Run id: the key prefix `netmarl/<run>/`.
    #[arg(long, default_value = "default", env = "NETMARL_RUN")]
    run: String,
    /// Number of agents.
    #[arg(long, default_value_t = 20)]
    n: usize,
    /// Run seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Plant coefficient phi in s' = phi|s| + B·a + sqrt(1 - phi²) ξ.
    #[arg(long, default_value_t = RunConfig::default().phi)]
    phi: f64,
    /// Exploration standard deviation of every agent's Gaussian policy.
    #[arg(long, default_value_t = RunConfig::default().sigma)]
    sigma: f64,
    /// Critic preset: compat or paper.
    #[arg(long, default_value = "compat")]
    critic: CriticPreset,
    /// Actor: epg, spg or natural.
    #[arg(long, default_value = "epg")]
    actor: ActorKind,
    /// Consensus weights: uniform or metropolis.
    #[arg(long, default_value = "uniform")]
    weights: WeightRule,
    /// Combination of the heard critics: weighted (the paper's), trimmed:F or median
    /// (robust against F misbehaving neighbours; needs 2F + 1 neighbours, see SECURITY.md).
    #[arg(long, default_value = "weighted")]
    mixing: MixRule,
    /// Cap on the norm of every received critic vector (scaled down to it before mixing,
    /// counted); default: no cap.
    #[arg(long)]
    clip_norm: Option<f64>,
    /// Intended graph: random, full, ring or `0-1,1-2,...`.
    #[arg(long, default_value = "random")]
    topology: TopologySpec,
    /// Reward sign: cost or paper-literal.
    #[arg(long, default_value = "cost")]
    reward: RewardSign,
    /// Stepsize offset t0 in (t + t0)^-x.
    #[arg(long, default_value_t = RunConfig::default().t0)]
    t0: f64,
    /// Critic stepsize exponent (the paper's 0.65).
    #[arg(long, default_value_t = RunConfig::default().critic_exponent)]
    critic_exponent: f64,
    /// Actor stepsize exponent (the paper's 0.85).
    #[arg(long, default_value_t = RunConfig::default().actor_exponent)]
    actor_exponent: f64,
    /// Projection box of θ: every coordinate is clipped to [-theta_max, theta_max].
    #[arg(long, default_value_t = RunConfig::default().theta_max)]
    theta_max: f64,
    /// How the stepsizes scale with N, with κ = max(1, N/20): `scaled` divides the actor's
    /// schedule by κ and shifts the critic's offset to t0·κ^(1/x), so both start κ times
    /// lower (the same as `paper` up to N = 20); `paper` keeps the paper's schedule at every N.
    #[arg(long, default_value_t = RunConfig::default().step_rule)]
    step_rule: StepRule,
    /// Longest wait for a neighbour's gossip per round, ms.
    #[arg(long, default_value_t = Timing::default().gossip_deadline_ms)]
    gossip_deadline_ms: u64,
    /// Longest wait of the plant for an agent's action per round, ms (barrier rounds; a
    /// missing action is held).
    #[arg(long, default_value_t = Timing::default().action_deadline_ms)]
    action_deadline_ms: u64,
    /// Plant clock period in ms: the plant ticks every P ms whatever arrives (a field
    /// plant); 0 = barrier rounds, as fast as the agents answer (training).
    #[arg(long, default_value_t = 0)]
    period_ms: u64,
    /// Waits: adaptive (each peer is waited for as long as its recent delays justify,
    /// capped by the deadlines above), loaded (adaptive, and a message late within the
    /// clean floor counts as slow, not lost: for a host whose cores are all busy) or fixed
    /// (always the full deadline).
    #[arg(long, default_value_t = Timing::default().deadlines)]
    deadlines: protocol::Deadlines,
    /// How long the plant waits for every agent before round 0, ms.
    #[arg(long, default_value_t = Timing::default().start_timeout_ms)]
    start_timeout_ms: u64,
    /// Checkpoint every this many rounds.
    #[arg(long, default_value_t = 100)]
    checkpoint_every: u64,
}

/// A command line of nothing but [`SpecArgs`] (for [`SpecArgs::from_flags`]).
#[derive(Parser)]
struct SpecOnly {
    #[command(flatten)]
    spec: SpecArgs,
}

impl SpecArgs {
    /// Parses spec flags alone (`["--n", "4", "--seed", "2"]`); every other flag is
    /// refused. Benchmarks and tests build their specs with it.
    pub fn from_flags<I, T>(flags: I) -> Result<Self, clap::Error>
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        let argv = std::iter::once(std::ffi::OsString::from("netmarl"))
            .chain(flags.into_iter().map(Into::into));
        SpecOnly::try_parse_from(argv).map(|p| p.spec)
    }

    /// The run id.
    pub fn run(&self) -> &str {
        &self.run
    }

    /// These flags as command-line arguments (to start a `netmarl plant` with them).
    pub fn to_args(&self) -> Vec<String> {
        let pairs: [(&str, String); 22] = [
            ("--run", self.run.clone()),
            ("--n", self.n.to_string()),
            ("--seed", self.seed.to_string()),
            ("--phi", self.phi.to_string()),
            ("--sigma", self.sigma.to_string()),
            ("--critic", self.critic.to_string()),
            ("--actor", self.actor.to_string()),
            ("--weights", self.weights.to_string()),
            ("--mixing", self.mixing.to_string()),
            ("--topology", self.topology.to_string()),
            ("--reward", self.reward.to_string()),
            ("--t0", self.t0.to_string()),
            ("--critic-exponent", self.critic_exponent.to_string()),
            ("--actor-exponent", self.actor_exponent.to_string()),
            ("--theta-max", self.theta_max.to_string()),
            ("--step-rule", self.step_rule.to_string()),
            ("--gossip-deadline-ms", self.gossip_deadline_ms.to_string()),
            ("--action-deadline-ms", self.action_deadline_ms.to_string()),
            ("--period-ms", self.period_ms.to_string()),
            ("--deadlines", self.deadlines.to_string()),
            ("--start-timeout-ms", self.start_timeout_ms.to_string()),
            ("--checkpoint-every", self.checkpoint_every.to_string()),
        ];
        let mut args: Vec<String> = pairs
            .into_iter()
            .flat_map(|(k, v)| [k.to_owned(), v])
            .collect();
        if let Some(c) = self.clip_norm {
            args.extend(["--clip-norm".to_owned(), c.to_string()]);
        }
        args
    }

    /// The run spec these flags describe, validated.
    pub fn spec(&self) -> Result<RunSpec> {
        let config = RunConfig {
            seed: self.seed,
            n: self.n,
            phi: self.phi,
            sigma: self.sigma,
            reward: self.reward,
            critic: self.critic,
            actor: self.actor,
            weights: self.weights,
            mixing: self.mixing,
            clip_norm: self.clip_norm,
            topology: self.topology.clone(),
            t0: self.t0,
            critic_exponent: self.critic_exponent,
            actor_exponent: self.actor_exponent,
            theta_max: self.theta_max,
            step_rule: self.step_rule,
        };
        config.validate().context("invalid run configuration")?;
        protocol::Keys::new(&self.run)?;
        if self.action_deadline_ms <= self.gossip_deadline_ms {
            bail!(
                "--action-deadline-ms ({}) must exceed --gossip-deadline-ms ({}): agents answer after their gossip wait",
                self.action_deadline_ms,
                self.gossip_deadline_ms
            );
        }
        if self.checkpoint_every == 0 {
            bail!("--checkpoint-every must be at least 1");
        }
        Ok(RunSpec {
            v: PROTOCOL_VERSION,
            run: self.run.clone(),
            config,
            timing: Timing {
                gossip_deadline_ms: self.gossip_deadline_ms,
                action_deadline_ms: self.action_deadline_ms,
                period_ms: self.period_ms,
                start_timeout_ms: self.start_timeout_ms,
                deadlines: self.deadlines,
            },
            checkpoint_every: self.checkpoint_every,
        })
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use clap::CommandFactory;
    use serde_json::Value;

    use super::*;

    /// Every spec flag with a value that differs from its default (and keeps the spec
    /// valid). Adding a flag to [`SpecArgs`] without a row here fails
    /// `every_spec_flag_sets_one_field_and_survives_to_args`.
    const NON_DEFAULT: &[(&str, &str)] = &[
        ("--run", "other-run"),
        ("--n", "7"),
        ("--seed", "42"),
        ("--phi", "0.5"),
        ("--sigma", "0.25"),
        ("--critic", "paper"),
        ("--actor", "spg"),
        ("--weights", "metropolis"),
        ("--mixing", "trimmed:1"),
        ("--clip-norm", "3.5"),
        ("--topology", "0-1,1-2,2-3,3-4,4-5,5-6"),
        ("--reward", "paper-literal"),
        ("--t0", "1.5"),
        ("--critic-exponent", "0.6"),
        ("--actor-exponent", "0.9"),
        ("--theta-max", "5"),
        ("--step-rule", "paper"),
        ("--gossip-deadline-ms", "123"),
        ("--action-deadline-ms", "456"),
        ("--period-ms", "7"),
        ("--deadlines", "fixed"),
        ("--start-timeout-ms", "8900"),
        ("--checkpoint-every", "11"),
    ];

    /// The spec as `field -> value`, `config` and `timing` flattened one level
    /// (`config.n`, `timing.period_ms`, `run`, ...).
    fn fields(spec: &RunSpec) -> BTreeMap<String, Value> {
        let Value::Object(top) = serde_json::to_value(spec).unwrap() else {
            panic!("a RunSpec serialises to an object")
        };
        let mut out = BTreeMap::new();
        for (k, v) in top {
            match v {
                Value::Object(inner) => {
                    out.extend(inner.into_iter().map(|(ik, iv)| (format!("{k}.{ik}"), iv)))
                }
                v => {
                    out.insert(k, v);
                }
            }
        }
        out
    }

    fn parse(flags: &[&str]) -> SpecArgs {
        SpecArgs::from_flags(flags).unwrap()
    }

    #[test]
    fn the_table_names_every_spec_flag() {
        let cmd = SpecOnly::command();
        let mut declared: Vec<String> = cmd
            .get_arguments()
            .filter_map(|a| a.get_long().map(|l| format!("--{l}")))
            .filter(|l| l != "--help")
            .collect();
        declared.sort();
        let mut tabled: Vec<String> = NON_DEFAULT.iter().map(|(f, _)| f.to_string()).collect();
        tabled.sort();
        assert_eq!(
            declared, tabled,
            "every SpecArgs flag needs a row in NON_DEFAULT"
        );
    }

    #[test]
    fn every_spec_flag_sets_one_field_and_survives_to_args() {
        let default = fields(&parse(&[]).spec().unwrap());
        let argv: Vec<&str> = NON_DEFAULT.iter().flat_map(|(f, v)| [*f, *v]).collect();
        let changed_args = parse(&argv);
        let changed = fields(&changed_args.spec().unwrap());
        // Every field of the spec but the constants of the wire form (the protocol
        // version, the scalar dimensions, the simulated plant's model name) moves with
        // some flag: a field added to RunSpec / RunConfig / Timing without a flag stays at
        // its default here.
        let constant = ["v", "agents.state_dim", "agents.action_dim", "plant.model"];
        let unchanged: Vec<&String> = changed
            .iter()
            .filter(|(k, v)| !constant.contains(&k.as_str()) && default.get(*k) == Some(*v))
            .map(|(k, _)| k)
            .collect();
        assert!(
            unchanged.is_empty(),
            "fields no flag changes: {unchanged:?}"
        );
        assert_eq!(
            changed.len() - constant.len(),
            NON_DEFAULT.len(),
            "one spec field per flag: {:?}",
            changed.keys().collect::<Vec<_>>()
        );
        // And to_args renders every flag: the spec survives flags -> args -> flags.
        let rendered = changed_args.to_args();
        let again = SpecArgs::from_flags(&rendered).unwrap().spec().unwrap();
        assert_eq!(again, changed_args.spec().unwrap(), "{rendered:?}");
        assert_eq!(
            parse(&[]).to_args().len() + 2,
            rendered.len(),
            "defaults render every flag but the optional --clip-norm"
        );
    }

    #[test]
    fn default_flags_give_the_default_run_config() {
        let spec = parse(&[]).spec().unwrap();
        assert_eq!(spec.config, RunConfig::default());
        assert_eq!(spec.timing, Timing::default());
        let again = SpecArgs::from_flags(parse(&[]).to_args())
            .unwrap()
            .spec()
            .unwrap();
        assert_eq!(again, spec);
    }

    #[test]
    fn deadlines_must_leave_room_for_the_gossip_wait() {
        let a = parse(&["--gossip-deadline-ms", "500", "--action-deadline-ms", "400"]);
        let err = a.spec().unwrap_err().to_string();
        assert!(err.contains("must exceed --gossip-deadline-ms"), "{err}");
        let err = parse(&["--checkpoint-every", "0"])
            .spec()
            .unwrap_err()
            .to_string();
        assert!(err.contains("--checkpoint-every"), "{err}");
    }

    #[test]
    fn other_flags_are_refused() {
        assert!(SpecArgs::from_flags(["--listen", "tcp/127.0.0.1:1"]).is_err());
    }
}
