//! `netmarl`: the one binary of the project. Each subcommand is one role; this file only
//! parses arguments, initialises tracing and hands over to the role's module.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod bench;
mod bench_core;
mod keys;
mod replicate;
mod roles;

/// Fully decentralized networked actor-critic (Zhang, Yang & Başar, CDC 2018).
#[derive(Debug, Parser)]
#[command(name = "netmarl", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the plant and N agents on loopback: the main job (embedded, or --processes).
    Up(roles::UpArgs),
    /// Run the plant service (one per run).
    Plant(roles::PlantArgs),
    /// Run one agent daemon.
    Agent(roles::AgentArgs),
    /// Run the dashboard: REST API, Prometheus metrics, history and the live page.
    Dashboard(roles::DashboardArgs),
    /// Simulate a run spec fault-free (the reference of the chaos suite); prints JSON.
    Sim(roles::SimArgs),
    /// Generate a run's credentials: a CA, a certificate, key and password per role, and
    /// each role's zenoh config (mutual TLS, user/password, default-deny ACL).
    Keys(keys::KeysArgs),
    /// Exit 0 when an HTTP endpoint answers 200 (container healthchecks: no curl needed).
    Healthcheck(roles::HealthcheckArgs),
    /// Benchmark the networked runtime: rounds/s and per-phase latency vs the zenoh floor.
    BenchNet(bench::BenchNetArgs),
    /// Benchmark marl-core: simulator steps/s and the replicate workload (bench/core.py sets them beside numpy).
    BenchCore(bench_core::BenchCoreArgs),
    /// Reproduce the paper's Section V experiment (networked vs centralized, EPG vs SPG).
    Replicate(replicate::ReplicateArgs),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| protocol::secure::DEFAULT_LOG_FILTER.into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Replicate(args) => replicate::run(args),
        Command::Up(args) => roles::up(args),
        Command::BenchNet(args) => bench::run(args),
        Command::BenchCore(args) => bench_core::run(args),
        Command::Plant(args) => roles::plant(args),
        Command::Agent(args) => roles::agent(args),
        Command::Dashboard(args) => roles::dashboard(args),
        Command::Healthcheck(args) => roles::healthcheck(args),
        Command::Sim(args) => roles::sim(args),
        Command::Keys(args) => keys::run(args),
    };
    match result {
        Ok(code) => code,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
