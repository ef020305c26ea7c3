//! `netmarl keys`: a fresh key set for one run (protocol::secure has the layout).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::Args;
use protocol::secure::{KeyOptions, Role, generate};

/// `netmarl keys`.
#[derive(Debug, Args)]
pub struct KeysArgs {
    /// Number of agents of the run.
    #[arg(long)]
    agents: usize,
    /// Directory to write the key set into (created).
    #[arg(long)]
    out: PathBuf,
    /// Run id: the ACL covers `netmarl/<run>/**` only.
    #[arg(long, default_value = "default", env = "NETMARL_RUN")]
    run: String,
    /// Where the processes will see the directory (e.g. a container mount, `/keys`);
    /// default: --out made absolute.
    #[arg(long)]
    mount: Option<PathBuf>,
    /// Certificate validity, days.
    #[arg(long, default_value_t = 365)]
    valid_days: u32,
    /// Replace an existing key set in --out (every file of the previous set is removed).
    #[arg(long)]
    force: bool,
}

/// Writes the key set and says how to use it.
pub fn run(args: KeysArgs) -> Result<ExitCode> {
    let m = generate(&KeyOptions {
        run: args.run,
        agents: args.agents,
        out: args.out.clone(),
        mount: args.mount,
        valid_days: args.valid_days,
        force: args.force,
    })?;
    println!(
        "netmarl keys: run `{}`, {} agents, {} roles, valid {} days, in {}",
        m.run,
        m.agents,
        m.roles.len(),
        args.valid_days,
        args.out.display()
    );
    println!(
        "  CA: {}  (its private key was not kept: regenerate the set to add a role)",
        args.out.join(protocol::secure::CA_FILE).display()
    );
    println!(
        "  per role: <role>.cert.pem, <role>.key.pem (0600), <role>.dict (0600), <role>.json5 (0600); give each process its own files, ca.cert.pem, keys.json and http.sha256, nothing else"
    );
    println!(
        "  HTTP reader token: {} (0600): every role started on its config here requires it on /state, /metrics and the dashboard (`Authorization: Bearer <token>`; Prometheus: `authorization: {{credentials_file: …}}`); roles hold only its SHA-256 ({})",
        args.out.join(protocol::secure::HTTP_TOKEN_FILE).display(),
        protocol::secure::HTTP_DIGEST_FILE
    );
    let plant = Role::Plant.config_file(&m.mount);
    let agent = Role::Agent(0).config_file(&m.mount);
    println!(
        "  start each process with its config and quic/ endpoints, e.g.\n    netmarl plant --run {} --n {} --zenoh-config {} --listen quic/0.0.0.0:7447 --discovery off\n    netmarl agent --run {} --id 0 --zenoh-config {} --listen quic/0.0.0.0:7448 --discovery off --connect quic/<plant>:7447 --connect quic/<agent-1>:7448 …\n  explicit wiring (discovery has not been tried with the ACL yet): each agent dials the plant and every agent with a higher id (peers do not relay: agents without a session between them never hear each other)",
        m.run,
        m.agents,
        plant.display(),
        m.run,
        agent.display()
    );
    Ok(ExitCode::SUCCESS)
}
