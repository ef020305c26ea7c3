//! `netmarl up`: the plant, N agents and the dashboard on loopback, embedded in this
//! process ([`embedded`]) or as one process each ([`processes`]).
//!
//! Before anything starts, `up` checks every port it will bind and every role's claim on
//! the data directory ([`preflight`]), so a second `up` or another run's data directory
//! fails with one line that says what to change.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::Args;
use protocol::RunSpec;

use crate::args::{DiscoveryArg, Lane, SpecArgs};
use crate::roles::dashboard::{DEFAULT_DASHBOARD, read_token, token_from_env, write_token};
use crate::roles::{runtime, shutdown_signal};

pub mod embedded;
pub mod layout;
pub mod preflight;
pub mod processes;

pub use embedded::{EmbeddedRun, Outcome, run_embedded};
pub use layout::Layout;

/// `netmarl up`.
#[derive(Debug, Args)]
pub struct UpArgs {
    #[command(flatten)]
    spec: SpecArgs,
    /// Stop after this many rounds (default: until Ctrl-C).
    #[arg(long)]
    rounds: Option<u64>,
    /// Run every role as its own OS process instead of one process with N+1 sessions.
    #[arg(long)]
    processes: bool,
    /// First zenoh port: the plant listens on it, agent i on base + 1 + i (127.0.0.1).
    #[arg(long, default_value_t = 17447)]
    base_port: u16,
    /// First HTTP port: the plant's /state on it, agent i's on http_port + 1 + i.
    #[arg(long, default_value_t = 18080)]
    http_port: u16,
    /// Data directory (checkpoints); a rerun resumes from it.
    #[arg(long, default_value = "netmarl-data")]
    data_dir: PathBuf,
    /// Discard the files another run left in the data directory (every role's
    /// checkpoints, the dashboard history, agents beyond N) instead of refusing them.
    #[arg(long)]
    fresh: bool,
    /// Address of the dashboard (API, page, metrics).
    #[arg(long, default_value = DEFAULT_DASHBOARD)]
    dashboard: SocketAddr,
    /// Run without the dashboard.
    #[arg(long)]
    no_dashboard: bool,
    /// Embedded mode: `per-role` gives every role its own zenoh session over TCP
    /// loopback (the real network path, each reachable at its own endpoint); `shared`
    /// puts every role on one session (in-process delivery, no TCP between roles; only
    /// the plant's endpoint listens, so outside tools dial that one).
    #[arg(long, value_enum, default_value_t = Sessions::PerRole)]
    sessions: Sessions,
    /// Authenticated and access-controlled: generate a fresh key set for this run in
    /// <data-dir>/keys (`netmarl keys`), give every role its certificate, password and
    /// the default-deny ACL, and use quic/ endpoints. Needs `--sessions per-role`.
    #[arg(long)]
    secure: bool,
    /// Per-round messages of every role on a best-effort companion link (UDP beside TCP
    /// on the same port number, QUIC datagrams when secure); `off`: reliable links only.
    #[arg(long, value_enum, default_value_t = Lane::Off, env = "NETMARL_LOSSY_LANE")]
    lossy_lane: Lane,
    /// How the roles find each other (`--sessions per-role` and `--processes`): `gossip`
    /// (the default; `off` with --secure) has every agent and the dashboard dial the
    /// plant only and learn the others' locators from it; `multicast` adds LAN multicast;
    /// `off` is the explicit wiring, agent i dialing the plant and every agent j > i.
    #[arg(long, value_enum)]
    discovery: Option<DiscoveryArg>,
}

/// How the roles of an embedded run reach zenoh.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Sessions {
    /// One session per role, TCP over loopback between them.
    PerRole,
    /// One session for every role of the process.
    Shared,
}

/// Runs `netmarl up`.
pub fn up(args: UpArgs) -> Result<ExitCode> {
    let spec = args.spec.spec()?;
    let l = prepare(&args, &spec)?;
    banner(&args, &spec, &l);
    let token_file = if args.no_dashboard {
        None
    } else {
        let file = if token_from_env() {
            None
        } else {
            Some(write_token(&args.data_dir)?)
        };
        println!("  dashboard: http://{}/", args.dashboard);
        match &file {
            Some(f) => println!(
                "  dashboard token (pause/resume): {} (new every start)",
                f.display()
            ),
            None => println!("  dashboard token: from NETMARL_DASHBOARD_TOKEN"),
        }
        Some(file)
    };
    println!("  progress is logged by the plant every second; Ctrl-C stops everything gracefully");
    if args.processes {
        processes::up_processes(&args, &spec, &l, token_file)
    } else {
        up_embedded(&args, spec, l, token_file)
    }
}

/// Everything before a role starts: the layout, the port and data-directory checks, and
/// the key set when secure.
fn prepare(args: &UpArgs, spec: &RunSpec) -> Result<Layout> {
    let n = spec.config.n;
    if args.secure && args.sessions == Sessions::Shared {
        bail!(
            "--secure needs --sessions per-role: one shared session has no peers to authenticate"
        );
    }
    let mut l =
        Layout::loopback(n, args.base_port, args.http_port)?.lossy_lane(args.lossy_lane.on());
    let keys = std::path::absolute(args.data_dir.join("keys"))
        .context("cannot resolve the data directory")?;
    if args.secure {
        l = l.secure(keys.clone());
    }
    let shared = !args.processes && args.sessions == Sessions::Shared;
    if !shared {
        let default = if args.secure {
            DiscoveryArg::Off
        } else {
            DiscoveryArg::Gossip
        };
        l = l.discovery(args.discovery.unwrap_or(default).into());
    }
    let plan = preflight::Plan {
        shared_session: shared,
        http: true,
        dashboard: (!args.no_dashboard).then_some(args.dashboard),
    };
    // Ports first: a second `up` must not touch the running one's data directory.
    preflight::check_ports(&preflight::ports(&l, plan))?;
    let db = (!args.no_dashboard).then(|| dashboard_db(args));
    preflight::claim_all(&args.data_dir, spec, db.as_deref(), args.fresh)?;
    if args.secure {
        // A fresh key set every start; `force` removes every file of the previous one.
        protocol::secure::generate(&protocol::secure::KeyOptions {
            run: spec.run.clone(),
            agents: n,
            out: keys,
            mount: None,
            valid_days: 30,
            force: true,
        })?;
    }
    Ok(l)
}

/// What runs where, printed before the roles start.
fn banner(args: &UpArgs, spec: &RunSpec, l: &Layout) {
    let c = &spec.config;
    println!(
        "netmarl up: run `{}`, seed {}, N = {}, critic {}, actor {}, weights {}, topology {}, reward {}, {} mode",
        spec.run,
        c.seed,
        c.n,
        c.critic,
        c.actor,
        c.weights,
        c.topology,
        c.reward,
        if args.processes {
            "multi-process"
        } else {
            "embedded"
        },
    );
    if c.step_rule.kappa(c.n) != 1.0 {
        println!(
            "  stepsizes: {} (ARCHITECTURE.md, \"Stepsizes across N\")",
            crate::replicate::step_rule_text(c)
        );
    }
    if l.discovery != protocol::net::Discovery::Off {
        println!(
            "  wiring: every agent and the dashboard dial the plant only and find the rest ({} discovery; --discovery off: explicit endpoints)",
            crate::args::discovery_flag(l.discovery)
        );
    }
    if let Some(dir) = &l.keys {
        println!(
            "  secure: QUIC with mutual TLS + user/password + default-deny ACL, fresh keys every start in {}",
            dir.display()
        );
        println!(
            "  HTTP reads (every /state and /metrics, the dashboard's page and API) need the reader token {}:\n    curl -H \"Authorization: Bearer $(cat {})\" http://{}/state   (a browser asks: any user, the token as password)",
            dir.join(protocol::secure::HTTP_TOKEN_FILE).display(),
            dir.join(protocol::secure::HTTP_TOKEN_FILE).display(),
            l.plant_http
        );
    }
    println!(
        "  plant:  http://{}/state   (zenoh {})",
        l.plant_http, l.plant_listen
    );
    println!(
        "  agents: http://{}/state … http://{}/state",
        l.agent_http[0],
        l.agent_http[c.n - 1]
    );
    println!(
        "  data:   {} (checkpoints; a rerun resumes, --fresh starts over)",
        args.data_dir.display()
    );
}

/// The embedded run of `up`, printing the plant's summary and every role's error.
fn up_embedded(
    args: &UpArgs,
    spec: RunSpec,
    layout: Layout,
    token_file: Option<Option<PathBuf>>,
) -> Result<ExitCode> {
    let dashboard = match token_file {
        Some(file) => Some(crate::roles::dashboard::options(
            &spec.run,
            layout.dashboard_net(),
            args.dashboard,
            Some(dashboard_db(args)),
            read_token(file.as_deref())?,
        )),
        None => None,
    };
    let dashboard = dashboard.map(|mut d| {
        d.fresh = args.fresh;
        d
    });
    let run = EmbeddedRun {
        spec,
        sessions: args.sessions,
        layout,
        data_dir: args.data_dir.clone(),
        fresh: args.fresh,
        rounds: args.rounds,
        http: true,
        dashboard,
    };
    let outcome = runtime()?.block_on(run_embedded(run, shutdown_signal()));
    let mut failed = false;
    let mut report = |r: Result<()>| {
        if let Err(e) = r {
            eprintln!("error: {e:#}");
            failed = true;
        }
    };
    report(outcome.plant.map(|view| print_summary(&view)));
    outcome.dashboard.into_iter().for_each(&mut report);
    outcome
        .agents
        .into_iter()
        .map(|a| a.map(drop))
        .for_each(&mut report);
    Ok(if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}

/// The dashboard's history file in the data directory.
fn dashboard_db(args: &UpArgs) -> PathBuf {
    args.data_dir.join("dashboard.sqlite")
}

/// The plant's final line.
fn print_summary(view: &env_sim::PlantView) {
    println!(
        "plant: {} rounds run (round {}), averaged reward over the last 100 rounds {:.4}, missing actions {}",
        view.rounds_run, view.round, view.mean_reward_window, view.missing_actions
    );
}
