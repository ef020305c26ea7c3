//! `netmarl up --processes`: every role as its own OS process of this binary, supervised
//! until the plant ends or a shutdown signal, then stopped in order (plant first, so
//! its last state is printed, then every agent and the dashboard).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};

use anyhow::{Context, Result};
use protocol::RunSpec;
use protocol::secure::Role;

use super::layout::Layout;
use super::{UpArgs, print_summary};
use crate::roles::{runtime, shutdown_signal};

/// Starts every role, waits for the plant, stops the rest.
pub fn up_processes(
    args: &UpArgs,
    spec: &RunSpec,
    l: &Layout,
    dashboard: Option<Option<PathBuf>>,
) -> Result<ExitCode> {
    let exe = std::env::current_exe().context("cannot find the netmarl binary")?;
    let mut children = Vec::new();
    let mut commands: Vec<(String, Command)> = (0..spec.config.n)
        .map(|i| (format!("agent {i}"), agent_command(&exe, args, spec, l, i)))
        .collect();
    if let Some(token_file) = dashboard {
        let c = dashboard_command(&exe, args, spec, l, token_file.as_deref());
        commands.push(("the dashboard".into(), c));
    }
    commands.push(("the plant".into(), plant_command(&exe, args, l)));
    for (what, mut c) in commands {
        match c.spawn() {
            Ok(child) => children.push(child),
            Err(e) => {
                // Leave no role of a half-started run behind.
                stop_all(children);
                return Err(e).with_context(|| format!("cannot start {what}"));
            }
        }
    }
    let plant = children.pop().expect("the plant was started last");
    match wait_plant(plant)? {
        Some(view) => print_summary(&view),
        None => eprintln!("error: the plant ended without a final state (see its log above)"),
    }
    Ok(if stop_all(children) {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// `netmarl plant` with `up`'s spec flags; its stdout (the final state) is read by `up`.
fn plant_command(exe: &Path, args: &UpArgs, l: &Layout) -> Command {
    let mut c = Command::new(exe);
    c.arg("plant").args(args.spec.to_args());
    c.args(["--listen", &l.plant_listen])
        .args(["--http", &l.plant_http.to_string()])
        .arg("--data-dir")
        .arg(&args.data_dir);
    if let Some(r) = args.rounds {
        c.args(["--rounds", &r.to_string()]);
    }
    if args.fresh {
        c.arg("--fresh");
    }
    if let Some(f) = l.config(Role::Plant) {
        c.arg("--zenoh-config").arg(f);
    }
    c.args(l.mode_flags());
    c.stdout(Stdio::piped());
    c
}

/// `netmarl agent --id i`, dialing the plant (and every agent j > i with discovery off).
fn agent_command(exe: &Path, args: &UpArgs, spec: &RunSpec, l: &Layout, i: usize) -> Command {
    let mut c = Command::new(exe);
    c.args(["agent", "--id", &i.to_string(), "--run", &spec.run])
        .args(["--listen", &l.agent_listen[i]])
        .args(["--http", &l.agent_http[i].to_string()]);
    for e in &l.agent_connect[i] {
        c.args(["--connect", e]);
    }
    if let Some(f) = l.config(Role::Agent(i)) {
        c.arg("--zenoh-config").arg(f);
    }
    c.args(l.mode_flags());
    if args.fresh {
        c.arg("--fresh");
    }
    c.arg("--data-dir")
        .arg(&args.data_dir)
        .stdout(Stdio::null());
    c
}

/// `netmarl dashboard` dialing the plant (and every agent with discovery off).
fn dashboard_command(
    exe: &Path,
    args: &UpArgs,
    spec: &RunSpec,
    l: &Layout,
    token_file: Option<&Path>,
) -> Command {
    let mut c = Command::new(exe);
    c.args(["dashboard", "--run", &spec.run])
        .args(["--http", &args.dashboard.to_string()]);
    for e in l.dashboard_net().connect {
        c.args(["--connect", &e]);
    }
    if let Some(f) = l.config(Role::Dashboard) {
        c.arg("--zenoh-config").arg(f);
    }
    c.args(l.mode_flags());
    c.arg("--db").arg(super::dashboard_db(args));
    if args.fresh {
        c.arg("--fresh");
    }
    if let Some(f) = token_file {
        c.arg("--token-file").arg(f);
    }
    c.stdout(Stdio::null());
    c
}

/// Waits for the plant to end, or stops it on a shutdown signal; its last stdout line
/// is its final state.
fn wait_plant(plant: Child) -> Result<Option<env_sim::PlantView>> {
    let pid = plant.id();
    let out = runtime()?.block_on(async {
        let mut waited = tokio::task::spawn_blocking(move || plant.wait_with_output());
        tokio::select! {
            r = &mut waited => r,
            () = shutdown_signal() => {
                eprintln!("stopping: SIGTERM to every process");
                terminate(pid);
                waited.await
            }
        }
    });
    Ok(out.ok().and_then(|o| o.ok()).and_then(|o| {
        String::from_utf8_lossy(&o.stdout)
            .lines()
            .last()
            .and_then(|l| serde_json::from_str::<env_sim::PlantView>(l).ok())
    }))
}

/// SIGTERM to every child (each checkpoints and closes its session), then waits for
/// all; true when every one exited successfully.
fn stop_all(mut children: Vec<Child>) -> bool {
    for c in &children {
        terminate(c.id());
    }
    let mut ok = true;
    for c in &mut children {
        match c.wait() {
            Ok(s) if s.success() => {}
            Ok(s) => {
                eprintln!("error: a process exited with {s}");
                ok = false;
            }
            Err(e) => {
                eprintln!("error: waiting for a process: {e}");
                ok = false;
            }
        }
    }
    ok
}

/// SIGTERM to `pid` (docker's stop signal; the roles stop gracefully on it).
fn terminate(pid: u32) {
    let _ = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .stderr(Stdio::null())
        .status();
}
