//! The embedded run (`netmarl up`'s default mode) against marl-core's simulator: every
//! role a task of this process, each agent's θ, w and μ compared bit for bit. One shared
//! session, per-role sessions on gossip discovery (`up`'s default) and the secure per-role
//! stack (QUIC, mutual TLS, ACL) must not change a bit.
//!
//! Every run is under a timeout; nothing asserts on speed.

use std::path::Path;
use std::time::Duration;

use netmarl::args::SpecArgs;
use netmarl::up::{EmbeddedRun, Layout, Sessions, run_embedded};
use protocol::AgentView;

const ROUNDS: u64 = 300;
const N: usize = 4;
/// A bound on one embedded run of `ROUNDS` rounds (a loaded CI machine included).
const RUN_TIMEOUT: Duration = Duration::from_secs(180);

/// Runs `ROUNDS` rounds embedded and returns every agent's final state.
async fn embedded_run(run: &str, sessions: Sessions, layout: Layout, dir: &Path) -> Vec<AgentView> {
    let spec = SpecArgs::from_flags([
        "--run",
        run,
        "--n",
        &N.to_string(),
        "--topology",
        "full",
        "--deadlines",
        "fixed",
    ])
    .unwrap()
    .spec()
    .unwrap();
    let run = EmbeddedRun {
        spec,
        sessions,
        layout,
        data_dir: dir.to_owned(),
        fresh: false,
        rounds: Some(ROUNDS),
        http: false,
        dashboard: None,
    };
    let outcome = tokio::time::timeout(RUN_TIMEOUT, run_embedded(run, std::future::pending()))
        .await
        .expect("the embedded run ends within its timeout");
    let plant = outcome.plant.unwrap();
    assert_eq!(plant.rounds_run, ROUNDS);
    assert_eq!(
        plant.missing_actions, 0,
        "a fault-free run misses no action"
    );
    outcome.agents.into_iter().map(|v| v.unwrap()).collect()
}

fn bits(xs: impl IntoIterator<Item = f64>) -> Vec<u64> {
    xs.into_iter().map(f64::to_bits).collect()
}

/// Steps the simulator and compares each agent when the simulator's copy has made as
/// many learning steps as the networked one (its last round may be cut by the stop).
fn assert_equals_simulator(run: &str, views: &[AgentView]) {
    let spec = SpecArgs::from_flags([
        "--run",
        run,
        "--n",
        &N.to_string(),
        "--topology",
        "full",
        "--deadlines",
        "fixed",
    ])
    .unwrap()
    .spec()
    .unwrap();
    let mut sim = marl_core::NetworkedSim::new(marl_core::Model::new(spec.config).unwrap());
    let mut checked = [false; N];
    for _ in 0..ROUNDS {
        sim.step().unwrap();
        for (i, agent) in sim.agents().iter().enumerate() {
            if agent.steps() == views[i].steps && !checked[i] {
                assert_eq!(
                    bits(views[i].theta.iter().copied()),
                    bits(agent.theta().iter().copied()),
                    "agent {i} theta"
                );
                assert_eq!(
                    bits(views[i].w.iter().copied()),
                    bits(agent.w().iter().copied()),
                    "agent {i} w"
                );
                assert_eq!(views[i].mu.to_bits(), agent.mu().to_bits(), "agent {i} mu");
                checked[i] = true;
            }
        }
    }
    let steps: Vec<u64> = views.iter().map(|v| v.steps).collect();
    assert!(steps.iter().all(|&s| s >= ROUNDS - 10), "steps {steps:?}");
    assert_eq!(checked, [true; N], "every agent compared; steps {steps:?}");
}

/// One shared session must not change a single bit: the embedded run with every role on
/// one session ends where the simulator does, agent by agent.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_shared_session_run_equals_the_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let views = embedded_run("shared", Sessions::Shared, Layout::shared(N), dir.path()).await;
    assert_equals_simulator("shared", &views);
}

/// `up`'s default wiring: per-role sessions over TCP loopback where every agent dials the
/// plant only and finds the others by gossip discovery still run the exact algorithm
/// (each agent waits for its intended neighbours before round 0, so no round lacks one).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_per_role_run_on_gossip_discovery_equals_the_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let base = free_udp_block(N as u16 + 1);
    let layout = Layout::loopback(N, base, 1)
        .unwrap()
        .discovery(protocol::net::Discovery::Gossip);
    assert_eq!(
        layout.agent_net(0).connect,
        vec![layout.plant_listen.clone()]
    );
    let views = embedded_run("gossip", Sessions::PerRole, layout, dir.path()).await;
    assert_equals_simulator("gossip", &views);
}

/// `up --secure`'s wiring: per-role sessions over mutual TLS with user/password and the
/// default-deny ACL still run the exact algorithm (nothing the run needs is denied).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_secure_per_role_run_equals_the_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys");
    protocol::secure::generate(&protocol::secure::KeyOptions {
        run: "sec".into(),
        agents: N,
        out: keys.clone(),
        mount: None,
        valid_days: 1,
        force: false,
    })
    .unwrap();
    let base = free_udp_block(N as u16 + 1);
    let layout = Layout::loopback(N, base, 1).unwrap().secure(keys);
    assert!(
        layout.plant_listen.starts_with("quic/"),
        "{}",
        layout.plant_listen
    );
    let views = embedded_run("sec", Sessions::PerRole, layout, dir.path()).await;
    assert_equals_simulator("sec", &views);
}

/// `count` consecutive UDP ports free on 127.0.0.1 (QUIC endpoints), checked by binding,
/// below Linux's ephemeral range (the run's own outgoing sockets could take one there).
fn free_udp_block(count: u16) -> u16 {
    let offset = std::process::id() % 12_000;
    (0..500u32)
        .map(|k| (20_000 + (offset + k * 97) % 12_000) as u16)
        .find(|&b| (0..count).all(|i| std::net::UdpSocket::bind(("127.0.0.1", b + i)).is_ok()))
        .expect("a free block of UDP ports")
}
