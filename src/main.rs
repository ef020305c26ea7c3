//! `netmarl`: the one binary of the project. Each subcommand is one role; this file only
//! parses arguments, initialises tracing and hands over to the role's module of the
//! `netmarl` library.

// Every function within clippy.toml's 80 lines (tests aside): long ones hide logic.
#![warn(clippy::too_many_lines)]

use std::io::IsTerminal;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use netmarl::roles::{agent, dashboard, healthcheck, plant, router, sim};
use netmarl::{bench, bench_core, keys, plant_check, replicate, up};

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
    Up(up::UpArgs),
    /// Run the plant service (one per run).
    Plant(plant::PlantArgs),
    /// Run one agent daemon.
    Agent(agent::AgentArgs),
    /// Run the dashboard: REST API, Prometheus metrics, history and the live page.
    Dashboard(dashboard::DashboardArgs),
    /// Run a zenoh router (no run state): a site's roles dial it (with discovery on, the default),
    /// and its --connect endpoints are the other sites' routers; serves /healthz, /metrics
    /// and /state.
    Router(router::RouterArgs),
    /// Simulate a run spec fault-free (the reference of the chaos suite); prints JSON.
    Sim(sim::SimArgs),
    /// Print the run spec (JSON) `netmarl plant` serves for these flags: what a plant
    /// written in another language serves (docs/PLANT-PROTOCOL.md).
    Spec(sim::SpecOnlyArgs),
    /// Check a plant against the plant protocol: probe agents take every agent id, answer
    /// from a fixed script (with a missing, stale, future and malformed action) and check
    /// every message; prints a pass/fail table, exits 1 on a failure.
    PlantCheck(plant_check::PlantCheckArgs),
    /// Generate a run's credentials: a CA, a certificate, key and password per role, and
    /// each role's zenoh config (mutual TLS, user/password, default-deny ACL).
    Keys(keys::KeysArgs),
    /// Exit 0 when an HTTP endpoint answers 200 (container healthchecks: no curl needed).
    Healthcheck(healthcheck::HealthcheckArgs),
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
        // Colour codes only for a terminal: redirected logs stay plain text.
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Replicate(args) => replicate::run(args),
        Command::Up(args) => up::up(args),
        Command::BenchNet(args) => bench::run(args),
        Command::BenchCore(args) => bench_core::run(args),
        Command::Plant(args) => plant::plant(args),
        Command::Agent(args) => agent::agent(args),
        Command::Dashboard(args) => dashboard::dashboard(args),
        Command::Router(args) => router::router(args),
        Command::Healthcheck(args) => healthcheck::healthcheck(args),
        Command::Sim(args) => sim::sim(args),
        Command::Spec(args) => sim::spec(args),
        Command::PlantCheck(args) => plant_check::run(args),
        Command::Keys(args) => keys::run(args),
    };
    match result {
        // The whole chain on one line, once.
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
        Ok(code) => code,
    }
}
