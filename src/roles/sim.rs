//! `netmarl sim`: the fault-free run of a spec in marl-core's simulator.

use std::collections::VecDeque;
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
}

/// The reference of the chaos suite: a fault-free networked run equals this simulation
/// bit for bit. Prints one JSON line with the averaged rewards.
pub fn sim(args: SimArgs) -> Result<ExitCode> {
    let spec = args.spec.spec()?;
    let model = marl_core::Model::new(spec.config.clone())?;
    let mut sim = marl_core::NetworkedSim::new(model);
    let (mut sum, mut window) = (0.0, VecDeque::with_capacity(WINDOW));
    let mut last = None;
    for _ in 0..args.rounds {
        let st = sim.step().context("the simulated run diverged")?;
        sum += st.mean_reward;
        if window.len() == WINDOW {
            window.pop_front();
        }
        window.push_back(st.mean_reward);
        last = Some(st);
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
