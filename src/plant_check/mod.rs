//! `netmarl plant-check --connect <locator>`: probe agents against any plant (the Rust
//! one, examples/plant-python, your own) checking every message it sends against the
//! plant protocol (docs/PLANT-PROTOCOL.md), and how it treats a missing, an
//! out-of-window and a malformed action. Prints a pass/fail table; exits 1 on a failure.
//!
//! The probes are N fake agents on one zenoh session (one each, with agent i's
//! credentials, under `--keys`): they fetch and validate the run spec, declare every agent's liveliness and readiness tokens (so the plant starts),
//! then answer each Prompt and Step with actions from a fixed script
//! ([`check::script`]). What the plant sends is decoded with the agents' own decoders and
//! fed to [`check::Checker`]. Check a plant that no real agent is driving: the probes take
//! every agent id.

pub mod check;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use protocol::{ActionMsg, Keys, PROTOCOL_VERSION, PlantMsg, RunSpec, zenoh};
use tokio::sync::mpsc;

use crate::args::NetArgs;
use check::{Checker, SCRIPT_ROUNDS, Send, Verdict};

/// `netmarl plant-check`.
#[derive(Debug, Args)]
pub struct PlantCheckArgs {
    /// Run id of the plant to check.
    #[arg(long, default_value = "default", env = "NETMARL_RUN")]
    run: String,
    #[command(flatten)]
    net: NetArgs,
    /// A run's key set (`netmarl keys`): probe i then has a session of its own with agent
    /// i's credentials (`<dir>/agent-<i>.json5`), and the check also verifies that each
    /// probe receives its own reward only (the run's ACL at work).
    #[arg(long)]
    keys: Option<PathBuf>,
    /// How long to wait for the plant's run spec, seconds.
    #[arg(long, default_value_t = 30)]
    spec_timeout_s: u64,
    /// Also write the verdicts as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// What the subscribers hand the check loop.
enum Event {
    Plant(Duration, Result<PlantMsg, protocol::Reject>),
    /// A reward on `reward/<key>`, and the probe whose own session received it (secure
    /// probes; `None`: the one shared session).
    Reward {
        probe: Option<usize>,
        key: usize,
        msg: Result<protocol::RewardMsg, protocol::Reject>,
    },
}

/// Feeds a reward to the checker.
fn on_reward(checker: &mut Checker, probe: Option<usize>, key: usize, msg: RewardResult) {
    match probe {
        Some(p) => checker.reward_to(p, key, msg),
        None => checker.reward(key, msg),
    }
}

type RewardResult = Result<protocol::RewardMsg, protocol::Reject>;

/// Opens a probe's session: agent `probe`'s credentials with `--keys`, else the flags'.
async fn open(args: &PlantCheckArgs, probe: usize) -> Result<zenoh::Session> {
    let mut opts = args.net.options();
    if let Some(dir) = &args.keys {
        opts.config_file = Some(protocol::secure::Role::Agent(probe).config_file(dir));
    }
    zenoh::open(protocol::zenoh_config(&opts)?)
        .await
        .map_err(|e| anyhow::anyhow!("cannot open the zenoh session of probe {probe}: {e}"))
}

/// Runs the check and prints the table.
pub fn run(args: PlantCheckArgs) -> Result<ExitCode> {
    let rt = crate::roles::runtime()?;
    let verdicts = rt.block_on(check_plant(&args))?;
    print_table(&verdicts);
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_vec_pretty(&verdicts)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    let failed = verdicts.iter().filter(|v| !v.pass).count();
    let skipped = verdicts.iter().filter(|v| v.skipped).count();
    if failed == 0 {
        println!(
            "plant-check: PASS ({} checks, {skipped} skipped)",
            verdicts.len() - skipped
        );
        Ok(ExitCode::SUCCESS)
    } else {
        println!("plant-check: FAIL ({failed} of {} checks)", verdicts.len());
        Ok(ExitCode::FAILURE)
    }
}

fn print_table(verdicts: &[Verdict]) {
    println!("| check | result | detail |");
    println!("|---|---|---|");
    for v in verdicts {
        let result = match (v.skipped, v.pass) {
            (true, _) => "SKIP",
            (false, true) => "PASS",
            (false, false) => "FAIL",
        };
        println!("| {} | {result} | {} |", v.check, v.detail);
    }
}

async fn check_plant(args: &PlantCheckArgs) -> Result<Vec<Verdict>> {
    let keys = Keys::new(&args.run)?;
    let opts = args.net.options();
    if opts.connect.is_empty() && opts.listen.is_empty() {
        bail!("give the plant's locator: --connect tcp/HOST:PORT");
    }
    let session = open(args, 0).await?;
    let timeout = Duration::from_secs(args.spec_timeout_s);
    let spec = match protocol::fetch_spec(&session, &keys, timeout).await {
        Ok(spec) => spec,
        Err(e) => {
            let _ = session.close().await;
            return Ok(vec![Verdict {
                check: "spec",
                pass: false,
                skipped: false,
                detail: format!("{e:#}"),
            }]);
        }
    };
    let spec_verdict = Verdict {
        check: "spec",
        pass: true,
        skipped: false,
        detail: format!(
            "protocol version {}, run {:?}, N = {}, {} rounds, action deadline {} ms",
            spec.v,
            spec.run,
            spec.config.n,
            if spec.timing.period_ms > 0 {
                format!("clock {} ms", spec.timing.period_ms)
            } else {
                "barrier".into()
            },
            spec.timing.action_deadline_ms
        ),
    };
    let mut sessions = vec![session];
    if args.keys.is_some() {
        for i in 1..spec.config.n {
            match open(args, i).await {
                Ok(s) => sessions.push(s),
                Err(e) => {
                    close_all(sessions).await;
                    return Err(e);
                }
            }
        }
    }
    let probed = probe(&sessions, &keys, &spec).await;
    close_all(sessions).await;
    let mut verdicts = vec![spec_verdict];
    verdicts.extend(probed?);
    Ok(verdicts)
}

async fn close_all(sessions: Vec<zenoh::Session>) {
    for s in sessions {
        let _ = s.close().await;
    }
}

/// The probes' run: tokens, subscribers, the script; the checker's verdicts. One
/// session for every probe, or (secure probes) one each: probe i's on `sessions[i]`.
async fn probe(sessions: &[zenoh::Session], keys: &Keys, spec: &RunSpec) -> Result<Vec<Verdict>> {
    let n = spec.config.n;
    let secure = sessions.len() > 1;
    let of = |i: usize| if secure { &sessions[i] } else { &sessions[0] };
    let (tx, mut rx) = mpsc::unbounded_channel();
    let started = Instant::now();
    let _subs = subscribe(sessions, keys, n, tx, started).await?;
    let mut tokens = Vec::new();
    for i in 0..n {
        for key in [keys.alive_agent(i), keys.ready_agent(i)] {
            tokens.push(
                of(i)
                    .liveliness()
                    .declare_token(key)
                    .await
                    .map_err(|e| anyhow::anyhow!("cannot declare a probe's token: {e}"))?,
            );
        }
    }
    let mut checker = Checker::new(spec);
    if secure {
        checker.set_secure();
    }
    let t = &spec.timing;
    let first_wait = Duration::from_millis(t.start_timeout_ms) + Duration::from_secs(10);
    let round_wait =
        Duration::from_millis(t.action_deadline_ms.max(t.period_ms)) * 3 + Duration::from_secs(5);
    // However the plant behaves (Steps lost, out of order, or never in order again), the
    // check ends: by this deadline, or when the plant falls silent for `round_wait`.
    let give_up = tokio::time::Instant::now() + first_wait + round_wait * SCRIPT_ROUNDS as u32;
    let mut wait = first_wait;
    while checker.steps() < SCRIPT_ROUNDS as usize {
        let until = (tokio::time::Instant::now() + wait).min(give_up);
        let Ok(Some(ev)) = tokio::time::timeout_at(until, rx.recv()).await else {
            break;
        };
        wait = round_wait;
        match ev {
            Event::Reward { probe, key, msg } => on_reward(&mut checker, probe, key, msg),
            Event::Plant(_, Err(r)) => checker.undecodable("plant", r),
            Event::Plant(at, Ok(msg)) => {
                if let Some(round) = checker.plant(at, &msg)
                    && checker.answered() < SCRIPT_ROUNDS
                {
                    let sends = check::script(n, checker.answered(), round);
                    checker.sent(round, started.elapsed(), &sends);
                    for s in &sends {
                        publish(of(s.key_agent()), keys, s).await?;
                    }
                }
            }
        }
    }
    // The last rounds' rewards may trail their Step.
    let until = Instant::now() + Duration::from_secs(1);
    while let Ok(Some(ev)) = tokio::time::timeout_at(until.into(), rx.recv()).await {
        if let Event::Reward { probe, key, msg } = ev {
            on_reward(&mut checker, probe, key, msg);
        }
    }
    drop(tokens);
    Ok(checker.verdicts())
}

/// The plant's messages on the first session; rewards on every probe's session.
async fn subscribe(
    sessions: &[zenoh::Session],
    keys: &Keys,
    n: usize,
    tx: mpsc::UnboundedSender<Event>,
    started: Instant,
) -> Result<Vec<zenoh::pubsub::Subscriber<()>>> {
    let zerr = |e: zenoh::Error| anyhow::anyhow!("cannot subscribe: {e}");
    let ptx = tx.clone();
    let plant = sessions[0]
        .declare_subscriber(keys.plant())
        .callback(move |sample| {
            let msg = protocol::decode_plant(&sample.payload().to_bytes(), n);
            let _ = ptx.send(Event::Plant(started.elapsed(), msg));
        })
        .await
        .map_err(zerr)?;
    let mut subs = vec![plant];
    let secure = sessions.len() > 1;
    for (p, session) in sessions.iter().enumerate() {
        let (k, tx) = (keys.clone(), tx.clone());
        let probe = secure.then_some(p);
        subs.push(
            session
                .declare_subscriber(format!("{}/reward/*", keys.prefix()))
                .callback(move |sample| {
                    let Some(key) = k.parse_agent("reward", sample.key_expr().as_str()) else {
                        return;
                    };
                    let msg = protocol::decode_reward(&sample.payload().to_bytes(), key, key);
                    let _ = tx.send(Event::Reward { probe, key, msg });
                })
                .await
                .map_err(zerr)?,
        );
    }
    Ok(subs)
}

/// Sends one scripted message.
async fn publish(session: &zenoh::Session, keys: &Keys, s: &Send) -> Result<()> {
    let action = |agent, round, a, eta| {
        protocol::encode_round(&ActionMsg {
            v: PROTOCOL_VERSION,
            round,
            agent,
            a,
            eta,
            degree: 0,
            heard: 0,
        })
    };
    let (key, bytes) = match *s {
        Send::Action {
            agent,
            round,
            a,
            eta,
        } => (agent, action(agent, round, a, eta)),
        Send::Garbage { agent } => (agent, b"\xff\xff\xff not an action".to_vec()),
        Send::NonFinite { agent, round } => (agent, action(agent, round, f64::NAN, 0.0)),
        Send::WrongSender {
            key_agent,
            claims,
            round,
        } => {
            let (a, eta) = check::probe_action(claims, round);
            (key_agent, action(claims, round, a + 0.5, eta))
        }
    };
    session
        .put(keys.action(key), bytes)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .map_err(|e| anyhow::anyhow!("cannot publish a probe action: {e}"))
}
