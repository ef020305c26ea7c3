//! `netmarl plant`, `netmarl agent`, `netmarl up`: argument parsing and process
//! composition for the networked runtime. The roles themselves live in `env-sim` and
//! `agent-daemon`; this module only turns flags into their options.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use marl_core::config::{
    ActorKind, CriticPreset, MixRule, RewardSign, RunConfig, TopologySpec, WeightRule,
};
use protocol::secure::Role;
use protocol::{NetOptions, PROTOCOL_VERSION, RunSpec, Timing};
use tracing::info;

/// Zenoh networking flags shared by every role.
#[derive(Debug, Clone, Args)]
pub struct NetArgs {
    /// Endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:7447.
    #[arg(short = 'l', long = "listen")]
    listen: Vec<String>,
    /// Endpoint to dial (repeatable). Of two agents only the lower id dials.
    #[arg(short = 'e', long = "connect")]
    connect: Vec<String>,
    /// Discover peers by multicast + gossip scouting (containers); off by default.
    #[arg(long, env = "NETMARL_SCOUTING")]
    scouting: bool,
    /// Zenoh JSON5 config file applied before netmarl's settings.
    #[arg(long = "zenoh-config", env = "NETMARL_ZENOH_CONFIG")]
    zenoh_config: Option<PathBuf>,
    /// Link lease in ms (failure detection time); use one value everywhere.
    #[arg(long, default_value_t = 1000)]
    lease_ms: u64,
}

impl NetArgs {
    fn options(&self) -> NetOptions {
        NetOptions {
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            scouting: self.scouting,
            config_file: self.zenoh_config.clone(),
            lease_ms: self.lease_ms,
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
    /// Stepsize offset t0.
    #[arg(long, default_value_t = 1000.0)]
    t0: f64,
    /// Gossip deadline per round, ms.
    #[arg(long, default_value_t = Timing::default().gossip_deadline_ms)]
    gossip_deadline_ms: u64,
    /// Action deadline per round, ms (a missing action reads 0).
    #[arg(long, default_value_t = Timing::default().action_deadline_ms)]
    action_deadline_ms: u64,
    /// Fixed control period in ms; 0 = as fast as the barrier allows.
    #[arg(long, default_value_t = 0)]
    period_ms: u64,
    /// How long the plant waits for every agent before round 0, ms.
    #[arg(long, default_value_t = Timing::default().start_timeout_ms)]
    start_timeout_ms: u64,
    /// Checkpoint every this many rounds.
    #[arg(long, default_value_t = 100)]
    checkpoint_every: u64,
}

impl SpecArgs {
    /// These flags as command-line arguments (to start a `netmarl plant` with them).
    pub fn to_args(&self) -> Vec<String> {
        let pairs: [(&str, String); 15] = [
            ("--run", self.run.clone()),
            ("--n", self.n.to_string()),
            ("--seed", self.seed.to_string()),
            ("--critic", self.critic.to_string()),
            ("--actor", self.actor.to_string()),
            ("--weights", self.weights.to_string()),
            ("--mixing", self.mixing.to_string()),
            ("--topology", self.topology.to_string()),
            ("--reward", self.reward.to_string()),
            ("--t0", self.t0.to_string()),
            ("--gossip-deadline-ms", self.gossip_deadline_ms.to_string()),
            ("--action-deadline-ms", self.action_deadline_ms.to_string()),
            ("--period-ms", self.period_ms.to_string()),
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

    /// The run spec these flags describe.
    pub fn spec(&self) -> Result<RunSpec> {
        let config = RunConfig {
            seed: self.seed,
            n: self.n,
            critic: self.critic,
            actor: self.actor,
            weights: self.weights,
            mixing: self.mixing,
            clip_norm: self.clip_norm,
            topology: self.topology.clone(),
            reward: self.reward,
            t0: self.t0,
            ..RunConfig::default()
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
            },
            checkpoint_every: self.checkpoint_every,
        })
    }
}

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
    /// Address of /healthz, /metrics, /state.
    #[arg(long)]
    http: Option<SocketAddr>,
    /// Stop after this many rounds.
    #[arg(long)]
    rounds: Option<u64>,
}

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
    /// Address of /healthz, /metrics, /state.
    #[arg(long)]
    http: Option<SocketAddr>,
    /// How long to wait for the plant's run spec, seconds.
    #[arg(long, default_value_t = 60)]
    spec_timeout_s: u64,
}

/// `netmarl dashboard`.
#[derive(Debug, Args)]
pub struct DashboardArgs {
    /// Run id.
    #[arg(long, default_value = "default", env = "NETMARL_RUN")]
    run: String,
    #[command(flatten)]
    net: NetArgs,
    /// HTTP address of the API and the page (keep it on 127.0.0.1 unless a proxy guards it).
    #[arg(long, default_value = DEFAULT_DASHBOARD, env = "NETMARL_DASHBOARD_ADDR")]
    http: SocketAddr,
    /// History database (SQLite); curves survive a restart.
    #[arg(
        long,
        default_value = "netmarl-data/dashboard.sqlite",
        env = "NETMARL_DASHBOARD_DB"
    )]
    db: PathBuf,
    /// Keep no history (no database file).
    #[arg(long)]
    no_history: bool,
    /// Rows kept per history series (oldest dropped first).
    #[arg(long, default_value_t = 100_000)]
    retention: u64,
    /// File holding the bearer token of the mutating endpoints (pause, resume).
    #[arg(long, env = "NETMARL_DASHBOARD_TOKEN_FILE")]
    token_file: Option<PathBuf>,
    /// How long to wait for the plant's run spec, seconds.
    #[arg(long, default_value_t = 60)]
    spec_timeout_s: u64,
}

/// Where the dashboard listens unless told otherwise.
pub const DEFAULT_DASHBOARD: &str = "127.0.0.1:18000";

/// The bearer token: `NETMARL_DASHBOARD_TOKEN`, else the first line of `file`.
fn read_token(file: Option<&Path>) -> Result<Option<String>> {
    if let Ok(t) = std::env::var("NETMARL_DASHBOARD_TOKEN")
        && !t.trim().is_empty()
    {
        return Ok(Some(t.trim().to_owned()));
    }
    let Some(file) = file else { return Ok(None) };
    let text = std::fs::read_to_string(file)
        .with_context(|| format!("cannot read the token file {}", file.display()))?;
    let token = text.lines().next().unwrap_or("").trim().to_owned();
    if token.len() < 16 {
        bail!(
            "the token in {} is shorter than 16 characters",
            file.display()
        );
    }
    Ok(Some(token))
}

/// A fresh random token written to `dir/dashboard.token` (mode 0600), unless one is set
/// in the environment. Returns the file.
fn ensure_token(dir: &Path) -> Result<PathBuf> {
    use rand::Rng;
    let path = dir.join("dashboard.token");
    let token: String = (0..32)
        .map(|_| format!("{:x}", rand::rng().random_range(0..16u8)))
        .collect();
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create(true).truncate(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut opts, 0o600);
    use std::io::Write;
    let mut f = opts
        .open(&path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    writeln!(f, "{token}").with_context(|| format!("cannot write {}", path.display()))?;
    Ok(path)
}

fn dashboard_options(
    run: &str,
    net: NetOptions,
    http: SocketAddr,
    db: Option<PathBuf>,
    token: Option<String>,
) -> dashboard::DashboardOptions {
    dashboard::DashboardOptions {
        net,
        db,
        token,
        ..dashboard::DashboardOptions::new(run, http)
    }
}

/// `netmarl dashboard`.
pub fn dashboard(args: DashboardArgs) -> Result<ExitCode> {
    let token = read_token(args.token_file.as_deref())?;
    if token.is_none() {
        eprintln!(
            "note: no token (NETMARL_DASHBOARD_TOKEN or --token-file): pause/resume answer 401"
        );
    }
    let mut opts = dashboard_options(
        &args.run,
        args.net.options(),
        args.http,
        (!args.no_history).then_some(args.db),
        token,
    );
    opts.retention = args.retention;
    opts.spec_timeout = Duration::from_secs(args.spec_timeout_s);
    println!("dashboard: http://{}/", args.http);
    runtime()?
        .block_on(dashboard::run(opts, shutdown_signal()))
        .context("dashboard failed")?;
    Ok(ExitCode::SUCCESS)
}

/// `netmarl sim`.
#[derive(Debug, Args)]
pub struct SimArgs {
    #[command(flatten)]
    spec: SpecArgs,
    /// Rounds to simulate.
    #[arg(long, default_value_t = 10_000)]
    rounds: u64,
}

/// `netmarl sim`: the fault-free run of a spec in marl-core's simulator (which a
/// fault-free networked run equals bit for bit); one JSON line with the averaged reward.
pub fn sim(args: SimArgs) -> Result<ExitCode> {
    let spec = args.spec.spec()?;
    let model = marl_core::Model::new(spec.config.clone())?;
    let mut sim = marl_core::NetworkedSim::new(model);
    let (mut sum, mut window) = (0.0, std::collections::VecDeque::with_capacity(100));
    let mut last = None;
    for _ in 0..args.rounds {
        let st = sim.step().context("the simulated run diverged")?;
        sum += st.mean_reward;
        if window.len() == 100 {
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

/// `netmarl healthcheck`.
#[derive(Debug, Args)]
pub struct HealthcheckArgs {
    /// Address of the HTTP endpoint.
    #[arg(default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    /// Path asked.
    #[arg(long, default_value = "/healthz")]
    path: String,
    /// Give up after this many milliseconds.
    #[arg(long, default_value_t = 2000)]
    timeout_ms: u64,
}

/// `netmarl healthcheck`: GET `path` on `addr`; success when it answers 200.
pub fn healthcheck(args: HealthcheckArgs) -> Result<ExitCode> {
    use std::io::{Read, Write};
    let timeout = Duration::from_millis(args.timeout_ms);
    let mut s = std::net::TcpStream::connect_timeout(&args.addr, timeout)
        .with_context(|| format!("cannot connect to {}", args.addr))?;
    s.set_read_timeout(Some(timeout))?;
    s.set_write_timeout(Some(timeout))?;
    write!(
        s,
        "GET {} HTTP/1.0\r\nHost: {}\r\n\r\n",
        args.path, args.addr
    )?;
    let mut head = [0u8; 64];
    let n = s.read(&mut head).context("no answer")?;
    let line = String::from_utf8_lossy(&head[..n]);
    let status = line.split_whitespace().nth(1).unwrap_or("");
    if status == "200" {
        Ok(ExitCode::SUCCESS)
    } else {
        eprintln!(
            "unhealthy: {} answered {:?}",
            args.addr,
            line.lines().next().unwrap_or("")
        );
        Ok(ExitCode::FAILURE)
    }
}

/// Resolves on Ctrl-C or SIGTERM (docker's stop signal).
pub async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(t) => t,
                Err(_) => return std::future::pending().await,
            };
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

/// `netmarl plant`.
pub fn plant(args: PlantArgs) -> Result<ExitCode> {
    let opts = env_sim::PlantOptions {
        spec: args.spec.spec()?,
        net: args.net.options(),
        data_dir: args.data_dir,
        http: args.http,
        rounds: args.rounds,
        shared_session: None,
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

/// `netmarl agent`.
pub fn agent(args: AgentArgs) -> Result<ExitCode> {
    let opts = agent_daemon::AgentOptions {
        id: args.id,
        run: args.run,
        net: args.net.options(),
        data_dir: args.data_dir,
        http: args.http,
        spec_timeout: Duration::from_secs(args.spec_timeout_s),
        shared_session: None,
    };
    let view = runtime()?
        .block_on(agent_daemon::run(opts, shutdown_signal()))
        .context("agent failed")?;
    // The final state, one JSON line on stdout, for scripts and benchmarks.
    println!("{}", serde_json::to_string(&view)?);
    Ok(ExitCode::SUCCESS)
}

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
    /// Delete the data directory's checkpoints and dashboard history first.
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
    /// the default-deny ACL, and use tls/ endpoints. Needs `--sessions per-role`.
    #[arg(long)]
    secure: bool,
}

/// How the roles of an embedded run reach zenoh.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Sessions {
    /// One session per role, TCP over loopback between them.
    PerRole,
    /// One session for every role of the process.
    Shared,
}

/// Endpoints and ports of a loopback deployment.
pub struct Layout {
    pub(crate) plant_listen: String,
    pub(crate) agent_listen: Vec<String>,
    pub(crate) agent_connect: Vec<Vec<String>>,
    pub(crate) plant_http: SocketAddr,
    pub(crate) agent_http: Vec<SocketAddr>,
    /// The run's key directory (`netmarl keys`) when secure: every role gets its config.
    pub(crate) keys: Option<PathBuf>,
}

impl Layout {
    /// The dashboard dials the plant and every agent (peers only see direct sessions).
    pub fn dashboard_net(&self) -> NetOptions {
        NetOptions {
            connect: std::iter::once(self.plant_listen.clone())
                .chain(self.agent_listen.iter().cloned())
                .collect(),
            config_file: self.config(Role::Dashboard),
            ..NetOptions::default()
        }
    }

    /// The role's zenoh config file, when secure.
    pub fn config(&self, role: Role) -> Option<PathBuf> {
        self.keys.as_deref().map(|d| role.config_file(d))
    }

    /// Switches to secure: `tls/` endpoints and the key set in `keys`.
    pub fn secure(mut self, keys: PathBuf) -> Self {
        let tls = |e: &mut String| {
            if let Some(rest) = e.strip_prefix("tcp/") {
                *e = format!("quic/{rest}");
            }
        };
        tls(&mut self.plant_listen);
        self.agent_listen.iter_mut().for_each(tls);
        self.agent_connect.iter_mut().flatten().for_each(tls);
        self.keys = Some(keys);
        self
    }
}

/// The loopback layout for `n` agents: zenoh ports from `base`, HTTP ports from `http`.
pub fn layout(n: usize, base: u16, http: u16) -> Result<Layout> {
    if base as usize + n + 1 > u16::MAX as usize || http as usize + n + 1 > u16::MAX as usize {
        bail!("ports run past 65535 for {n} agents: lower --base-port / --http-port");
    }
    let ep = |p: usize| format!("tcp/127.0.0.1:{p}");
    let plant_listen = ep(base as usize);
    let agent_listen: Vec<String> = (0..n).map(|i| ep(base as usize + 1 + i)).collect();
    // One dialer per edge: agent i dials the plant and every agent j > i.
    let agent_connect = (0..n)
        .map(|i| {
            std::iter::once(plant_listen.clone())
                .chain((i + 1..n).map(|j| agent_listen[j].clone()))
                .collect()
        })
        .collect();
    let addr = |p: usize| SocketAddr::from(([127, 0, 0, 1], p as u16));
    Ok(Layout {
        plant_listen,
        agent_listen,
        agent_connect,
        plant_http: addr(http as usize),
        agent_http: (0..n).map(|i| addr(http as usize + 1 + i)).collect(),
        keys: None,
    })
}

fn prepare_data_dir(dir: &Path, spec: &RunSpec, fresh: bool) -> Result<()> {
    let spec_file = dir.join("run-spec.json");
    if fresh && dir.exists() {
        for entry in
            std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))?
        {
            let p = entry?.path();
            let history = p
                .file_name()
                .and_then(|f| f.to_str())
                .is_some_and(|f| f.starts_with("dashboard.sqlite"));
            if p.extension()
                .is_some_and(|e| e == "ckpt" || e == "prev" || e == "tmp")
                || p == spec_file
                || history
            {
                std::fs::remove_file(&p)
                    .with_context(|| format!("cannot remove {}", p.display()))?;
            }
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let text = serde_json::to_string_pretty(spec)?;
    if let Ok(old) = std::fs::read_to_string(&spec_file)
        && serde_json::from_str::<RunSpec>(&old).ok().as_ref() != Some(spec)
    {
        bail!(
            "{} holds checkpoints of another run spec; rerun with --fresh or another --data-dir",
            dir.display()
        );
    }
    std::fs::write(&spec_file, text)
        .with_context(|| format!("cannot write {}", spec_file.display()))?;
    Ok(())
}

/// `netmarl up`: the plant and N agents on loopback.
pub fn up(args: UpArgs) -> Result<ExitCode> {
    let spec = args.spec.spec()?;
    let n = spec.config.n;
    let mut l = layout(n, args.base_port, args.http_port)?;
    if args.secure && args.sessions == Sessions::Shared {
        bail!(
            "--secure needs --sessions per-role: one shared session has no peers to authenticate"
        );
    }
    prepare_data_dir(&args.data_dir, &spec, args.fresh)?;
    if args.secure {
        let dir = args.data_dir.join("keys");
        protocol::secure::generate(&protocol::secure::KeyOptions {
            run: spec.run.clone(),
            agents: n,
            out: dir.clone(),
            mount: None,
            valid_days: 30,
            force: true,
        })?;
        l = l.secure(std::fs::canonicalize(&dir)?);
    }
    println!(
        "netmarl up: run `{}`, seed {}, N = {n}, critic {}, actor {}, weights {}, topology {}, reward {}, {} mode",
        spec.run,
        spec.config.seed,
        spec.config.critic,
        spec.config.actor,
        spec.config.weights,
        spec.config.topology,
        spec.config.reward,
        if args.processes {
            "multi-process"
        } else {
            "embedded"
        },
    );
    if let Some(dir) = &l.keys {
        println!(
            "  secure: QUIC with mutual TLS + user/password + default-deny ACL, fresh keys every start in {}",
            dir.display()
        );
    }
    println!(
        "  plant:  http://{}/state   (zenoh {})",
        l.plant_http, l.plant_listen
    );
    println!(
        "  agents: http://{}/state … http://{}/state",
        l.agent_http[0],
        l.agent_http[n - 1]
    );
    println!(
        "  data:   {} (checkpoints; a rerun resumes, --fresh starts over)",
        args.data_dir.display()
    );
    let token_file = if args.no_dashboard {
        None
    } else {
        let file = match std::env::var("NETMARL_DASHBOARD_TOKEN") {
            Ok(t) if !t.trim().is_empty() => None,
            _ => Some(ensure_token(&args.data_dir)?),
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
        up_processes(&args, &spec, &l, token_file)
    } else {
        let dash = match token_file {
            Some(file) => Some(dashboard_options(
                &spec.run,
                l.dashboard_net(),
                args.dashboard,
                Some(args.data_dir.join("dashboard.sqlite")),
                read_token(file.as_deref())?,
            )),
            None => None,
        };
        up_embedded(&args, spec, &l, dash)
    }
}

/// Runs the plant and every agent in this process (one zenoh session each) until the
/// plant finishes its rounds or `stop` resolves; returns the final views.
#[allow(clippy::too_many_arguments)]
pub async fn run_embedded(
    spec: RunSpec,
    sessions: Sessions,
    l: &Layout,
    data_dir: &Path,
    rounds: Option<u64>,
    http: bool,
    dashboard: Option<dashboard::DashboardOptions>,
    stop: impl std::future::Future<Output = ()>,
) -> (
    Result<env_sim::PlantView>,
    Vec<Result<agent_daemon::AgentView>>,
) {
    let shared = match sessions {
        Sessions::PerRole => None,
        Sessions::Shared => {
            let net = NetOptions {
                listen: vec![l.plant_listen.clone()],
                ..NetOptions::default()
            };
            let opened = match protocol::zenoh_config(&net) {
                Ok(c) => protocol::zenoh::open(c)
                    .await
                    .map_err(|e| anyhow::anyhow!("zenoh: {e}")),
                Err(e) => Err(e.into()),
            };
            match opened {
                Ok(s) => Some(s),
                Err(e) => {
                    return (
                        Err(e.context("the embedded run's shared session")),
                        Vec::new(),
                    );
                }
            }
        }
    };
    // When the plant has run its rounds, its last Step still starts one agent round
    // (TD step, gossip, mix, action). Stopping the agents at once would cut that round in
    // some and not others, and a neighbour that left is mixed without: final states
    // would depend on who stopped first. Each round ends within the gossip deadline.
    let last_round_grace = Duration::from_millis(spec.timing.gossip_deadline_ms + 200);
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };
    let mut agents = Vec::new();
    for i in 0..spec.config.n {
        let opts = agent_daemon::AgentOptions {
            id: i,
            run: spec.run.clone(),
            net: NetOptions {
                listen: vec![l.agent_listen[i].clone()],
                connect: l.agent_connect[i].clone(),
                config_file: l.config(Role::Agent(i)),
                ..NetOptions::default()
            },
            data_dir: data_dir.to_owned(),
            http: http.then_some(l.agent_http[i]),
            spec_timeout: Duration::from_secs(60),
            shared_session: shared.clone(),
        };
        agents.push(tokio::spawn(agent_daemon::run(
            opts,
            stopped(stop_rx.clone()),
        )));
    }
    let plant_opts = env_sim::PlantOptions {
        spec,
        net: NetOptions {
            listen: vec![l.plant_listen.clone()],
            config_file: l.config(Role::Plant),
            ..NetOptions::default()
        },
        data_dir: data_dir.to_owned(),
        http: http.then_some(l.plant_http),
        rounds,
        shared_session: shared.clone(),
    };
    let plant = tokio::spawn(env_sim::run(plant_opts, stopped(stop_rx.clone())));
    let dash = dashboard.map(|mut opts| {
        opts.shared_session = shared.clone();
        tokio::spawn(dashboard::run(opts, stopped(stop_rx.clone())))
    });
    tokio::pin!(plant);
    tokio::pin!(stop);
    let plant_result = tokio::select! {
        r = &mut plant => {
            tokio::select! {
                () = tokio::time::sleep(last_round_grace) => {}
                () = &mut stop => {}
            }
            r
        }
        () = &mut stop => {
            eprintln!("stopping: checkpointing every agent and the plant");
            let _ = stop_tx.send(true);
            plant.await
        }
    };
    let _ = stop_tx.send(true);
    let plant_view = match plant_result {
        Ok(r) => r.context("plant"),
        Err(e) => Err(anyhow::anyhow!("plant task: {e}")),
    };
    if let Some(d) = dash {
        match d.await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => eprintln!("error: dashboard: {e}"),
            Err(e) => eprintln!("error: dashboard task: {e}"),
        }
    }
    let mut views = Vec::new();
    for (i, a) in agents.into_iter().enumerate() {
        views.push(match a.await {
            Ok(r) => r.with_context(|| format!("agent {i}")),
            Err(e) => Err(anyhow::anyhow!("agent {i} task: {e}")),
        });
    }
    if let Some(s) = shared
        && let Err(e) = s.close().await
    {
        eprintln!("error: closing the shared session: {e}");
    }
    (plant_view, views)
}

fn up_embedded(
    args: &UpArgs,
    spec: RunSpec,
    l: &Layout,
    dashboard: Option<dashboard::DashboardOptions>,
) -> Result<ExitCode> {
    let (plant, agents) = runtime()?.block_on(run_embedded(
        spec,
        args.sessions,
        l,
        &args.data_dir,
        args.rounds,
        true,
        dashboard,
        shutdown_signal(),
    ));
    let mut failed = false;
    match plant {
        Ok(view) => println!(
            "plant: {} rounds run (round {}), averaged reward over the last 100 rounds {:.4}, missing actions {}",
            view.rounds_run, view.round, view.mean_reward_window, view.missing_actions
        ),
        Err(e) => {
            eprintln!("error: {e:#}");
            failed = true;
        }
    }
    for a in agents {
        if let Err(e) = a {
            eprintln!("error: {e:#}");
            failed = true;
        }
    }
    Ok(if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}

fn up_processes(
    args: &UpArgs,
    spec: &RunSpec,
    l: &Layout,
    token_file: Option<Option<PathBuf>>,
) -> Result<ExitCode> {
    let exe = std::env::current_exe().context("cannot find the netmarl binary")?;
    let s = &args.spec;
    let mut plant_cmd = std::process::Command::new(&exe);
    plant_cmd.arg("plant").args(s.to_args());
    plant_cmd
        .args([
            "--listen",
            &l.plant_listen,
            "--http",
            &l.plant_http.to_string(),
        ])
        .arg("--data-dir")
        .arg(&args.data_dir);
    if let Some(r) = args.rounds {
        plant_cmd.args(["--rounds", &r.to_string()]);
    }
    if let Some(f) = l.config(Role::Plant) {
        plant_cmd.arg("--zenoh-config").arg(f);
    }
    let mut children = Vec::new();
    for i in 0..spec.config.n {
        let mut c = std::process::Command::new(&exe);
        c.args([
            "agent",
            "--id",
            &i.to_string(),
            "--run",
            &spec.run,
            "--listen",
            &l.agent_listen[i],
            "--http",
            &l.agent_http[i].to_string(),
        ]);
        for e in &l.agent_connect[i] {
            c.args(["--connect", e]);
        }
        if let Some(f) = l.config(Role::Agent(i)) {
            c.arg("--zenoh-config").arg(f);
        }
        c.arg("--data-dir")
            .arg(&args.data_dir)
            .stdout(std::process::Stdio::null());
        children.push(
            c.spawn()
                .with_context(|| format!("cannot start agent {i}"))?,
        );
    }
    if let Some(file) = token_file {
        let mut c = std::process::Command::new(&exe);
        c.args([
            "dashboard",
            "--run",
            &spec.run,
            "--http",
            &args.dashboard.to_string(),
        ]);
        for e in l.dashboard_net().connect {
            c.args(["--connect", &e]);
        }
        if let Some(f) = l.config(Role::Dashboard) {
            c.arg("--zenoh-config").arg(f);
        }
        c.arg("--db").arg(args.data_dir.join("dashboard.sqlite"));
        if let Some(f) = file {
            c.arg("--token-file").arg(f);
        }
        children.push(
            c.stdout(std::process::Stdio::null())
                .spawn()
                .context("cannot start the dashboard")?,
        );
    }
    let plant = plant_cmd
        .stdout(std::process::Stdio::piped())
        .spawn()
        .context("cannot start the plant")?;
    let plant_pid = plant.id().to_string();
    let rt = runtime()?;
    let plant_out = rt.block_on(async {
        let mut wait_plant = tokio::task::spawn_blocking(move || plant.wait_with_output());
        tokio::select! {
            r = &mut wait_plant => r,
            () = shutdown_signal() => {
                eprintln!("stopping: SIGTERM to every process");
                let _ = std::process::Command::new("kill").args(["-TERM", &plant_pid]).status();
                wait_plant.await
            }
        }
    });
    let summary = plant_out.ok().and_then(|o| o.ok()).and_then(|o| {
        String::from_utf8_lossy(&o.stdout)
            .lines()
            .last()
            .and_then(|l| serde_json::from_str::<env_sim::PlantView>(l).ok())
    });
    match summary {
        Some(view) => println!(
            "plant: {} rounds run (round {}), averaged reward over the last 100 rounds {:.4}, missing actions {}",
            view.rounds_run, view.round, view.mean_reward_window, view.missing_actions
        ),
        None => eprintln!("error: the plant ended without a final state (see its log above)"),
    }
    // SIGTERM: each daemon checkpoints and closes its session.
    let mut all = children;
    for c in &all {
        let _ = std::process::Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status();
    }
    let mut failed = false;
    for c in &mut all {
        match c.wait() {
            Ok(s) if s.success() => {}
            Ok(s) => {
                eprintln!("error: a process exited with {s}");
                failed = true;
            }
            Err(e) => {
                eprintln!("error: waiting for a process: {e}");
                failed = true;
            }
        }
    }
    Ok(if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct P {
        #[command(flatten)]
        s: SpecArgs,
    }

    /// Runs 300 rounds embedded and checks every agent's θ, w and μ against the simulator
    /// bit for bit.
    fn embedded_run_equals_the_simulator(run: &str, sessions: Sessions, l: &Layout, dir: &Path) {
        let a = P::try_parse_from(["x", "--run", run, "--n", "4", "--topology", "full"]).unwrap();
        let spec = a.s.spec().unwrap();
        let cfg = spec.config.clone();
        let (plant, agents) = runtime().unwrap().block_on(run_embedded(
            spec,
            sessions,
            l,
            dir,
            Some(300),
            false,
            None,
            std::future::pending(),
        ));
        let plant = plant.unwrap();
        assert_eq!(plant.rounds_run, 300);
        let views: Vec<_> = agents.into_iter().map(|v| v.unwrap()).collect();
        let mut sim = marl_core::NetworkedSim::new(marl_core::Model::new(cfg).unwrap());
        let mut checked = [false; 4];
        for _ in 0..300 {
            sim.step().unwrap();
            for (i, agent) in sim.agents().iter().enumerate() {
                if agent.steps() == views[i].steps && !checked[i] {
                    let bits = |xs: &mut dyn Iterator<Item = f64>| {
                        xs.map(f64::to_bits).collect::<Vec<_>>()
                    };
                    assert_eq!(
                        bits(&mut views[i].theta.iter().copied()),
                        bits(&mut agent.theta().iter().copied()),
                        "agent {i} theta"
                    );
                    assert_eq!(
                        bits(&mut views[i].w.iter().copied()),
                        bits(&mut agent.w().iter().copied()),
                        "agent {i} w"
                    );
                    assert_eq!(views[i].mu.to_bits(), agent.mu().to_bits(), "agent {i} mu");
                    checked[i] = true;
                }
            }
        }
        assert!(
            views.iter().all(|v| v.steps >= 290),
            "steps {:?}",
            views.iter().map(|v| v.steps).collect::<Vec<_>>()
        );
        assert_eq!(checked, [true; 4], "every agent compared");
    }

    /// One shared session must not change a single bit: the embedded run with every role
    /// on one session ends where the simulator does, agent by agent.
    #[test]
    fn a_shared_session_run_equals_the_simulator() {
        let l = Layout {
            plant_listen: "tcp/127.0.0.1:0".into(),
            agent_listen: vec![String::new(); 4],
            agent_connect: vec![Vec::new(); 4],
            plant_http: SocketAddr::from(([127, 0, 0, 1], 0)),
            agent_http: vec![SocketAddr::from(([127, 0, 0, 1], 0)); 4],
            keys: None,
        };
        let dir = tempfile::tempdir().unwrap();
        embedded_run_equals_the_simulator("shared", Sessions::Shared, &l, dir.path());
    }

    /// `up --secure`'s wiring: per-role sessions over mutual TLS with user/password and
    /// the default-deny ACL still run the exact algorithm (nothing the run needs is denied).
    #[test]
    fn a_secure_run_equals_the_simulator() {
        let dir = tempfile::tempdir().unwrap();
        let keys = dir.path().join("keys");
        protocol::secure::generate(&protocol::secure::KeyOptions {
            run: "sec".into(),
            agents: 4,
            out: keys.clone(),
            mount: None,
            valid_days: 1,
            force: false,
        })
        .unwrap();
        // Five consecutive free ports (the plant and 4 agents).
        let base = (20_000..60_000u16)
            .step_by(97)
            .find(|b| (0..5).all(|i| std::net::TcpListener::bind(("127.0.0.1", b + i)).is_ok()))
            .unwrap();
        let l = layout(4, base, 1).unwrap().secure(keys);
        assert!(l.plant_listen.starts_with("quic/"), "{}", l.plant_listen);
        embedded_run_equals_the_simulator("sec", Sessions::PerRole, &l, dir.path());
    }

    #[test]
    fn spec_flags_round_trip_through_to_args() {
        let a = P::try_parse_from([
            "x",
            "--n",
            "7",
            "--critic",
            "paper",
            "--topology",
            "0-1,1-2",
            "--t0",
            "1",
            "--period-ms",
            "5",
        ])
        .unwrap();
        let mut argv = vec!["x".to_owned()];
        argv.extend(a.s.to_args());
        let b = P::try_parse_from(argv).unwrap();
        assert_eq!(a.s.spec().unwrap(), b.s.spec().unwrap());
    }

    #[test]
    fn deadlines_must_leave_room_for_the_gossip_wait() {
        let a = P::try_parse_from([
            "x",
            "--gossip-deadline-ms",
            "500",
            "--action-deadline-ms",
            "400",
        ])
        .unwrap();
        let err = a.s.spec().unwrap_err().to_string();
        assert!(err.contains("must exceed --gossip-deadline-ms"), "{err}");
    }

    #[test]
    fn one_dialer_per_edge() {
        let l = layout(4, 30000, 31000).unwrap();
        assert_eq!(
            l.agent_connect[0],
            vec![
                "tcp/127.0.0.1:30000",
                "tcp/127.0.0.1:30002",
                "tcp/127.0.0.1:30003",
                "tcp/127.0.0.1:30004"
            ]
        );
        assert_eq!(l.agent_connect[3], vec!["tcp/127.0.0.1:30000"]);
        assert!(layout(10, 65530, 1000).is_err());
    }
}
