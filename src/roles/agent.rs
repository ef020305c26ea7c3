//! `netmarl agent`: one agent daemon.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;

use super::{runtime, shutdown_signal};
use crate::args::{HttpAuthArgs, NetArgs};

/// `netmarl agent`.
#[derive(Debug, Args)]
pub struct AgentArgs {
    /// Agent id, 0..N.
    #[arg(long)]
    id: usize,
    /// Run id.
    #[arg(long, default_value = "default", env = "NETMARL_RUN")]
    run: String,
    #[command(flatten)]
    net: NetArgs,
    /// Directory for the agent checkpoint.
    #[arg(long, default_value = "netmarl-data", env = "NETMARL_DATA_DIR")]
    data_dir: PathBuf,
    /// Discard this agent's files in --data-dir left by another run instead of refusing.
    #[arg(long)]
    fresh: bool,
    /// Address of /healthz, /metrics, /state.
    #[arg(long)]
    http: Option<SocketAddr>,
    #[command(flatten)]
    http_auth: HttpAuthArgs,
    /// How long to wait for the plant's run spec, seconds.
    #[arg(long, default_value_t = 60)]
    spec_timeout_s: u64,
}

/// Runs one agent until a shutdown signal; prints its final state as one JSON line.
pub fn agent(args: AgentArgs) -> Result<ExitCode> {
    let opts = agent_daemon::AgentOptions {
        id: args.id,
        run: args.run,
        network: args.net.options().into(),
        data: runtime::data_dir::DataDir {
            path: args.data_dir,
            fresh: args.fresh,
        },
        http: args.http,
        http_auth: args.http_auth.reader(&args.net)?,
        spec_timeout: Duration::from_secs(args.spec_timeout_s),
    };
    let view = runtime()?
        .block_on(agent_daemon::run(opts, shutdown_signal()))
        .context("agent failed")?;
    // The final state, one JSON line on stdout, for scripts and benchmarks.
    println!("{}", serde_json::to_string(&view)?);
    Ok(ExitCode::SUCCESS)
}
