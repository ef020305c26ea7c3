//! `netmarl bench-net`: rounds/s and per-phase latency of the networked runtime, beside a
//! zenoh publish/subscribe round trip measured in the same run (the hop floor).
//!
//! Phases, from the processes' own counters: the plant's wait for a round's actions `W`
//! (= plant→agents hop + agent round + agents→plant hop), the agent's round from
//! observation to action `P`, of which the gossip phase `G`. So `W − P` is the two
//! plant hops, and `T = 1 / (rounds/s)` the whole round.
//!
//! Memory: in embedded mode, the process's RSS sampled every 50 ms during the run, less
//! its RSS just before, over N (and the peak over N, an upper bound: it includes the
//! plant and whatever the allocator kept from earlier runs); in multi-process mode, each
//! agent process's own peak (`VmHWM`). Bytes: every agent counts the gossip payload bytes
//! it sends.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use protocol::NetOptions;
use protocol::zenoh::{self, Wait};

use crate::args::{Lane, SpecArgs};
use crate::up::{EmbeddedRun, Layout, Sessions, run_embedded};

/// Arguments of `netmarl bench-net`.
#[derive(Debug, Args)]
pub struct BenchNetArgs {
    /// Agent counts for the embedded runs.
    #[arg(long, value_delimiter = ',', default_value = "5,20,50,100")]
    n: Vec<usize>,
    /// Session layouts of the embedded runs (`per-role`: TCP loopback between roles;
    /// `shared`: one session, in-process delivery).
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "per-role,shared"
    )]
    sessions: Vec<Sessions>,
    /// Largest N of the per-role embedded runs: N(N-1)/2 TCP sessions in one process; at
    /// N = 100 (4,950 of them) agents did not even fetch the spec within 60 s here.
    #[arg(long, default_value_t = 50)]
    per_role_max_n: usize,
    /// Agent counts of the embedded secure runs (`up --secure`: a session per role over
    /// QUIC with mutual TLS, passwords and the ACL; empty or 0: none).
    #[arg(long, value_delimiter = ',', default_value = "5,20")]
    secure_n: Vec<usize>,
    /// Agent counts of the multi-process runs (empty or 0: none).
    #[arg(long, value_delimiter = ',', default_value = "8,20")]
    processes_n: Vec<usize>,
    /// Rounds per run.
    #[arg(long, default_value_t = 1000)]
    rounds: u64,
    /// Round trips of the zenoh floor measurement.
    #[arg(long, default_value_t = 2000)]
    pings: usize,
    /// First zenoh port used.
    #[arg(long, default_value_t = 27447)]
    base_port: u16,
    /// The lossy lane of every networked run (`--lossy-lane`), each value a run of its
    /// own, back to back per N: `on,off` measures them side by side. The shared session
    /// delivers in-process and runs once whatever this says.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "off")]
    lanes: Vec<Lane>,
}

struct Row {
    mode: String,
    /// `on`, `off`, or `-` where no link is involved (one shared session).
    lane: &'static str,
    n: usize,
    rounds: u64,
    rps: f64,
    wait_ms: f64,
    agent_ms: f64,
    gossip_ms: f64,
    /// Resident memory per agent, MB (see the module doc), and an upper bound.
    rss_mb: f64,
    rss_upper_mb: f64,
    gossip_bytes: f64,
}

/// `VmRSS` or `VmHWM` of a process, MB (Linux `/proc`; 0 where unavailable).
fn proc_mem_mb(pid: &str, field: &str) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(field))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Samples this process's RSS every 50 ms until dropped; `peak()` is the maximum seen.
struct RssSampler {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<f64>>,
}

impl RssSampler {
    fn start() -> Self {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let s = stop.clone();
        let thread = std::thread::spawn(move || {
            let mut peak = 0.0f64;
            while !s.load(std::sync::atomic::Ordering::Relaxed) {
                peak = peak.max(proc_mem_mb("self", "VmRSS:"));
                std::thread::sleep(Duration::from_millis(50));
            }
            peak
        });
        Self {
            stop,
            thread: Some(thread),
        }
    }

    fn peak(mut self) -> f64 {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or(0.0)
    }
}

fn spec_for(n: usize) -> Result<protocol::RunSpec> {
    SpecArgs::from_flags([
        "--run",
        "bench",
        "--n",
        &n.to_string(),
        "--start-timeout-ms",
        "120000",
    ])?
    .spec()
}

fn row(mode: &str, n: usize, plant: &env_sim::PlantView, agents: &[protocol::AgentView]) -> Row {
    let mean = |f: &dyn Fn(&protocol::AgentView) -> f64| {
        agents.iter().map(f).sum::<f64>() / agents.len().max(1) as f64
    };
    Row {
        mode: mode.to_owned(),
        lane: "-",
        n,
        rounds: plant.rounds_run,
        rps: plant.rounds_run as f64 / plant.elapsed_s.max(1e-9),
        wait_ms: plant.wait_ms_sum / plant.rounds_run.max(1) as f64,
        agent_ms: mean(&|a| a.counters.round_ms_sum / a.counters.timed_rounds.max(1) as f64),
        gossip_ms: mean(&|a| a.counters.gossip_ms_sum / a.counters.timed_rounds.max(1) as f64),
        rss_mb: 0.0,
        rss_upper_mb: 0.0,
        gossip_bytes: mean(&|a| {
            a.counters.gossip_bytes_sent as f64 / a.counters.rounds.max(1) as f64
        }),
    }
}

fn scratch_dir(tag: &str) -> Result<PathBuf> {
    let d = std::env::temp_dir().join(format!("netmarl-bench-{}-{tag}", std::process::id()));
    if d.exists() {
        std::fs::remove_dir_all(&d)?;
    }
    std::fs::create_dir_all(&d)?;
    Ok(d)
}

/// Median zenoh put → callback → put → callback round trip between two peers over tcp loopback, ms.
async fn zenoh_floor(port: u16, pings: usize) -> Result<(f64, f64)> {
    let ep = format!("tcp/127.0.0.1:{port}");
    let a = zenoh::open(protocol::zenoh_config(&NetOptions {
        listen: vec![ep.clone()],
        ..NetOptions::default()
    })?)
    .await
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    let b = zenoh::open(protocol::zenoh_config(&NetOptions {
        connect: vec![ep],
        ..NetOptions::default()
    })?)
    .await
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    let bs = b.clone();
    let _echo = b
        .declare_subscriber("netmarl-bench/ping")
        .callback(move |s| {
            let _ = bs
                .put("netmarl-bench/pong", s.payload().clone())
                .express(true)
                .wait();
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let (tx, rx) = std::sync::mpsc::sync_channel::<Instant>(16);
    let _pong = a
        .declare_subscriber("netmarl-bench/pong")
        .callback(move |_| {
            let _ = tx.try_send(Instant::now());
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let payload = vec![7u8; 128];
    let mut rtts = Vec::with_capacity(pings);
    for k in 0..pings + 200 {
        let t = Instant::now();
        a.put("netmarl-bench/ping", payload.clone())
            .express(true)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let got = tokio::task::block_in_place(|| rx.recv_timeout(Duration::from_secs(2)))
            .context("no pong within 2 s")?;
        if k >= 200 {
            rtts.push(got.duration_since(t).as_secs_f64() * 1e3);
        }
    }
    rtts.sort_by(f64::total_cmp);
    let (p50, p99) = (rtts[rtts.len() / 2], rtts[rtts.len() * 99 / 100]);
    a.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    b.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok((p50, p99))
}

/// `netmarl agent --id i` of a multi-process benchmark run, its final state on
/// `agent<i>.out` and its log on `agent<i>.log` in `dir`.
fn spawn_agent(exe: &Path, l: &Layout, i: usize, dir: &Path) -> Result<std::process::Child> {
    let out = |name: &str| std::fs::File::create(dir.join(name));
    let mut c = std::process::Command::new(exe);
    c.args(["agent", "--id", &i.to_string(), "--run", "bench"])
        .args(["--listen", &l.agent_listen[i]]);
    for e in &l.agent_connect[i] {
        c.args(["--connect", e]);
    }
    c.args(l.mode_flags())
        .arg("--data-dir")
        .arg(dir)
        .stdout(out(&format!("agent{i}.out"))?)
        .stderr(out(&format!("agent{i}.log"))?);
    Ok(c.spawn()?)
}

fn processes_run(n: usize, rounds: u64, l: &Layout, dir: &Path) -> Result<Row> {
    let exe = std::env::current_exe()?;
    let lane = if l.lossy_lane { "on" } else { "off" };
    let out = |name: &str| std::fs::File::create(dir.join(name));
    let mut agents = (0..n)
        .map(|i| spawn_agent(&exe, l, i, dir))
        .collect::<Result<Vec<_>>>()?;
    let status = std::process::Command::new(&exe)
        .args([
            "plant",
            "--run",
            "bench",
            "--n",
            &n.to_string(),
            "--rounds",
            &rounds.to_string(),
            "--start-timeout-ms",
            "120000",
            "--listen",
            &l.plant_listen,
        ])
        .args(l.mode_flags())
        .arg("--data-dir")
        .arg(dir)
        .stdout(out("plant.out")?)
        .stderr(out("plant.log")?)
        .status()?;
    // Each agent's own peak resident memory, read while it still runs.
    let rss: Vec<f64> = agents
        .iter()
        .map(|a| proc_mem_mb(&a.id().to_string(), "VmHWM:"))
        .collect();
    for a in &agents {
        let _ = std::process::Command::new("kill")
            .args(["-TERM", &a.id().to_string()])
            .status();
    }
    for a in &mut agents {
        a.wait()?;
    }
    if !status.success() {
        bail!("plant exited with {status}; logs in {}", dir.display());
    }
    let last = |name: &str| -> Result<String> {
        let text = std::fs::read_to_string(dir.join(name))?;
        text.lines()
            .last()
            .map(str::to_owned)
            .with_context(|| format!("{name} printed nothing"))
    };
    let plant: env_sim::PlantView = serde_json::from_str(&last("plant.out")?)?;
    let views: Vec<protocol::AgentView> = (0..n)
        .map(|i| Ok(serde_json::from_str(&last(&format!("agent{i}.out"))?)?))
        .collect::<Result<_>>()?;
    let mut r = row("multi-process", n, &plant, &views);
    r.lane = lane;
    r.rss_mb = rss.iter().sum::<f64>() / n as f64;
    r.rss_upper_mb = rss.iter().copied().fold(0.0, f64::max);
    Ok(r)
}

/// One embedded run of `rounds` rounds, with this process's RSS sampled throughout.
fn embedded_row(
    rt: &tokio::runtime::Runtime,
    mode: &str,
    spec: protocol::RunSpec,
    sessions: Sessions,
    layout: Layout,
    dir: &std::path::Path,
    rounds: u64,
) -> Result<Row> {
    let n = spec.config.n;
    let lane = match sessions {
        Sessions::Shared => "-",
        Sessions::PerRole if layout.lossy_lane => "on",
        Sessions::PerRole => "off",
    };
    let before = proc_mem_mb("self", "VmRSS:");
    let sampler = RssSampler::start();
    let run = EmbeddedRun {
        spec,
        sessions,
        layout,
        data_dir: dir.to_owned(),
        fresh: false,
        rounds: Some(rounds),
        http: false,
        dashboard: None,
    };
    let outcome = rt.block_on(run_embedded(run, std::future::pending()));
    let peak = sampler.peak();
    let plant = outcome.plant?;
    let agents: Vec<_> = outcome.agents.into_iter().collect::<Result<_>>()?;
    let mut r = row(mode, n, &plant, &agents);
    r.lane = lane;
    r.rss_mb = (peak - before).max(0.0) / n as f64;
    r.rss_upper_mb = peak / n as f64;
    Ok(r)
}

/// Runs the benchmark and prints the table.
pub fn run(args: BenchNetArgs) -> Result<ExitCode> {
    let rt = crate::roles::runtime()?;
    let (p50, p99) = rt.block_on(zenoh_floor(args.base_port, args.pings))?;
    println!(
        "zenoh pub/sub round trip over tcp loopback (128 B, {} pings): p50 {p50:.3} ms, p99 {p99:.3} ms; one-hop floor = p50/2 = {:.3} ms",
        args.pings,
        p50 / 2.0
    );
    let mut rows = embedded_rows(&rt, &args)?;
    rows.extend(secure_rows(&rt, &args)?);
    for &n in args.processes_n.iter().filter(|&&n| n > 0) {
        for (k, lane) in args.lanes.iter().enumerate() {
            // Ports of their own per lane: a closed UDP or QUIC socket may linger.
            let l = Layout::loopback(
                n,
                lane_port(args.base_port + 500, k)?,
                args.base_port + 3000,
            )?
            .lossy_lane(lane.on());
            let dir = scratch_dir(&format!("p{n}"))?;
            rows.push(processes_run(n, args.rounds, &l, &dir)?);
            let _ = std::fs::remove_dir_all(&dir);
            eprintln!("multi-process N = {n}, lane {lane}: done");
        }
    }
    print_tables(&rows, p50 / 2.0);
    Ok(ExitCode::SUCCESS)
}

/// The first zenoh port of the `k`-th lane's runs from `base` (250 ports apart).
fn lane_port(base: u16, k: usize) -> Result<u16> {
    u16::try_from(usize::from(base) + 250 * k)
        .ok()
        .context("--base-port too high for this many --lanes")
}

/// The plain embedded runs: every N of `--n` in every session layout of `--sessions`,
/// the per-role ones once per lane of `--lanes`.
fn embedded_rows(rt: &tokio::runtime::Runtime, args: &BenchNetArgs) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    for &n in &args.n {
        for &sessions in &args.sessions {
            if sessions == Sessions::PerRole && n > args.per_role_max_n {
                eprintln!(
                    "embedded, session per role, N = {n}: skipped (--per-role-max-n {})",
                    args.per_role_max_n
                );
                continue;
            }
            let mode = match sessions {
                Sessions::PerRole => "embedded, session per role",
                Sessions::Shared => "embedded, one shared session",
            };
            let lanes = match sessions {
                Sessions::PerRole => args.lanes.clone(),
                Sessions::Shared => vec![Lane::On],
            };
            for (k, lane) in lanes.into_iter().enumerate() {
                let spec = spec_for(n)?;
                let base = lane_port(args.base_port + 10, k)?;
                let l = Layout::loopback(n, base, args.base_port + 2000)?.lossy_lane(lane.on());
                let dir = scratch_dir(&format!("e{n}"))?;
                rows.push(embedded_row(
                    rt,
                    mode,
                    spec,
                    sessions,
                    l,
                    &dir,
                    args.rounds,
                )?);
                let _ = std::fs::remove_dir_all(&dir);
                eprintln!("{mode}, N = {n}, lane {lane}: done");
            }
        }
    }
    Ok(rows)
}

/// The embedded secure runs of `--secure-n`: a fresh key set and fresh UDP ports each.
fn secure_rows(rt: &tokio::runtime::Runtime, args: &BenchNetArgs) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    let runs = args
        .secure_n
        .iter()
        .filter(|&&n| n > 0)
        .flat_map(|&n| args.lanes.iter().map(move |&lane| (n, lane)));
    for (idx, (n, lane)) in runs.enumerate() {
        let spec = spec_for(n)?;
        let dir = scratch_dir(&format!("s{n}"))?;
        let keys = dir.join("keys");
        protocol::secure::generate(&protocol::secure::KeyOptions {
            run: spec.run.clone(),
            agents: n,
            out: keys.clone(),
            mount: None,
            valid_days: 1,
            force: true,
        })?;
        // Fresh UDP ports for every secure run: a closed QUIC endpoint keeps its socket
        // for a while (the next run on the same ports failed with "address in use").
        let base = u16::try_from(usize::from(args.base_port) + 4000 + 150 * idx)
            .ok()
            .context("--base-port too high for the secure runs")?;
        let l = Layout::loopback(n, base, args.base_port + 2000)?
            .secure(keys)
            .lossy_lane(lane.on());
        let mode = "embedded, per role, secure (QUIC + mTLS + ACL)";
        rows.push(embedded_row(
            rt,
            mode,
            spec,
            Sessions::PerRole,
            l,
            &dir,
            args.rounds,
        )?);
        let _ = std::fs::remove_dir_all(&dir);
        eprintln!("{mode}, N = {n}, lane {lane}: done");
    }
    Ok(rows)
}

/// The timing table and the memory/bytes table; `floor` is the one-hop floor, ms.
fn print_tables(rows: &[Row], floor: f64) {
    println!(
        "\n| mode | lossy lane | N | rounds | rounds/s | round T (ms) | plant wait W (ms) | agent round P (ms) | gossip phase G (ms) | plant hops W−P (ms) | T / (3 × floor) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for r in rows {
        let t = 1e3 / r.rps;
        println!(
            "| {} | {} | {} | {} | {:.0} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.1} |",
            r.mode,
            r.lane,
            r.n,
            r.rounds,
            r.rps,
            t,
            r.wait_ms,
            r.agent_ms,
            r.gossip_ms,
            r.wait_ms - r.agent_ms,
            t / (3.0 * floor)
        );
    }
    println!(
        "\n| mode | lossy lane | N | RSS per agent (MB) | bound (MB) | gossip bytes per agent per round |"
    );
    println!("|---|---|---|---|---|---|");
    for r in rows {
        let bound = if r.mode.starts_with("embedded") {
            "peak / N"
        } else {
            "max"
        };
        println!(
            "| {} | {} | {} | {:.2} | {:.2} ({bound}) | {:.0} |",
            r.mode, r.lane, r.n, r.rss_mb, r.rss_upper_mb, r.gossip_bytes
        );
    }
}
