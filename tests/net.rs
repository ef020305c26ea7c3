//! Multi-process tests of the networked runtime: real `netmarl plant` / `netmarl agent`
//! processes talking zenoh over loopback (one integration-test binary for the network).
//!
//! Every wait is bounded; no assertion is on speed. The link-cut and lossy-lane tests
//! need root and iptables (CI runs as root); set NETMARL_SKIP_IPTABLES=1 to skip them
//! (the lossy-lane test also skips itself where iptables cannot run).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use marl_core::config::{CriticPreset, RunConfig, TopologySpec, WeightRule};
use marl_core::{Model, NetworkedSim};
use serde_json::Value;

mod common;
use common::{Proc, bits, free_ports, http, http_get, state, state_as, wait_for, wait_or};

struct Cluster {
    _dir: tempfile::TempDir,
    dir: PathBuf,
    plant: Proc,
    agents: Vec<Proc>,
    plant_http: SocketAddr,
    agent_http: Vec<SocketAddr>,
    /// `netmarl router` processes, one per site (none without sites).
    routers: Vec<Proc>,
    router_http: Vec<SocketAddr>,
    /// The key set's HTTP reader token when the run is secure (its roles' reads need it).
    reader: Option<String>,
}

struct ClusterSpec {
    n: usize,
    critic: CriticPreset,
    topology: TopologySpec,
    weights: WeightRule,
    rounds: Option<u64>,
    gossip_deadline_ms: u64,
    action_deadline_ms: u64,
    checkpoint_every: u64,
    /// Each agent on its own loopback address 127.0.0.(first_address + i) (for OS-level
    /// cuts).
    distinct_addresses: bool,
    /// The first of those addresses' last byte: tests that run at the same time and
    /// touch iptables use ranges of their own.
    first_address: u8,
    /// Link lease (failure detection). Tests that inject no fault use a long one, so a
    /// CPU-starved process (CI beside a build) is never taken for a dead one.
    lease_ms: u64,
    /// A key directory (`netmarl keys`, run `t`): QUIC endpoints and every process on its
    /// role's config (mutual TLS, user/password, default-deny ACL).
    keys: Option<PathBuf>,
    /// `--lossy-lane` of every process (off by default, as the binary's).
    lossy_lane: bool,
    /// `--deadlines` of the run. Fixed unless a test is about adaptive waits: the bit-for-bit
    /// comparisons need every message of a round kept, and on a loaded 2-core CI host a
    /// message can come later than an adaptive wait's 50 ms floor with no fault at all.
    deadlines: &'static str,
    /// Agents dial the plant only (no agent-to-agent session: peers do not relay, so they
    /// never hear each other: the silent run of a mis-wired mesh).
    plant_only: bool,
    /// How long the plant and the agents wait for every agent before round 0.
    start_timeout_ms: u64,
    /// `--discovery` of every process (`off`: the explicit wiring above).
    discovery: &'static str,
    /// Sites, each with a `netmarl router` (0: none). With sites, the agents of site k
    /// (ids `k·n/sites ..`) dial only router k, the plant dials router 0, and router k > 0
    /// dials router 0; set `discovery: "gossip"`, so a site's roles learn each other from
    /// their router and hold direct sessions (a zenoh 1.10 router is one more peer among
    /// the peers that dial it: it forwards between them and other routers, not between
    /// two of them). Between sites, every message crosses both routers.
    sites: usize,
    /// Agent i runs as user id `AGENT_UID + i` (needs root): gossip-dialed sessions all
    /// leave from 127.0.0.1, so only iptables' `owner` match tells agents' packets apart.
    agent_uids: bool,
}

/// The first user id of agents run as users of their own ([`ClusterSpec::agent_uids`]).
const AGENT_UID: u32 = 47_000;

impl Default for ClusterSpec {
    fn default() -> Self {
        Self {
            n: 4,
            critic: CriticPreset::Compat,
            topology: TopologySpec::Random,
            weights: WeightRule::Uniform,
            rounds: None,
            gossip_deadline_ms: 10_000,
            action_deadline_ms: 20_000,
            checkpoint_every: 100,
            distinct_addresses: false,
            first_address: 10,
            lease_ms: 1000,
            keys: None,
            lossy_lane: false,
            deadlines: "fixed",
            plant_only: false,
            start_timeout_ms: 60_000,
            discovery: "off",
            sites: 0,
            agent_uids: false,
        }
    }
}

impl ClusterSpec {
    fn config(&self) -> RunConfig {
        RunConfig {
            n: self.n,
            critic: self.critic,
            topology: self.topology.clone(),
            weights: self.weights,
            ..RunConfig::default()
        }
    }

    fn start(&self) -> Cluster {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().to_owned();
        if self.agent_uids {
            // Agents of other users create their data directories here.
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o777)).unwrap();
        }
        let n = self.n;
        let ip = |i: usize| {
            if self.distinct_addresses {
                [127, 0, 0, self.first_address + i as u8]
            } else {
                [127, 0, 0, 1]
            }
        };
        let mut ips: Vec<[u8; 4]> = (0..n).map(ip).collect();
        ips.push([127, 0, 0, 1]);
        ips.dedup();
        let base = free_ports(&ips, 2 * n as u16 + 2 + 2 * self.sites as u16);
        let plant_port = base;
        let agent_port = |i: usize| base + 1 + i as u16;
        let plant_http = SocketAddr::from(([127, 0, 0, 1], base + n as u16 + 1));
        let agent_http: Vec<SocketAddr> = (0..n)
            .map(|i| SocketAddr::from(([127, 0, 0, 1], base + n as u16 + 2 + i as u16)))
            .collect();
        let scheme = if self.keys.is_some() { "quic" } else { "tcp" };
        let ep = |addr: [u8; 4], port: u16| {
            format!(
                "{scheme}/{}.{}.{}.{}:{port}",
                addr[0], addr[1], addr[2], addr[3]
            )
        };
        let config = |role: protocol::secure::Role| -> Vec<String> {
            match &self.keys {
                Some(dir) => vec![
                    "--zenoh-config".into(),
                    role.config_file(dir).display().to_string(),
                ],
                None => Vec::new(),
            }
        };
        let s = |x: &str| x.to_owned();
        let mut plant_args = vec![
            s("plant"),
            s("--run"),
            s("t"),
            s("--n"),
            n.to_string(),
            s("--critic"),
            self.critic.to_string(),
        ];
        plant_args.extend([
            s("--topology"),
            self.topology.to_string(),
            s("--weights"),
            self.weights.to_string(),
        ]);
        plant_args.extend([
            s("--gossip-deadline-ms"),
            self.gossip_deadline_ms.to_string(),
            s("--action-deadline-ms"),
            self.action_deadline_ms.to_string(),
            s("--deadlines"),
            s(self.deadlines),
        ]);
        plant_args.extend([
            s("--checkpoint-every"),
            self.checkpoint_every.to_string(),
            s("--start-timeout-ms"),
            self.start_timeout_ms.to_string(),
        ]);
        plant_args.extend([
            s("--listen"),
            ep([127, 0, 0, 1], plant_port),
            s("--http"),
            plant_http.to_string(),
        ]);
        plant_args.extend([s("--data-dir"), dir.join("plant").display().to_string()]);
        plant_args.extend([s("--lease-ms"), self.lease_ms.to_string()]);
        if let Some(r) = self.rounds {
            plant_args.extend([s("--rounds"), r.to_string()]);
        }
        plant_args.extend(config(protocol::secure::Role::Plant));
        let lane = [
            s("--lossy-lane"),
            s(if self.lossy_lane { "on" } else { "off" }),
        ];
        plant_args.extend(lane.clone());
        let discovery = [s("--discovery"), s(self.discovery)];
        plant_args.extend(discovery.clone());
        let (routers, router_http, router_ep) = self.start_routers(&dir, base + 2 * n as u16 + 2);
        if let Some(first) = router_ep.first() {
            plant_args.extend([s("--connect"), first.clone()]);
        }
        let mut agents = Vec::new();
        for i in 0..n {
            // Dial with our own address as source, so OS rules can tell agents apart.
            let bind = if self.distinct_addresses {
                format!(
                    "#bind={}.{}.{}.{}:0",
                    ip(i)[0],
                    ip(i)[1],
                    ip(i)[2],
                    ip(i)[3]
                )
            } else {
                String::new()
            };
            let mut a = vec![
                s("agent"),
                s("--id"),
                i.to_string(),
                s("--run"),
                s("t"),
                s("--listen"),
                ep(ip(i), agent_port(i)),
            ];
            a.extend([
                s("--http"),
                agent_http[i].to_string(),
                s("--data-dir"),
                dir.join(format!("agent{i}")).display().to_string(),
                s("--lease-ms"),
                self.lease_ms.to_string(),
            ]);
            if self.sites > 0 {
                a.extend([s("--connect"), router_ep[i * self.sites / n].clone()]);
            } else {
                a.extend([
                    s("--connect"),
                    format!("{}{bind}", ep([127, 0, 0, 1], plant_port)),
                ]);
            }
            for j in (i + 1..n).filter(|_| !self.plant_only && self.sites == 0) {
                a.extend([
                    s("--connect"),
                    format!("{}{bind}", ep(ip(j), agent_port(j))),
                ]);
            }
            a.extend(config(protocol::secure::Role::Agent(i)));
            a.extend(lane.clone());
            a.extend(discovery.clone());
            let uid = self.agent_uids.then(|| AGENT_UID + i as u32);
            agents.push(Proc::start_as(a, dir.join(format!("agent{i}.log")), uid));
        }
        let plant = Proc::start(plant_args, dir.join("plant.log"));
        Cluster {
            _dir: tmp,
            dir,
            plant,
            agents,
            plant_http,
            agent_http,
            routers,
            router_http,
            reader: self.keys.as_ref().map(|k| {
                std::fs::read_to_string(k.join(protocol::secure::HTTP_TOKEN_FILE))
                    .expect("the key set's reader token")
                    .trim()
                    .to_owned()
            }),
        }
    }

    /// Starts one router per site on loopback, on the ports from `base` on (two per site):
    /// `(processes, HTTP addresses, endpoints)`.
    fn start_routers(
        &self,
        dir: &std::path::Path,
        base: u16,
    ) -> (Vec<Proc>, Vec<SocketAddr>, Vec<String>) {
        if self.sites == 0 {
            return Default::default();
        }
        let endpoint = |k: usize| format!("tcp/127.0.0.1:{}", base + 2 * k as u16);
        let http: Vec<SocketAddr> = (0..self.sites)
            .map(|k| SocketAddr::from(([127, 0, 0, 1], base + 2 * k as u16 + 1)))
            .collect();
        let procs = (0..self.sites)
            .map(|k| {
                let mut a: Vec<String> = vec!["router".into(), "--listen".into(), endpoint(k)];
                if k > 0 {
                    a.extend(["--connect".into(), endpoint(0)]);
                }
                a.extend(["--http".into(), http[k].to_string()]);
                a.extend(["--lease-ms".into(), self.lease_ms.to_string()]);
                Proc::start(a, dir.join(format!("router{k}.log")))
            })
            .collect();
        (procs, http, (0..self.sites).map(endpoint).collect())
    }
}

impl Cluster {
    fn plant_state(&self) -> Option<Value> {
        state_as(self.plant_http, self.reader.as_deref())
    }
    fn agent_state(&self, i: usize) -> Option<Value> {
        state_as(self.agent_http[i], self.reader.as_deref())
    }
    fn plant_round(&self) -> u64 {
        self.plant_state()
            .and_then(|v| v["round"].as_u64())
            .unwrap_or(0)
    }
    fn wait_round(&self, round: u64, timeout: Duration) {
        let started = Instant::now();
        while self.plant_round() < round {
            assert!(
                started.elapsed() < timeout,
                "timed out waiting for plant round {round}; logs:\n{}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    fn logs(&self) -> String {
        let mut out = String::new();
        for entry in std::fs::read_dir(&self.dir).unwrap().flatten() {
            if entry.path().extension().is_some_and(|e| e == "log") {
                let text = std::fs::read_to_string(entry.path()).unwrap_or_default();
                let tail: Vec<&str> = text.lines().rev().take(15).collect();
                out.push_str(&format!(
                    "--- {}\n{}\n",
                    entry.path().display(),
                    tail.into_iter().rev().collect::<Vec<_>>().join("\n")
                ));
            }
        }
        out
    }
}

fn vec_bits(xs: impl IntoIterator<Item = f64>) -> Vec<u64> {
    xs.into_iter().map(f64::to_bits).collect()
}

impl Cluster {
    /// Waits for the plant to finish `spec.rounds` and asserts a fault-free run: finished,
    /// no action missing, every agent equal to the simulator bit for bit.
    fn finish_equal_to_simulator(&mut self, spec: &ClusterSpec) {
        let rounds = spec.rounds.expect("a run with a round limit");
        let done = self.plant.finish(Duration::from_secs(600));
        assert_eq!(done["finished"], true, "{done}");
        assert_eq!(
            done["missing_actions"], 0,
            "a fault-free run misses no action"
        );
        assert_equals_simulator(self, &spec.config(), rounds);
    }
}

fn assert_equals_simulator(c: &Cluster, cfg: &RunConfig, rounds: u64) {
    let mut sim = NetworkedSim::new(Model::new(cfg.clone()).unwrap());
    for _ in 0..rounds {
        sim.step().unwrap();
    }
    for (i, agent) in sim.agents().iter().enumerate() {
        let st = wait_for(
            &format!("agent {i} at step {}", rounds - 1),
            Duration::from_secs(60),
            || {
                c.agent_state(i).filter(|s| {
                    s["steps"].as_u64() == Some(rounds - 1) && s["round"].as_u64() == Some(rounds)
                })
            },
        );
        assert_eq!(
            bits(&st["theta"]),
            vec_bits(agent.theta().iter().copied()),
            "agent {i} theta differs from the simulator"
        );
        assert_eq!(
            bits(&st["w"]),
            vec_bits(agent.w().iter().copied()),
            "agent {i} w differs from the simulator"
        );
        assert_eq!(
            st["mu"].as_f64().unwrap().to_bits(),
            agent.mu().to_bits(),
            "agent {i} mu differs from the simulator"
        );
    }
}

#[test]
fn a_fault_free_networked_run_is_bit_identical_to_the_simulator() {
    for critic in [CriticPreset::Compat, CriticPreset::Paper] {
        let spec = ClusterSpec {
            n: 8,
            critic,
            rounds: Some(2000),
            lease_ms: 5000,
            ..ClusterSpec::default()
        };
        let mut c = spec.start();
        let started = Instant::now();
        c.finish_equal_to_simulator(&spec);
        eprintln!(
            "{critic}: 8 agents x 2000 rounds in separate processes equal the simulator bit for bit ({:.1} s)",
            started.elapsed().as_secs_f64()
        );
    }
}

/// Metropolis weights depend on both ends' degrees, so every agent must agree on the
/// round's random graph and on every neighbour's degree: across processes the run still
/// equals the simulator bit for bit (the uniform rule above checks less). The agents are
/// given only the plant's locator and find each other by gossip discovery: the run
/// equals the simulator only if every intended edge delivered every round, so the
/// discovered mesh is the intended graph.
#[test]
fn a_metropolis_weighted_run_of_agents_that_dial_only_the_plant_equals_the_simulator() {
    let rounds = 1000;
    let spec = ClusterSpec {
        n: 6,
        weights: WeightRule::Metropolis,
        rounds: Some(rounds),
        lease_ms: 5000,
        plant_only: true,
        discovery: "gossip",
        ..ClusterSpec::default()
    };
    let mut c = spec.start();
    c.finish_equal_to_simulator(&spec);
    // The rule really is Metropolis: some agent's weights differ from uniform 1/(d+1).
    let uneven = (0..spec.n).any(|i| {
        let st = c.agent_state(i).unwrap();
        let w = st["weights"].as_array().unwrap();
        let uniform = 1.0 / w.len() as f64;
        w.iter()
            .any(|p| (p[1].as_f64().unwrap() - uniform).abs() > 1e-12)
    });
    assert!(uneven, "every agent's last weights were uniform");
    for i in 0..spec.n {
        let st = c.agent_state(i).unwrap();
        assert_eq!(
            st["peers_alive"].as_array().unwrap().len(),
            spec.n,
            "agent {i}: {st}"
        );
        assert_eq!(st["unreachable"], serde_json::json!([]), "agent {i}");
    }
    eprintln!(
        "metropolis, discovered mesh: 6 agents dialing only the plant x {rounds} rounds in separate processes equal the simulator bit for bit"
    );
}

/// Publishes every kind of bad gossip at every agent until `stop`, from a peer that is
/// not part of the run. Returns how many bad messages it sent.
fn bad_peer(
    agent_endpoints: Vec<String>,
    n: usize,
    k: usize,
    round_of: impl Fn() -> u64 + Send + 'static,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> std::thread::JoinHandle<(u64, u64)> {
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let opts = protocol::NetOptions {
                connect: agent_endpoints,
                ..protocol::NetOptions::default()
            };
            let session = protocol::zenoh::open(protocol::zenoh_config(&opts).unwrap())
                .await
                .unwrap();
            let keys = protocol::Keys::new("t").unwrap();
            // It also listens to the agents' telemetry, as a dashboard would.
            let telemetry = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
            let t = telemetry.clone();
            let _sub = session
                .declare_subscriber(keys.telemetries())
                .callback(move |s| {
                    if serde_json::from_slice::<protocol::TelemetryMsg>(&s.payload().to_bytes())
                        .is_ok()
                    {
                        t.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }
                })
                .await
                .unwrap();
            let mut sent = 0u64;
            while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                let now = round_of();
                for to in 0..n {
                    let from = (to + 1) % n;
                    let msg = |round: u64, from: usize, w: Vec<f64>| {
                        protocol::encode_round(&protocol::GossipMsg {
                            v: protocol::PROTOCOL_VERSION,
                            round,
                            from,
                            degree: 1,
                            w,
                        })
                    };
                    let good = |w: Vec<f64>| msg(now, from, w);
                    let mut nan_w = vec![0.0; k];
                    nan_w[0] = f64::NAN;
                    let nan = good(nan_w);
                    let mut inf_w = vec![0.0; k];
                    inf_w[k - 1] = f64::INFINITY;
                    let inf = good(inf_w);
                    let other_id = msg(now, (from + 1) % n, vec![9.0; k]);
                    let stale = msg(0, from, vec![9.0; k]);
                    let future = msg(now + 100, from, vec![9.0; k]);
                    let huge = vec![b' '; 1_000_000];
                    for payload in [
                        nan,
                        inf,
                        good(vec![9.0; k + 1]),
                        other_id,
                        stale,
                        future,
                        huge,
                    ] {
                        session.put(keys.gossip(from, to), payload).await.unwrap();
                        sent += 1;
                    }
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            session.close().await.unwrap();
            (sent, telemetry.load(std::sync::atomic::Ordering::Relaxed))
        })
    })
}

#[test]
fn bad_gossip_is_rejected_by_reason_and_never_mixed() {
    let rounds = 600;
    let spec = ClusterSpec {
        n: 4,
        topology: TopologySpec::Full,
        rounds: Some(rounds),
        lease_ms: 5000,
        ..ClusterSpec::default()
    };
    let mut c = spec.start();
    let endpoints: Vec<String> = c
        .agents
        .iter()
        .map(|a| a.args[a.args.iter().position(|x| x == "--listen").unwrap() + 1].clone())
        .collect();
    let k = marl_core::critic::dim(spec.critic, spec.n);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let http0 = c.agent_http[0];
    let peer = bad_peer(
        endpoints,
        spec.n,
        k,
        move || state(http0).and_then(|s| s["round"].as_u64()).unwrap_or(0),
        stop.clone(),
    );
    let done = c.plant.finish(Duration::from_secs(300));
    assert_eq!(done["finished"], true, "{done}");
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let (sent, telemetry) = peer.join().unwrap();
    assert!(
        telemetry > 0,
        "the agents' telemetry is readable by any peer of the run"
    );
    assert_equals_simulator(&c, &spec.config(), rounds);
    for i in 0..spec.n {
        let st = c.agent_state(i).unwrap();
        let rejected = &st["counters"]["rejected"];
        for reason in [
            "non_finite",
            "dimension",
            "sender",
            "stale",
            "future",
            "too_large",
        ] {
            assert!(
                rejected[reason].as_u64().unwrap_or(0) > 0,
                "agent {i}: no `{reason}` rejection counted: {rejected}"
            );
        }
        let metrics = http_get(c.agent_http[i], "/metrics").unwrap();
        assert!(
            metrics.contains("netmarl_agent_rejected_messages_total{")
                && metrics.contains("reason=\"non_finite\""),
            "{metrics}"
        );
        eprintln!("agent {i}: rejected {rejected}");
    }
    eprintln!(
        "bad peer sent {sent} messages and read {telemetry} telemetry samples; the 4 honest agents equal the simulator after {rounds} rounds"
    );
}

#[test]
fn kill_minus_9_of_an_agent_and_of_the_plant_resume_from_checkpoints() {
    let every = 20;
    let spec = ClusterSpec {
        n: 4,
        gossip_deadline_ms: 300,
        action_deadline_ms: 800,
        checkpoint_every: every,
        ..ClusterSpec::default()
    };
    let mut c = spec.start();
    c.wait_round(150, Duration::from_secs(120));
    // Agent 2: read its learning steps and what it reports on disk, kill -9 at once, start
    // it again.
    let st = c.agent_state(2).unwrap();
    let before = st["steps"].as_u64().unwrap();
    let on_disk = st["checkpoint_on_disk"].as_u64().unwrap_or(0);
    c.agents[2].kill9();
    let killed_at_round = c.plant_round();
    c.agents[2].spawn();
    let st = wait_for("agent 2 back", Duration::from_secs(60), || c.agent_state(2));
    let (ck_round, restored) = (
        st["restored"][0].as_u64().unwrap(),
        st["restored"][1].as_u64().unwrap(),
    );
    let lost = before.saturating_sub(restored);
    // What it said was on disk survives; and since an agent hands the writer a checkpoint
    // only once the previous one is on disk, a kill loses under two intervals however slow
    // the disk (one interval while the newest write is still under way).
    assert!(
        ck_round >= on_disk,
        "agent 2 restored the checkpoint of round {ck_round}, but reported round {on_disk} on disk before the kill"
    );
    assert!(
        restored + 2 * every >= before,
        "restored {restored} steps, had at least {before}: more than two checkpoint intervals lost"
    );
    let rejoined = wait_for("agent 2 learning again", Duration::from_secs(60), || {
        c.agent_state(2)
            .filter(|s| s["steps"].as_u64().unwrap() > restored + 20)
            .map(|s| s["round"].as_u64().unwrap())
    });
    eprintln!(
        "agent 2: had >= {before} steps, restored {restored} (checkpoint of round {ck_round}), lost <= {lost}; killed at plant round {killed_at_round}, learning again at round {rejoined}"
    );
    // The plant: kill -9, start again; the run goes on from its checkpoint.
    let steps_before: Vec<u64> = (0..4)
        .map(|i| c.agent_state(i).unwrap()["steps"].as_u64().unwrap())
        .collect();
    // How long the plant waited is wall-clock time, which a loaded machine stretches: it is
    // printed, not asserted (the deadline logic itself is tested on simulated time in
    // env-sim's core tests and tests/cores.rs).
    // The plant never waits for its writer (a clock must keep its ticks), so how far the
    // disk trails the cadence depends on the disk; what it reported on disk must survive.
    let first = c.plant_state().unwrap();
    let plant_round = first["round"].as_u64().unwrap();
    let plant_on_disk = first["checkpoint_on_disk"].as_u64().unwrap_or(0);
    c.plant.kill9();
    c.plant.spawn();
    let pst = wait_for("plant back", Duration::from_secs(60), || c.plant_state());
    let restored_round = pst["restored_round"].as_u64().unwrap();
    assert!(
        // (a round or two may close between the read and the kill, never a whole interval)
        restored_round >= plant_on_disk && restored_round < plant_round + every,
        "plant restored round {restored_round}, was at {plant_round} with round {plant_on_disk} reported on disk"
    );
    c.wait_round(restored_round + 100, Duration::from_secs(120));
    let steps_after: Vec<u64> = (0..4)
        .map(|i| c.agent_state(i).unwrap()["steps"].as_u64().unwrap())
        .collect();
    assert!(
        steps_after
            .iter()
            .zip(&steps_before)
            .all(|(a, b)| *a >= b + 50),
        "agents keep learning after the plant restart: {steps_before:?} -> {steps_after:?}"
    );
    let pst = c.plant_state().unwrap();
    for (i, a) in c.agents.iter_mut().enumerate() {
        assert!(a.alive(), "agent {i} exited");
    }
    eprintln!(
        "plant: killed at round {plant_round} (on disk {plant_on_disk}, {} checkpoints superseded), restored round {restored_round}; max action wait {} ms before (agent kill included), {} ms after, rounds over the deadline {} and {}; agents' steps {steps_before:?} -> {steps_after:?}",
        first["checkpoints_superseded"],
        first["max_wait_ms"],
        pst["max_wait_ms"],
        first["rounds_over_deadline"],
        pst["rounds_over_deadline"]
    );
    for a in &mut c.agents {
        assert!(
            a.terminate().unwrap().success(),
            "SIGTERM stops an agent cleanly"
        );
    }
}

fn iptables(args: &[&str]) -> bool {
    Command::new("iptables")
        .arg("-w")
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Drops loopback traffic between addresses `a` and `b` (on INPUT); healed on drop.
fn cut_between(a: &str, b: &str) -> Chains {
    let mut cut = Chains::new();
    cut.add(
        "T",
        "INPUT",
        &[
            rule(&["-s", a, "-d", b, "-j", "DROP"]),
            rule(&["-s", b, "-d", a, "-j", "DROP"]),
        ],
    );
    cut
}

/// Waits until agents 0 and 1 both report the edge between them gone; the time it took.
fn pair_gone(c: &Cluster) -> Duration {
    let t0 = Instant::now();
    wait_for(
        "agents 0 and 1 to report the edge gone",
        Duration::from_secs(10),
        || (!sees(c, 0, 1) && !sees(c, 1, 0)).then_some(()),
    );
    t0.elapsed()
}

/// Waits until agents 0 and 1 see each other again (the time it took, returned) and 0
/// mixes 1's gossip again.
fn pair_back(c: &Cluster) -> Duration {
    let t1 = Instant::now();
    wait_for(
        "agents 0 and 1 to meet again",
        Duration::from_secs(20),
        || (sees(c, 0, 1) && sees(c, 1, 0)).then_some(()),
    );
    let back = t1.elapsed();
    let m01 = mixed(c, 0, 1).0;
    wait_for("0 to mix 1's gossip again", Duration::from_secs(20), || {
        (mixed(c, 0, 1).0 > m01 + 20).then_some(())
    });
    back
}

fn disagreement(c: &Cluster) -> f64 {
    let ws: Vec<Vec<f64>> = (0..c.agents.len())
        .map(|i| {
            c.agent_state(i).unwrap()["w"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect();
    let n = ws.len() as f64;
    let k = ws[0].len();
    let mean: Vec<f64> = (0..k)
        .map(|d| ws.iter().map(|w| w[d]).sum::<f64>() / n)
        .collect();
    (ws.iter()
        .map(|w| {
            w.iter()
                .zip(&mean)
                .map(|(x, m)| (x - m).powi(2))
                .sum::<f64>()
        })
        .sum::<f64>()
        / n)
        .sqrt()
}

fn mean_disagreement(c: &Cluster, samples: usize) -> f64 {
    (0..samples)
        .map(|_| {
            std::thread::sleep(Duration::from_millis(100));
            disagreement(c)
        })
        .sum::<f64>()
        / samples as f64
}

fn sees(c: &Cluster, i: usize, j: usize) -> bool {
    c.agent_state(i).is_some_and(|s| {
        s["peers_alive"]
            .as_array()
            .unwrap()
            .iter()
            .any(|x| x.as_u64() == Some(j as u64))
    })
}

fn mixed(c: &Cluster, i: usize, j: usize) -> (u64, u64) {
    let s = c.agent_state(i).unwrap();
    (
        s["mixed_from"][j.to_string()].as_u64().unwrap_or(0),
        s["counters"]["rounds"].as_u64().unwrap(),
    )
}

/// What agent 2 mixed from agents 0 and 1, and they from 2, with each one's rounds: read
/// before a cut of the pair 0-1 and again during it, to check that the third pairs kept
/// exchanging every round they completed.
struct ThirdPairs {
    from_0: (u64, u64),
    from_1: u64,
    to_0: (u64, u64),
    to_1: (u64, u64),
}

impl ThirdPairs {
    /// The reading during a cut: agent 2's rounds with its first counter.
    fn read(c: &Cluster) -> Self {
        Self {
            from_0: mixed(c, 2, 0),
            from_1: mixed(c, 2, 1).0,
            to_0: mixed(c, 0, 2),
            to_1: mixed(c, 1, 2),
        }
    }

    /// The reading before a cut: agent 2's rounds read again after every counter, so the
    /// rounds the four reads take (a few at the cut tests' 1,000-2,000 rounds/s) are not
    /// taken for lost gossip.
    fn read_before(c: &Cluster) -> Self {
        let mut t = Self::read(c);
        t.from_0.1 = mixed(c, 2, 0).1;
        t
    }

    /// Asserts that between 2 and either of 0, 1 at most `slack` of the rounds from `before`
    /// to `self` went unmixed (beyond the reads' lag).
    fn assert_kept_since(&self, before: &Self, slack: f64) {
        let allowed = |rounds: u64| 2 + (slack * rounds as f64) as u64; // 2: the reads' lag
        let rounds_2 = self.from_0.1 - before.from_0.1;
        assert!(
            self.from_0.0 - before.from_0.0 + allowed(rounds_2) >= rounds_2
                && self.from_1 - before.from_1 + allowed(rounds_2) >= rounds_2,
            "agent 2 lost gossip from 0 or 1 during the cut: {rounds_2} rounds, mixed {} from 0 and {} from 1",
            self.from_0.0 - before.from_0.0,
            self.from_1 - before.from_1
        );
        let (r0, r1) = (self.to_0.1 - before.to_0.1, self.to_1.1 - before.to_1.1);
        assert!(
            self.to_0.0 - before.to_0.0 + allowed(r0) >= r0
                && self.to_1.0 - before.to_1.0 + allowed(r1) >= r1,
            "agents 0/1 lost gossip from 2 during the cut: {r0} and {r1} rounds, mixed {} and {}",
            self.to_0.0 - before.to_0.0,
            self.to_1.0 - before.to_1.0
        );
    }
}

#[test]
fn an_os_level_link_cut_is_detected_the_rest_keeps_exchanging_and_the_heal_restores_consensus() {
    if std::env::var_os("NETMARL_SKIP_IPTABLES").is_some() {
        eprintln!("skipped: NETMARL_SKIP_IPTABLES is set");
        return;
    }
    assert!(
        iptables(&["-L", "INPUT", "-n"]),
        "this test needs root and iptables (set NETMARL_SKIP_IPTABLES=1 to skip it)"
    );
    let spec = ClusterSpec {
        n: 3,
        topology: TopologySpec::Full,
        gossip_deadline_ms: 300,
        action_deadline_ms: 800,
        distinct_addresses: true,
        ..ClusterSpec::default()
    };
    let c = spec.start();
    c.wait_round(500, Duration::from_secs(120));
    let before = mean_disagreement(&c, 20);
    assert!(sees(&c, 0, 1) && sees(&c, 1, 0));
    let third = ThirdPairs::read_before(&c);
    let round_at_cut = c.plant_round();
    let cut = cut_between("127.0.0.10", "127.0.0.11");
    let detection = pair_gone(&c);
    std::thread::sleep(Duration::from_secs(4));
    let during = mean_disagreement(&c, 20);
    let round_before_heal = c.plant_round();
    ThirdPairs::read(&c).assert_kept_since(&third, 0.0);
    assert!(
        round_before_heal > round_at_cut + 10,
        "the run kept advancing: {round_at_cut} -> {round_before_heal}"
    );
    drop(cut);
    let back = pair_back(&c);
    let recovered = wait_for(
        "disagreement back to its pre-fault level",
        Duration::from_secs(60),
        || {
            let d = mean_disagreement(&c, 10);
            (d < 1.5 * before).then_some(d)
        },
    );
    eprintln!(
        "cut 0-1 at round {round_at_cut}: detected by both in {:.2} s, disagreement {before:.3e} -> {during:.3e} during, {recovered:.3e} after heal; edge back {:.2} s after heal; run advanced {} rounds during the cut",
        detection.as_secs_f64(),
        back.as_secs_f64(),
        round_before_heal - round_at_cut
    );
}

/// Whether iptables can be driven here (root, the binary present); the reason if not.
fn iptables_unavailable() -> Option<&'static str> {
    if std::env::var_os("NETMARL_SKIP_IPTABLES").is_some() {
        return Some("NETMARL_SKIP_IPTABLES is set");
    }
    (!iptables(&["-L", "INPUT", "-n"]))
        .then_some("iptables cannot be run (needs root and iptables)")
}

/// `iptables -w args`, its standard output when it succeeds.
fn iptables_out(args: &[&str]) -> Option<String> {
    let out = Command::new("iptables")
        .arg("-w")
        .args(args)
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Chains of our own, each jumped to from a built-in chain (`INPUT`, `OUTPUT`); on drop
/// (a panicking test included) the jumps go and the chains are flushed and deleted.
struct Chains {
    made: Vec<(String, &'static str)>,
}

impl Chains {
    fn new() -> Self {
        Self { made: Vec::new() }
    }

    /// Creates chain `NETMARL_<tag><pid>` with `rules` (each appended) and jumps to it
    /// first thing in `hook`.
    fn add(&mut self, tag: &str, hook: &'static str, rules: &[Vec<String>]) -> String {
        let chain = format!("NETMARL_{tag}{}", std::process::id() % 100_000);
        assert!(iptables(&["-N", &chain]), "cannot create chain {chain}");
        self.made.push((chain.clone(), hook));
        for rule in rules {
            let mut args = vec!["-A", chain.as_str()];
            args.extend(rule.iter().map(String::as_str));
            assert!(iptables(&args), "iptables {args:?}");
        }
        assert!(iptables(&["-I", hook, "-j", &chain]));
        chain
    }
}

impl Drop for Chains {
    fn drop(&mut self) {
        for (chain, hook) in self.made.drain(..).rev() {
            iptables(&["-D", hook, "-j", &chain]);
            iptables(&["-F", &chain]);
            iptables(&["-X", &chain]);
        }
    }
}

fn rule(words: &[&str]) -> Vec<String> {
    words.iter().map(|w| w.to_string()).collect()
}

/// Drops `probability` of every packet to `addr` (on INPUT) and of every packet from it
/// (on OUTPUT): on loopback each packet passes both hooks, so each direction loses
/// `probability` once.
fn lossy(addr: &str, probability: f64) -> Chains {
    let p = probability.to_string();
    let drop_if = |dir: &str| {
        rule(&[
            dir,
            addr,
            "-m",
            "statistic",
            "--mode",
            "random",
            "--probability",
            &p,
            "-j",
            "DROP",
        ])
    };
    let mut c = Chains::new();
    c.add("LI", "INPUT", &[drop_if("-d")]);
    c.add("LO", "OUTPUT", &[drop_if("-s")]);
    c
}

/// Counts the packets `addr` sends, UDP and TCP apart (rules that only count); read with
/// [`sent_packets`].
fn count_sent(addr: &str) -> (Chains, String) {
    let mut c = Chains::new();
    let chain = c.add(
        "S",
        "OUTPUT",
        &[
            rule(&["-s", addr, "-p", "udp", "-j", "RETURN"]),
            rule(&["-s", addr, "-p", "tcp", "-j", "RETURN"]),
        ],
    );
    (c, chain)
}

/// `(udp, tcp)` packets counted so far in `chain` (see [`count_sent`]).
fn sent_packets(chain: &str) -> (u64, u64) {
    let text = iptables_out(&["-L", chain, "-v", "-x", "-n"]).expect("list the counting chain");
    let (mut udp, mut tcp) = (0, 0);
    for line in text.lines().skip(2) {
        let f: Vec<&str> = line.split_whitespace().collect();
        let (Some(pkts), Some(prot)) = (f.first().and_then(|p| p.parse::<u64>().ok()), f.get(3))
        else {
            continue;
        };
        match *prot {
            "udp" | "17" => udp += pkts,
            "tcp" | "6" => tcp += pkts,
            _ => {}
        }
    }
    (udp, tcp)
}

/// What one lane did over a fault-free window and a window of 20 % loss on agent 0.
#[derive(Debug)]
struct LaneRun {
    /// Rounds of the fault-free window and the packets agent 0 sent in it.
    clean_rounds: u64,
    udp: u64,
    tcp: u64,
    /// Rounds the run advanced in the lossy window.
    lossy_rounds: u64,
    lossy_seconds: f64,
    /// Per neighbour j of agent 0: rounds j completed in the lossy window, and how many of
    /// them mixed agent 0's gossip.
    from_lossy: Vec<(u64, u64)>,
    /// The least share of rounds any pair without agent 0 mixed in the lossy window.
    others_min_share: f64,
    /// Per neighbour j: its edge record of agent 0 at the end (delivered/late/missing),
    /// when its build keeps one.
    edges: Vec<Value>,
}

/// A run of 4 agents (full graph, each on its own address, 127.0.0.40 and up: the cut
/// test, which may run at the same time, uses .10 and up) with `lossy_lane`: packets
/// agent 0 sends over 3 s fault-free, then 10 s of 20 % loss on agent 0's address.
fn lane_run(lossy_lane: bool) -> LaneRun {
    const AGENT0: &str = "127.0.0.40";
    let n = 4;
    let spec = ClusterSpec {
        n,
        topology: TopologySpec::Full,
        gossip_deadline_ms: 50,
        action_deadline_ms: 150,
        distinct_addresses: true,
        first_address: 40,
        // Under loss a TCP link's keep-alives are retransmitted too: a longer lease keeps
        // the sessions up, so the window measures messages, not reconnections.
        lease_ms: 3000,
        lossy_lane,
        // The waits that follow the network: a lost message costs agent 0's neighbours
        // a few milliseconds once its record shows it lossy.
        deadlines: "adaptive",
        ..ClusterSpec::default()
    };
    let c = spec.start();
    c.wait_round(100, Duration::from_secs(120));
    let (counting, chain) = count_sent(AGENT0);
    let r0 = c.plant_round();
    std::thread::sleep(Duration::from_secs(3));
    let (udp, tcp) = sent_packets(&chain);
    let clean_rounds = c.plant_round() - r0;
    drop(counting);
    let rounds_of = |st: &[Value]| -> Vec<u64> {
        st.iter()
            .map(|s| s["counters"]["rounds"].as_u64().unwrap())
            .collect()
    };
    let mixed_of = |st: &[Value], i: usize, j: usize| -> u64 {
        st[i]["mixed_from"][j.to_string()].as_u64().unwrap_or(0)
    };
    let states = || -> Vec<Value> { (0..n).map(|i| c.agent_state(i).unwrap()).collect() };
    let before = states();
    let round_at = c.plant_round();
    let t0 = Instant::now();
    let loss = lossy(AGENT0, 0.2);
    std::thread::sleep(Duration::from_secs(10));
    let after = states();
    let lossy_rounds = c.plant_round() - round_at;
    let lossy_seconds = t0.elapsed().as_secs_f64();
    drop(loss);
    let (rb, ra) = (rounds_of(&before), rounds_of(&after));
    let from_lossy = (1..n)
        .map(|j| {
            (
                ra[j] - rb[j],
                mixed_of(&after, j, 0) - mixed_of(&before, j, 0),
            )
        })
        .collect();
    let mut others_min_share = f64::INFINITY;
    for j in 1..n {
        for k in (1..n).filter(|&k| k != j) {
            let mixed = mixed_of(&after, j, k) - mixed_of(&before, j, k);
            // The states are read one agent at a time, a round or two apart.
            let share = (mixed + 2) as f64 / (ra[j] - rb[j]).max(1) as f64;
            others_min_share = others_min_share.min(share);
        }
    }
    let edges = (1..n).map(|j| after[j]["edges"]["0"].clone()).collect();
    LaneRun {
        clean_rounds,
        udp,
        tcp,
        lossy_rounds,
        lossy_seconds,
        from_lossy,
        others_min_share,
        edges,
    }
}

/// Issue 13's lossy lane, across processes and the kernel: per-round messages ride UDP
/// beside each TCP session, so 20 % packet loss on one agent's address (iptables, both
/// directions) shows up as that agent's missing gossip while the run goes on and every
/// other pair keeps exchanging. The control run without the lane sends no UDP at all.
/// Speeds are printed side by side, not asserted.
#[test]
fn per_round_messages_ride_udp_so_loss_on_one_agent_is_its_missing_gossip_not_a_stall() {
    if let Some(why) = iptables_unavailable() {
        eprintln!("skipped: {why}; this test drops packets with iptables");
        return;
    }
    let on = lane_run(true);
    let off = lane_run(false);
    for (lane, r) in [("on", &on), ("off", &off)] {
        let share: Vec<String> = r
            .from_lossy
            .iter()
            .map(|(rounds, mixed)| format!("{mixed}/{rounds}"))
            .collect();
        eprintln!(
            "lossy lane {lane}: fault-free, agent 0 sent {} UDP and {} TCP packets in {} rounds ({:.1} UDP, {:.1} TCP per round); with 20 % loss on agent 0: {} rounds in {:.1} s ({:.1} rounds/s), its neighbours mixed its gossip in {} of their rounds, the other pairs in at least {:.0} % of theirs; agent 0's edge at its neighbours: {:?}",
            r.udp,
            r.tcp,
            r.clean_rounds,
            r.udp as f64 / r.clean_rounds.max(1) as f64,
            r.tcp as f64 / r.clean_rounds.max(1) as f64,
            r.lossy_rounds,
            r.lossy_seconds,
            r.lossy_rounds as f64 / r.lossy_seconds,
            share.join(", "),
            100.0 * r.others_min_share.min(1.0),
            r.edges
        );
    }
    // Where the messages go. Each round agent 0 sends its action and a gossip message to
    // each of 3 neighbours, each express (a datagram of its own).
    assert!(on.clean_rounds >= 20, "{on:?}");
    assert!(
        on.udp >= 3 * on.clean_rounds,
        "with the lane, agent 0's per-round messages ride UDP: {on:?}"
    );
    assert_eq!(off.udp, 0, "without the lane nothing rides UDP: {off:?}");
    // Loss on one agent: the run keeps going, its gossip goes missing at its neighbours
    // (not every round: it is not cut off), and the other pairs lose nothing of note.
    assert!(
        on.lossy_rounds >= 20,
        "the run kept advancing under loss on agent 0: {on:?}"
    );
    for &(rounds, mixed) in &on.from_lossy {
        assert!(rounds >= 10, "{on:?}");
        assert!(
            mixed < rounds,
            "agent 0's lost gossip shows as rounds mixed without it: {on:?}"
        );
        assert!(mixed > 0, "agent 0 was not cut off: {on:?}");
    }
    assert!(
        on.others_min_share >= 0.9,
        "pairs without agent 0 kept exchanging: {on:?}"
    );
}

/// Zenoh config keys and JSON5 values applied over a probe's config.
type Overrides = Vec<(&'static str, String)>;

/// What a probe session saw.
#[derive(Debug)]
struct Probed {
    /// Samples received per subscribed key expression.
    samples: Vec<u64>,
    /// Messages it published.
    forged: u64,
    /// Most peers its session had at once while the run was on (0: it never joined).
    peers: usize,
}

/// A zenoh session beside a run: built from `config` (a role's key-set config, with
/// `overrides` applied on top, or a plain config), dialing `connect`, counting samples on
/// each of `subscribe`, and, with `forge`, publishing on keys that belong to others every
/// 5 ms: agent 2's and agent 3's gossip to agent 0 (well formed, sender id = key, the
/// current round, huge values), agent 0's action and agent 0's reward. Forged messages go
/// to remote peers only (a session delivers its own puts to its own subscribers).
fn probe(
    config: Option<PathBuf>,
    overrides: Overrides,
    connect: Vec<String>,
    subscribe: Vec<String>,
    forge: Option<(usize, Box<dyn Fn() -> u64 + Send>)>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> std::thread::JoinHandle<Probed> {
    use protocol::zenoh::sample::Locality;
    use std::sync::atomic::{AtomicU64, Ordering};
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let opts = protocol::NetOptions {
                connect,
                config_file: config,
                ..protocol::NetOptions::default()
            };
            let mut c = protocol::zenoh_config(&opts).unwrap();
            for (k, v) in &overrides {
                c.insert_json5(k, v).unwrap();
            }
            let session = protocol::zenoh::open(c).await.unwrap();
            let keys = protocol::Keys::new("t").unwrap();
            let mut counts = Vec::new();
            let mut subs = Vec::new();
            for key in subscribe {
                let n = std::sync::Arc::new(AtomicU64::new(0));
                let m = n.clone();
                subs.push(
                    session
                        .declare_subscriber(key)
                        .callback(move |_| {
                            m.fetch_add(1, Ordering::Relaxed);
                        })
                        .await
                        .unwrap(),
                );
                counts.push(n);
            }
            let mut forged = 0u64;
            let mut peers = 0;
            let mut tick = 0u64;
            while !stop.load(Ordering::SeqCst) {
                tick += 1;
                if tick % 20 == 0 {
                    peers = peers.max(session.info().peers_zid().await.count());
                }
                if let Some((k, round_of)) = &forge {
                    let now = round_of();
                    for round in [now, now + 1] {
                        let gossip = |from: usize| {
                            protocol::encode_round(&protocol::GossipMsg {
                                v: protocol::PROTOCOL_VERSION,
                                round,
                                from,
                                degree: 3,
                                w: vec![1e3; *k],
                            })
                        };
                        let action = protocol::encode_round(&protocol::ActionMsg {
                            v: protocol::PROTOCOL_VERSION,
                            round,
                            agent: 0,
                            a: 50.0,
                            eta: 50.0,
                            degree: 3,
                            heard: 3,
                        });
                        let reward = protocol::encode_round(&protocol::RewardMsg {
                            v: protocol::PROTOCOL_VERSION,
                            round,
                            agent: 0,
                            reward: 1e3,
                        });
                        for (key, payload) in [
                            (keys.gossip(2, 0), gossip(2)),
                            (keys.gossip(3, 0), gossip(3)),
                            (keys.action(0), action),
                            (keys.reward(0), reward),
                        ] {
                            session
                                .put(key, payload)
                                .allowed_destination(Locality::Remote)
                                .await
                                .unwrap();
                            forged += 1;
                        }
                    }
                }
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
            drop(subs);
            session.close().await.unwrap();
            Probed {
                samples: counts.iter().map(|n| n.load(Ordering::Relaxed)).collect(),
                forged,
                peers,
            }
        })
    })
}

fn generate_keys(dir: &std::path::Path, n: usize) -> PathBuf {
    let out = dir.join("keys");
    protocol::secure::generate(&protocol::secure::KeyOptions {
        run: "t".into(),
        agents: n,
        out: out.clone(),
        mount: None,
        valid_days: 1,
        force: false,
    })
    .unwrap();
    out
}

fn listen_endpoint(p: &Proc) -> String {
    p.args[p.args.iter().position(|x| x == "--listen").unwrap() + 1].clone()
}

/// Issue 6's acceptance, over real processes: with the key set (QUIC + mutual TLS +
/// user/password + default-deny ACL) a curious agent subscribing to another agent's
/// reward gets nothing while its own arrives; its forged gossip, action and reward on
/// other agents' keys are dropped; peers with a wrong password, a certificate of another
/// CA or no credentials never join; and the run equals the simulator bit for bit. The
/// same probes against a run without the key set read the reward and move agent 0 off
/// the simulator, so each assertion could fail.
#[test]
fn the_acl_keeps_rewards_private_drops_impersonation_and_refuses_outsiders() {
    use std::sync::Arc;
    use std::sync::atomic::AtomicBool;
    let rounds = 400;
    let n = 4;
    let keydir = tempfile::tempdir().unwrap();
    let keys = generate_keys(keydir.path(), n);
    let other_ca = generate_keys(&keydir.path().join("other"), n);
    let k = marl_core::critic::dim(CriticPreset::Compat, n);
    for secure in [false, true] {
        let spec = ClusterSpec {
            n,
            topology: TopologySpec::Full,
            rounds: Some(rounds),
            lease_ms: 5000,
            keys: secure.then(|| keys.clone()),
            ..ClusterSpec::default()
        };
        let mut c = spec.start();
        let plant_ep = listen_endpoint(&c.plant);
        let agent0_ep = listen_endpoint(&c.agents[0]);
        let stop = Arc::new(AtomicBool::new(false));
        let http0 = c.agent_http[0];
        let reader = c.reader.clone();
        let pk = protocol::Keys::new("t").unwrap();
        // The curious agent: agent 1's own credentials, a second session of its own.
        let curious = probe(
            secure.then(|| protocol::secure::Role::Agent(1).config_file(&keys)),
            Vec::new(),
            vec![plant_ep.clone(), agent0_ep.clone()],
            vec![pk.reward(0), pk.reward(1)],
            Some((
                k,
                Box::new(move || {
                    state_as(http0, reader.as_deref())
                        .and_then(|s| s["round"].as_u64())
                        .unwrap_or(0)
                }),
            )),
            stop.clone(),
        );
        let mut outsiders = Vec::new();
        if secure {
            let agent1 = protocol::secure::Role::Agent(1);
            let cases: Vec<(&str, Option<PathBuf>, Overrides)> = vec![
                (
                    "wrong password",
                    Some(agent1.config_file(&keys)),
                    vec![("transport/auth/usrpwd/password", "\"guess\"".into())],
                ),
                (
                    "the right certificate and no password",
                    Some(agent1.config_file(&keys)),
                    vec![
                        ("transport/auth/usrpwd/user", "null".into()),
                        ("transport/auth/usrpwd/password", "null".into()),
                    ],
                ),
                (
                    "certificate of another CA",
                    Some(agent1.config_file(&other_ca)),
                    Vec::new(),
                ),
                ("no credentials", None, Vec::new()),
            ];
            for (what, cfg, overrides) in cases {
                outsiders.push((
                    what,
                    probe(
                        cfg,
                        overrides,
                        vec![plant_ep.clone(), agent0_ep.clone()],
                        vec![format!("{}/**", pk.prefix())],
                        None,
                        stop.clone(),
                    ),
                ));
            }
        }
        // The curious agent's HTTP reads: it holds agent 1's files, not the reader token.
        // Secure: every other role's /state and /metrics answer 401 (with a wrong token
        // too) while /healthz answers; plain: they answer 200 (the control).
        wait_for("the run under way", Duration::from_secs(60), || {
            (c.plant_round() > 10).then_some(())
        });
        let wrong = c.reader.as_deref().map(|t| format!("Bearer {t}x"));
        for (who, addr) in std::iter::once(("plant".to_string(), c.plant_http)).chain(
            [0, 2, 3]
                .into_iter()
                .map(|i| (format!("agent {i}"), c.agent_http[i])),
        ) {
            let healthz = http(addr, "GET", "/healthz", &[], b"").map(|r| r.0);
            assert_eq!(healthz, Some(200), "{who}'s /healthz");
            for path in ["/state", "/metrics"] {
                let open = http(addr, "GET", path, &[], b"").map(|r| r.0);
                let expected = if secure { 401 } else { 200 };
                assert_eq!(
                    open,
                    Some(expected),
                    "secure = {secure}: {who} {path} without a token"
                );
                if let Some(w) = &wrong {
                    let got = http(addr, "GET", path, &[("Authorization", w)], b"").map(|r| r.0);
                    assert_eq!(got, Some(401), "{who} {path} with a wrong token");
                }
            }
        }
        let done = c.plant.finish(Duration::from_secs(300));
        stop.store(true, std::sync::atomic::Ordering::SeqCst);
        assert_eq!(done["finished"], true, "{done}");
        let seen = curious.join().unwrap();
        eprintln!("secure = {secure}: curious agent 1 {seen:?}");
        if !secure {
            assert!(
                seen.samples[0] > 0,
                "control: without the ACL agent 1 reads agent 0's reward"
            );
            let st = c.agent_state(0).unwrap();
            let mut sim = NetworkedSim::new(Model::new(spec.config()).unwrap());
            for _ in 0..rounds {
                sim.step().unwrap();
            }
            assert_ne!(
                bits(&st["w"]),
                vec_bits(sim.agents()[0].w().iter().copied()),
                "control: without the ACL the forged gossip moves agent 0"
            );
            continue;
        }
        assert_eq!(
            seen.samples[0], 0,
            "agent 1 received agent 0's reward through the ACL"
        );
        assert!(
            seen.samples[1] >= 200,
            "agent 1's own reward reaches its second session: {seen:?}"
        );
        assert!(seen.forged > 0);
        assert_eq!(done["missing_actions"], 0, "{done}");
        assert_equals_simulator(&c, &spec.config(), rounds);
        for i in 0..n {
            let st = c.agent_state(i).unwrap();
            assert_eq!(
                st["counters"]["rejected"],
                serde_json::json!({}),
                "agent {i}: nothing forged reached its decoder"
            );
        }
        for (what, h) in outsiders {
            let o = h.join().unwrap();
            eprintln!("outsider with {what}: {o:?}");
            assert_eq!(o.samples, vec![0], "{what}: received samples of the run");
            assert_eq!(o.peers, 0, "{what}: joined as a peer");
        }
        eprintln!(
            "secure: {rounds} rounds equal the simulator; agent 1 got {} of its own rewards and 0 of agent 0's; {} forged messages dropped",
            seen.samples[1], seen.forged
        );
    }
}

/// Agents wired to the plant only: each sees no other agent, so nobody is waited for and
/// the run goes fast with consensus silently off. Each agent must name the others
/// unreachable (one warning), and the plant must say no gossip edge is heard. How soon
/// (within one lease of the first silent round, well inside two) is asserted on simulated
/// time in agent-daemon's core tests; here the wall time is printed.
#[test]
fn agents_that_reach_only_the_plant_report_their_neighbours_unreachable() {
    let spec = ClusterSpec {
        n: 4,
        topology: TopologySpec::Full,
        plant_only: true,
        start_timeout_ms: 2000,
        ..ClusterSpec::default()
    };
    let mut c = spec.start();
    c.wait_round(1, Duration::from_secs(60));
    let started = Instant::now();
    for i in 0..4 {
        let others: Vec<u64> = (0..4).filter(|&j| j != i).map(|j| j as u64).collect();
        let st = wait_for(
            "agent reports its neighbours unreachable",
            Duration::from_secs(60),
            || {
                c.agent_state(i).filter(|s| {
                    s["unreachable"].as_array().is_some_and(|u| {
                        u.iter()
                            .filter_map(Value::as_u64)
                            .eq(others.iter().copied())
                    })
                })
            },
        );
        assert_eq!(
            st["peers_alive"],
            serde_json::json!([i]),
            "agent {i} sees nobody"
        );
        assert_eq!(st["counters"]["gossip_received"], 0);
        let metrics = http_get(c.agent_http[i], "/metrics").unwrap();
        assert!(
            metrics.contains(&format!(
                "netmarl_agent_unreachable_neighbours{{agent=\"{i}\"}} 3"
            )),
            "{metrics}"
        );
    }
    eprintln!(
        "every agent reported its 3 neighbours unreachable {:.2} s after round 1 (lease 1 s)",
        started.elapsed().as_secs_f64()
    );
    let pst = wait_for(
        "the plant's view of the edges",
        Duration::from_secs(30),
        || {
            c.plant_state()
                .filter(|s| s["edges_intended"].as_u64() == Some(12))
        },
    );
    assert_eq!(pst["edges_heard"], 0, "{pst}");
    wait_for("the plant's warning", Duration::from_secs(30), || {
        let log = std::fs::read_to_string(c.dir.join("plant.log")).ok()?;
        log.contains("none hears a neighbour").then_some(())
    });
    for (i, a) in c.agents.iter_mut().enumerate() {
        assert!(a.terminate().unwrap().success(), "agent {i} stops cleanly");
        let log = std::fs::read_to_string(c.dir.join(format!("agent{i}.log"))).unwrap();
        let warned: Vec<&str> = log.lines().filter(|l| l.contains("unreachable:")).collect();
        assert_eq!(warned.len(), 1, "one warning per agent: {warned:?}");
        assert!(warned[0].contains("WARN"), "{}", warned[0]);
    }
}

/// Agents that dial only the plant (gossip discovery): agent 2 stopped and started again
/// listening on another port is found again by the others with no change to their
/// configuration, and the edges to it carry gossip both ways.
#[test]
fn an_agent_restarted_on_another_port_is_rediscovered() {
    let spec = ClusterSpec {
        n: 4,
        topology: TopologySpec::Full,
        plant_only: true,
        discovery: "gossip",
        gossip_deadline_ms: 300,
        action_deadline_ms: 800,
        ..ClusterSpec::default()
    };
    let mut c = spec.start();
    c.wait_round(100, Duration::from_secs(120));
    assert!(c.agents[2].terminate().unwrap().success());
    let old = {
        let args = &mut c.agents[2].args;
        let at = args.iter().position(|a| a == "--listen").unwrap() + 1;
        let port = free_ports(&[[127, 0, 0, 1]], 1);
        std::mem::replace(&mut args[at], format!("tcp/127.0.0.1:{port}"))
    };
    let new = c.agents[2].args.clone();
    c.agents[2].spawn();
    let mixed = |c: &Cluster, i: usize| {
        c.agent_state(i)
            .and_then(|s| s["mixed_from"]["2"].as_u64())
            .unwrap_or(0)
    };
    let before: Vec<u64> = [0, 1, 3].iter().map(|&i| mixed(&c, i)).collect();
    wait_for(
        "agent 2 mixing all three again",
        Duration::from_secs(60),
        || {
            let st = c.agent_state(2)?;
            (st["neighbours"] == serde_json::json!([0, 1, 3])).then_some(())
        },
    );
    wait_for(
        "the others mixing agent 2 again",
        Duration::from_secs(60),
        || {
            let now: Vec<u64> = [0, 1, 3].iter().map(|&i| mixed(&c, i)).collect();
            now.iter().zip(&before).all(|(a, b)| a > b).then_some(())
        },
    );
    let listen = new.iter().position(|a| a == "--listen").unwrap() + 1;
    eprintln!(
        "agent 2 moved from {old} to {} and was found again by 0, 1 and 3",
        new[listen]
    );
    for (i, a) in c.agents.iter_mut().enumerate() {
        assert!(a.terminate().unwrap().success(), "agent {i} stops cleanly");
        // Its final state (stdout's last line): the checkpoint written on the way out is
        // the newest on disk.
        let out = std::fs::read_to_string(&a.out).unwrap();
        let last: Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
        assert!(last["checkpoint_round"].is_u64(), "agent {i}: {last}");
        assert_eq!(
            last["checkpoint_on_disk"], last["checkpoint_round"],
            "agent {i}"
        );
    }
}

/// Agents that dial only the plant meet each other by gossip. A cut of the pair 0-1 (what
/// each sends to the other's listener dropped; the plant and agent 2 untouched) is seen by
/// both, the pair stays apart while the cut lasts and the third pairs keep exchanging,
/// and after the heal the two meet again with no configuration change: the side that
/// dialed dials again ([`runtime::redial`]), which zenoh 1.10's gossip never does for a
/// peer it already knows.
#[test]
fn a_pair_cut_under_gossip_discovery_meets_again_after_the_heal() {
    if let Some(why) = iptables_unavailable() {
        eprintln!("skipped: {why}");
        return;
    }
    let spec = ClusterSpec {
        n: 3,
        topology: TopologySpec::Full,
        plant_only: true,
        discovery: "gossip",
        agent_uids: true,
        gossip_deadline_ms: 300,
        action_deadline_ms: 800,
        ..ClusterSpec::default()
    };
    let c = spec.start();
    c.wait_round(300, Duration::from_secs(120));
    let all_pairs = |c: &Cluster| (0..3).all(|i| (0..3).all(|j| i == j || sees(c, i, j)));
    wait_for("every pair to meet", Duration::from_secs(60), || {
        all_pairs(&c).then_some(())
    });
    let port = |i: usize| {
        let ep = listen_endpoint(&c.agents[i]);
        ep.rsplit(':').next().unwrap().to_owned()
    };
    let drop_to = |from: usize, to: usize| {
        let uid = (AGENT_UID + from as u32).to_string();
        let port = port(to);
        rule(&[
            "-p",
            "tcp",
            "-m",
            "owner",
            "--uid-owner",
            &uid,
            "--dport",
            &port,
            "-j",
            "DROP",
        ])
    };
    let third = ThirdPairs::read_before(&c);
    let round_at_cut = c.plant_round();
    let mut cut = Chains::new();
    cut.add("G", "OUTPUT", &[drop_to(0, 1), drop_to(1, 0)]);
    let detection = pair_gone(&c);
    std::thread::sleep(Duration::from_secs(3));
    assert!(
        !sees(&c, 0, 1) && !sees(&c, 1, 0),
        "the cut holds: dialing again does not get through it"
    );
    assert!(sees(&c, 2, 0) && sees(&c, 2, 1) && sees(&c, 0, 2) && sees(&c, 1, 2));
    // The chaos suite's bound (third pairs exchange in >= 99 % of the rounds of a cut):
    // on gossip, 2 of 7 runs lost more than the reads' lag (one of them: agent 2 went
    // without agent 0's gossip in 3 of 3,813 rounds around the cut); 0.01 of 3,813 is 38.
    ThirdPairs::read(&c).assert_kept_since(&third, 0.01);
    let round_before_heal = c.plant_round();
    assert!(
        round_before_heal > round_at_cut + 10,
        "the run kept advancing: {round_at_cut} -> {round_before_heal}"
    );
    drop(cut);
    let back = pair_back(&c);
    eprintln!(
        "gossip pair 0-1 cut at round {round_at_cut}: gone for both in {:.2} s, the run advanced {} rounds during the cut, the pair met again {:.2} s after the heal",
        detection.as_secs_f64(),
        round_before_heal - round_at_cut,
        back.as_secs_f64()
    );
}

/// The kinds of node (`peer`, `router`) at the other end of router `k`'s sessions, sorted.
fn router_sessions(c: &Cluster, k: usize) -> Vec<String> {
    let Some(st) = state(c.router_http[k]) else {
        return vec!["(no /state)".into()];
    };
    let mut kinds: Vec<String> = st["sessions"]
        .as_object()
        .expect("sessions")
        .values()
        .map(|v| v["whatami"].as_str().unwrap_or("?").to_owned())
        .collect();
    kinds.sort();
    kinds
}

/// Two sites, one `netmarl router` each, the second router dialing the first. The plant
/// and each site's agents dial only their site's router and find their site's peers by
/// gossip; everything between site 0 (the plant, agents 0 and 1) and site 1 (agents 2 and
/// 3) crosses both routers (the next test shows there is no other path: with router 1
/// down, agents 2 and 3 see no agent of site 0). The run equals
/// the simulator bit for bit, which it does only if every intended edge delivered every
/// round: a relayed message is heard like a direct one.
#[test]
fn a_run_across_two_sites_relayed_by_their_routers_equals_the_simulator() {
    let rounds = 600;
    let spec = ClusterSpec {
        n: 4,
        rounds: Some(rounds),
        lease_ms: 5000,
        sites: 2,
        discovery: "gossip",
        ..ClusterSpec::default()
    };
    let mut c = spec.start();
    c.wait_round(20, Duration::from_secs(120));
    // Site 0's router: the plant, agents 0 and 1, and the other router; site 1's: agents
    // 2 and 3 and the first router.
    for (k, want) in [
        (0, vec!["peer", "peer", "peer", "router"]),
        (1, vec!["peer", "peer", "router"]),
    ] {
        wait_or(
            &format!("router {k}'s sessions {want:?}"),
            Duration::from_secs(30),
            || (router_sessions(&c, k) == want).then_some(()),
            || format!("{:?}; logs:\n{}", router_sessions(&c, k), c.logs()),
        );
    }
    let metrics = http_get(c.router_http[1], "/metrics").expect("router /metrics");
    for line in [
        "netmarl_router_sessions{kind=\"router\"} 1",
        "netmarl_router_sessions{kind=\"peer\"} 2",
    ] {
        assert!(metrics.contains(line), "{line} not in\n{metrics}");
    }
    assert!(
        http_get(c.router_http[0], "/healthz").is_some_and(|b| b.contains("ok")),
        "router /healthz"
    );
    c.finish_equal_to_simulator(&spec);
    for (k, r) in c.routers.iter_mut().enumerate() {
        let status = r.terminate().expect("router running");
        assert!(status.success(), "router {k} on SIGTERM: {status}");
        let text = std::fs::read_to_string(&r.out).unwrap();
        let last: Value = serde_json::from_str(text.lines().last().expect("a final line")).unwrap();
        assert!(last["sessions_opened"].as_u64().unwrap() >= 3, "{last}");
    }
    eprintln!(
        "two sites, every cross-site message relayed by both routers: 4 agents x {rounds} rounds equal the simulator bit for bit"
    );
}

/// A site's router killed with -9 mid-run, then restarted on its endpoint: the site behind
/// it drops out (the plant runs on with the other site's agents), then rejoins with no
/// configuration change (the agents' and the routers' dial retries) and learns again.
#[test]
fn a_site_router_killed_and_restarted_cuts_its_site_off_then_lets_it_back_in() {
    let spec = ClusterSpec {
        n: 4,
        sites: 2,
        discovery: "gossip",
        gossip_deadline_ms: 2000,
        action_deadline_ms: 3000,
        ..ClusterSpec::default()
    };
    let mut c = spec.start();
    c.wait_round(30, Duration::from_secs(120));
    // Reads that must answer (a missed read is a failure to say so, never a 0).
    let read =
        |addr: SocketAddr, what: &str| wait_for(what, Duration::from_secs(10), || state(addr));
    let steps = |c: &Cluster, i: usize| {
        read(c.agent_http[i], &format!("agent {i}'s /state"))["steps"]
            .as_u64()
            .expect("steps")
    };
    let ids = |v: &Value, key: &str| -> Vec<u64> {
        v[key]
            .as_array()
            .expect(key)
            .iter()
            .filter_map(Value::as_u64)
            .collect()
    };
    let alive = |c: &Cluster| ids(&read(c.plant_http, "the plant's /state"), "alive");
    wait_for(
        "every agent alive at the plant",
        Duration::from_secs(30),
        || (alive(&c) == [0, 1, 2, 3]).then_some(()),
    );
    c.routers[1].kill9();
    let cut = Instant::now();
    wait_for(
        "the plant to see site 1 gone",
        Duration::from_secs(30),
        || (alive(&c) == [0, 1]).then_some(()),
    );
    let detected = cut.elapsed();
    let round = read(c.plant_http, "the plant's /state")["round"]
        .as_u64()
        .expect("round");
    let behind = [steps(&c, 2), steps(&c, 3)];
    c.wait_round(round + 50, Duration::from_secs(60));
    for (k, i) in [2, 3].into_iter().enumerate() {
        let now = steps(&c, i);
        assert!(
            now <= behind[k] + 1,
            "agent {i} learned without a path to the plant: {} -> {now}",
            behind[k]
        );
        // Site 1 has no path to site 0 but its router: no direct session crosses sites.
        let seen = ids(
            &read(c.agent_http[i], "a site-1 agent's /state"),
            "peers_alive",
        );
        assert!(
            !seen.contains(&0) && !seen.contains(&1),
            "agent {i} still sees site 0 with its router down: {seen:?}"
        );
    }
    c.routers[1].spawn();
    let restarted = Instant::now();
    wait_for("site 1 back and learning", Duration::from_secs(60), || {
        (alive(&c) == [0, 1, 2, 3]
            && steps(&c, 2) > behind[0] + 20
            && steps(&c, 3) > behind[1] + 20)
            .then_some(())
    });
    eprintln!(
        "router of site 1 killed: the plant saw its agents gone after {:.2} s and ran 50 rounds without them; restarted: both back and 20 steps further after {:.2} s",
        detected.as_secs_f64(),
        restarted.elapsed().as_secs_f64()
    );
}
