//! `netmarl sim`: the fault-free run of a spec in marl-core's simulator (and its
//! trace, which a plant written in another language can play back); `netmarl spec`: the
//! run spec a plant serves for the same flags.

use std::collections::VecDeque;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;

use crate::args::SpecArgs;

/// Rounds of the trailing reward window (as the plant's `mean_reward_window`).
const WINDOW: usize = 100;

/// `netmarl sim`.
#[derive(Debug, Args)]
pub struct SimArgs {
    #[command(flatten)]
    spec: SpecArgs,
    /// Rounds to simulate.
    #[arg(long, default_value_t = 10_000)]
    rounds: u64,
    /// Also write the run as JSON lines to this file: `{"spec", "s0"}`, then one line per
    /// round (`round`, `s`, `actions`, `means`, `s_next`, `rewards`), then the agents'
    /// final `theta`, `w`, `mu` and `steps`. A plant that plays it back
    /// (examples/plant-python/plant.py --replay) drives real agents to the same `theta`
    /// and `w`, bit for bit.
    #[arg(long)]
    trace: Option<PathBuf>,
}

/// `netmarl spec`.
#[derive(Debug, Args)]
pub struct SpecOnlyArgs {
    #[command(flatten)]
    spec: SpecArgs,
}

/// Prints the run spec (JSON) that `netmarl plant` serves for the same flags: what a
/// plant written in another language serves to the agents (docs/PLANT-PROTOCOL.md).
pub fn spec(args: SpecOnlyArgs) -> Result<ExitCode> {
    let spec = args.spec.spec()?;
    println!("{}", String::from_utf8(protocol::encode(&spec))?);
    Ok(ExitCode::SUCCESS)
}

/// Writes `netmarl sim --trace`'s lines.
struct Trace(BufWriter<std::fs::File>, PathBuf);

impl Trace {
    fn create(path: &std::path::Path) -> Result<Self> {
        let f = std::fs::File::create(path)
            .with_context(|| format!("cannot create the trace {}", path.display()))?;
        Ok(Self(BufWriter::new(f), path.to_owned()))
    }

    fn line(&mut self, v: &serde_json::Value) -> Result<()> {
        serde_json::to_writer(&mut self.0, v)?;
        self.0
            .write_all(b"\n")
            .with_context(|| format!("cannot write the trace {}", self.1.display()))
    }

    fn round(&mut self, sim: &marl_core::NetworkedSim) -> Result<()> {
        let (obs, rewards) = sim.last_observation();
        self.line(&serde_json::json!({
            "round": obs.round,
            "s": obs.s,
            "actions": obs.actions,
            "means": obs.means,
            "s_next": obs.s_next,
            "rewards": rewards,
        }))
    }

    fn finish(mut self, sim: &marl_core::NetworkedSim) -> Result<()> {
        let agents: Vec<_> = sim
            .agents()
            .iter()
            .enumerate()
            .map(|(i, a)| {
                serde_json::json!({
                    "id": i,
                    "theta": a.theta().as_slice(),
                    "w": a.w().as_slice(),
                    "mu": a.mu(),
                    "steps": a.steps(),
                })
            })
            .collect();
        self.line(&serde_json::json!({ "agents": agents }))?;
        self.0
            .flush()
            .with_context(|| format!("cannot write the trace {}", self.1.display()))
    }
}

/// The reference of the chaos suite: a fault-free networked run equals this simulation
/// bit for bit. Prints one JSON line with the averaged rewards.
pub fn sim(args: SimArgs) -> Result<ExitCode> {
    let spec = args.spec.spec()?;
    let model = marl_core::Model::new(spec.config.clone())?;
    let mut sim = marl_core::NetworkedSim::new(model);
    let mut trace = match &args.trace {
        Some(path) => {
            let mut t = Trace::create(path)?;
            t.line(&serde_json::json!({ "spec": spec, "s0": sim.state() }))?;
            Some(t)
        }
        None => None,
    };
    let (mut sum, mut window) = (0.0, VecDeque::with_capacity(WINDOW));
    let mut last = None;
    for _ in 0..args.rounds {
        let st = sim.step().context("the simulated run diverged")?;
        if let Some(t) = &mut trace {
            t.round(&sim)?;
        }
        sum += st.mean_reward;
        if window.len() == WINDOW {
            window.pop_front();
        }
        window.push_back(st.mean_reward);
        last = Some(st);
    }
    if let Some(t) = trace {
        t.finish(&sim)?;
    }
    let n = args.rounds.max(1) as f64;
    println!(
        "{}",
        serde_json::json!({
            "rounds": args.rounds,
            "reward_running": sum / n,
            "reward_window": window.iter().sum::<f64>() / window.len().max(1) as f64,
            "disagreement": last.map(|s| s.disagreement),
        })
    );
    Ok(ExitCode::SUCCESS)
}
