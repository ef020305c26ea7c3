//! `netmarl plant`: the plant service (one per run).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;
use tracing::info;

use super::{runtime, shutdown_signal};
use crate::args::{HttpAuthArgs, NetArgs, SpecArgs};

/// `netmarl plant`.
#[derive(Debug, Args)]
pub struct PlantArgs {
    #[command(flatten)]
    spec: SpecArgs,
    #[command(flatten)]
    net: NetArgs,
    /// Directory for the plant checkpoint.
    #[arg(long, default_value = "netmarl-data", env = "NETMARL_DATA_DIR")]
    data_dir: PathBuf,
    /// Discard the plant's files in --data-dir left by another run instead of refusing.
    #[arg(long)]
    fresh: bool,
    /// Address of /healthz, /metrics, /state.
    #[arg(long)]
    http: Option<SocketAddr>,
    #[command(flatten)]
    http_auth: HttpAuthArgs,
    /// Stop after this many rounds.
    #[arg(long)]
    rounds: Option<u64>,
}

/// Runs the plant until its rounds are done or a shutdown signal; prints its final state
/// as one JSON line on stdout.
pub fn plant(args: PlantArgs) -> Result<ExitCode> {
    let opts = env_sim::PlantOptions {
        spec: args.spec.spec()?,
        network: args.net.options().into(),
        data: runtime::data_dir::DataDir {
            path: args.data_dir,
            fresh: args.fresh,
        },
        http: args.http,
        http_auth: args.http_auth.reader(&args.net)?,
        rounds: args.rounds,
    };
    let view = runtime()?
        .block_on(env_sim::run(opts, shutdown_signal()))
        .context("plant failed")?;
    info!(
        rounds = view.rounds_run,
        round = view.round,
        missing = view.missing_actions,
        "plant stopped"
    );
    // The final state, one JSON line on stdout, for scripts and tests.
    println!("{}", serde_json::to_string(&view)?);
    Ok(ExitCode::SUCCESS)
}
