//! End-to-end tests of the `netmarl` binary (one integration-test binary for the CLI):
//! its subcommands' output, clean stops of `up` and of every role (no ERROR or WARN line
//! on SIGTERM or Ctrl-C), one actionable line for a taken port or another run's data
//! directory. Every wait is bounded; nothing asserts on speed.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

mod common;
use common::{Proc, free_ports, get_json, http_get, problems, signal, wait_exit, wait_or};

fn netmarl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_netmarl"))
}

#[test]
fn replicate_writes_the_summary_the_table_and_every_figure() {
    let dir = tempfile::tempdir().unwrap();
    let out = netmarl()
        .args([
            "replicate",
            "--quick",
            "--seeds",
            "2",
            "--steps",
            "400",
            "--n",
            "6",
            "--out",
        ])
        .arg(dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "stdout: {stdout}\nstderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("reward cost"),
        "the header names the sign convention: {stdout}"
    );
    assert!(
        stdout.contains("| networked-epg |"),
        "the table is printed: {stdout}"
    );

    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["seed"], 1);
    assert!(summary["j_zero_mean"].as_f64().unwrap().is_finite());
    assert!(summary["j_star_mean"].as_f64().unwrap() >= summary["j_zero_mean"].as_f64().unwrap());
    assert_eq!(summary["config"]["base"]["reward"], "cost");
    let expected = [
        (
            "paper",
            vec![
                "networked-epg",
                "centralized-epg",
                "networked-spg",
                "centralized-spg",
            ],
        ),
        (
            "compat",
            vec![
                "networked-epg",
                "centralized-epg",
                "networked-spg",
                "centralized-spg",
                "networked-natural",
                "centralized-natural",
            ],
        ),
    ];
    for (preset, algos) in expected {
        let p = summary["presets"][preset]
            .as_object()
            .unwrap_or_else(|| panic!("preset {preset} missing"));
        assert_eq!(p.len(), algos.len(), "{preset}: {p:?}");
        for a in algos {
            let row = &p[a];
            for field in [
                "j_final_mean",
                "j_final_std",
                "tail_reward_mean",
                "tail_reward_std",
                "improved_fraction",
                "diverged",
                "disagreement_final",
            ] {
                assert!(row.get(field).is_some(), "{preset}/{a} lacks {field}");
            }
            assert_eq!(row["seeds"], 2);
        }
    }
    assert!(
        summary["presets"]["compat"]["centralized-epg"]["disagreement_final"]
            .as_f64()
            .unwrap()
            == 0.0
    );
    assert!(
        summary["presets"]["compat"]["networked-epg"]["disagreement_final"]
            .as_f64()
            .unwrap()
            > 0.0
    );

    let table = std::fs::read_to_string(dir.path().join("table.md")).unwrap();
    assert!(table.contains("critic `paper`") && table.contains("critic `compat`"));
    for preset in ["paper", "compat"] {
        for fig in ["fig1a", "fig1b", "fig1c"] {
            for ext in ["svg", "png"] {
                let f = dir.path().join(format!("{fig}_{preset}.{ext}"));
                assert!(nonempty(&f), "{} missing", f.display());
            }
        }
    }
    assert!(nonempty(&dir.path().join("fig_j.png")) && nonempty(&dir.path().join("fig_j.svg")));
}

/// `--n-sweep` runs the experiment at every N into `n<N>/` and compares them across N.
#[test]
fn replicate_n_sweep_writes_every_size_and_the_scaling_files() {
    let dir = tempfile::tempdir().unwrap();
    let stdout = quick_sweep(dir.path(), "25,4");
    for n in [4, 25] {
        let sub = dir.path().join(format!("n{n}"));
        let summary: serde_json::Value =
            serde_json::from_slice(&std::fs::read(sub.join("summary.json")).unwrap()).unwrap();
        assert_eq!(summary["config"]["base"]["n"], n);
        assert!(nonempty(&sub.join("table.md")) && nonempty(&sub.join("fig_j.png")));
    }
    let scaling: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("scaling.json")).unwrap()).unwrap();
    let rows = scaling["rows"].as_array().unwrap();
    let ns: Vec<u64> = rows.iter().map(|r| r["n"].as_u64().unwrap()).collect();
    assert_eq!(ns, [4, 25], "the sizes run in ascending order");
    // The default rule: the paper's stepsizes up to N = 20, scaled by kappa = N/20 beyond.
    assert_eq!(rows[0]["kappa"], 1.0);
    assert_eq!(rows[0]["critic_t0"], 1000.0);
    assert_eq!(rows[0]["actor_factor"], 1.0);
    assert_eq!(rows[1]["kappa"], 1.25);
    assert_eq!(rows[1]["actor_factor"], 0.8);
    let t0 = rows[1]["critic_t0"].as_f64().unwrap();
    assert!(
        (t0 - 1000.0 * 1.25f64.powf(1.0 / 0.65)).abs() < 1e-9,
        "{t0}"
    );
    for r in rows {
        let cells = r["cells"]["compat"].as_object().unwrap();
        assert_eq!(cells.len(), 6, "{cells:?}");
        for (name, c) in cells {
            assert!(c["gap_closed"].as_f64().unwrap().is_finite(), "{name}: {c}");
        }
        assert_eq!(r["separation"]["compat"].as_object().unwrap().len(), 3);
    }
    let md = std::fs::read_to_string(dir.path().join("scaling.md")).unwrap();
    assert!(md.contains("| 25 | 1.25 | 1410, 0.800 |"), "{md}");
    assert!(
        stdout.contains("gap closed"),
        "the table is printed: {stdout}"
    );
    for ext in ["svg", "png"] {
        assert!(nonempty(
            &dir.path().join(format!("fig_scaling_compat.{ext}"))
        ));
    }
    // Run again with one more size: the finished sizes are reused, the new one runs.
    let stdout = quick_sweep(dir.path(), "25,4,8");
    assert_eq!(stdout.matches("reusing").count(), 2, "{stdout}");
    let rerun: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("scaling.json")).unwrap()).unwrap();
    assert_eq!(rerun["rows"].as_array().unwrap().len(), 3);
    assert_eq!(rerun["reused"], serde_json::json!([4, 25]));
    assert_eq!(
        rerun["rows"][0], scaling["rows"][0],
        "a reused size reports the same row"
    );
}

/// `replicate --quick --seeds 2 --steps 300 --critic compat --n-sweep <sizes>` into
/// `out`; asserts it succeeded and returns its stdout.
fn quick_sweep(out: &Path, sizes: &str) -> String {
    let run = netmarl()
        .args(["replicate", "--quick", "--seeds", "2", "--steps", "300"])
        .args(["--critic", "compat", "--n-sweep", sizes, "--out"])
        .arg(out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout).into_owned();
    assert!(
        run.status.success(),
        "stdout: {stdout}\nstderr: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    stdout
}

fn nonempty(p: &Path) -> bool {
    std::fs::metadata(p).map(|m| m.len() > 0).unwrap_or(false)
}

#[test]
fn bad_arguments_are_refused_with_a_clear_message() {
    let cases: [(&[&str], &str); 8] = [
        (
            &["replicate", "--critic", "foo"],
            "unknown critic preset \"foo\" (expected one of: paper, compat)",
        ),
        (&["replicate", "--n", "1"], "n = 1 is out of range"),
        (&["replicate", "--weights", "avg"], "unknown weight rule"),
        (
            &["replicate", "--topology", "0-99", "--n", "4"],
            "edge 0-99 is invalid for 4 agents",
        ),
        (&["replicate", "--n-sweep", "5,5"], "lists an N twice"),
        (&["replicate", "--n-sweep", "5"], "at least two sizes"),
        (&["replicate", "--n-sweep", "5,1"], "n = 1 is out of range"),
        (&["replicate", "--step-rule", "fast"], "unknown step rule"),
    ];
    for (args, needle) in cases {
        let out = netmarl().args(args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} should fail");
        assert!(stderr.contains(needle), "{args:?}: stderr was {stderr}");
    }
}

/// `netmarl keys` writes a key set, refuses to overwrite it without --force and refuses
/// bad input; `up --secure` refuses a shared session.
#[test]
fn keys_writes_a_key_set_once_and_refuses_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("k");
    let run = |extra: &[&str]| {
        netmarl()
            .args(["keys", "--agents", "3", "--run", "r1", "--out"])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    let first = run(&[]);
    let stdout = String::from_utf8_lossy(&first.stdout);
    assert!(first.status.success(), "{stdout}");
    assert!(stdout.contains("3 agents, 5 roles"), "{stdout}");
    for f in [
        "ca.cert.pem",
        "plant.json5",
        "agent-2.key.pem",
        "dashboard.json5",
        "keys.json",
    ] {
        assert!(nonempty(&out.join(f)), "{f} missing");
    }
    let again = run(&[]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
    assert!(run(&["--force"]).status.success());
    let cases: [(&[&str], &str); 3] = [
        (&["keys", "--agents", "0", "--out"], "--agents must be"),
        (
            &["keys", "--agents", "2", "--run", "a/b", "--out"],
            "run id",
        ),
        (
            &[
                "up",
                "--secure",
                "--sessions",
                "shared",
                "--rounds",
                "1",
                "--data-dir",
            ],
            "--secure needs --sessions per-role",
        ),
    ];
    for (args, needle) in cases {
        let out = netmarl()
            .args(args)
            .arg(dir.path().join("data"))
            .current_dir(dir.path())
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} should fail");
        assert!(stderr.contains(needle), "{args:?}: stderr was {stderr}");
    }
}

#[test]
fn ctrl_c_stops_cleanly_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let mut child = netmarl()
        .args([
            "replicate",
            "--seeds",
            "2",
            "--steps",
            "10000000",
            "--critic",
            "compat",
            "--out",
        ])
        .arg(dir.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The second line is printed once the interrupt handler is installed and work starts.
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    lines.next().unwrap().unwrap();
    assert!(lines.next().unwrap().unwrap().contains("learning runs"));
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "stderr: {stderr}");
    assert!(stderr.contains("nothing written"), "stderr: {stderr}");
    assert!(!dir.path().join("summary.json").exists());
}

/// How long a role may take to become ready or to reach a round (a loaded CI machine).
const READY: Duration = Duration::from_secs(90);

/// Ports of one `netmarl up` run: zenoh from `base`, HTTP from `http`, the dashboard.
#[derive(Clone, Copy)]
struct UpPorts {
    base: u16,
    http: u16,
    dashboard: SocketAddr,
}

impl UpPorts {
    fn free(n: u16) -> Self {
        let base = free_ports(&[[127, 0, 0, 1]], n + 1);
        let http = free_ports(&[[127, 0, 0, 1]], n + 2);
        Self {
            base,
            http,
            dashboard: SocketAddr::from(([127, 0, 0, 1], http + n + 1)),
        }
    }

    fn plant_http(&self) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, 1], self.http))
    }
}

/// `netmarl up` in its own process group (as a shell starts it, so a Ctrl-C reaches
/// every process of the group), stdout and stderr to files in `dir`.
fn spawn_up(dir: &Path, name: &str, ports: UpPorts, extra: &[&str]) -> Child {
    let file = |ext: &str| std::fs::File::create(dir.join(format!("{name}.{ext}"))).unwrap();
    netmarl()
        .args(["up", "--n", "3", "--checkpoint-every", "20"])
        .args(["--base-port", &ports.base.to_string()])
        .args(["--http-port", &ports.http.to_string()])
        .args(["--dashboard", &ports.dashboard.to_string()])
        .arg("--data-dir")
        .arg(dir.join("data"))
        .args(extra)
        .env("RUST_LOG", protocol::secure::DEFAULT_LOG_FILTER)
        .env_remove("NETMARL_DASHBOARD_TOKEN")
        .stdout(file("out"))
        .stderr(file("log"))
        .process_group(0)
        .spawn()
        .unwrap()
}

fn read(dir: &Path, file: &str) -> String {
    std::fs::read_to_string(dir.join(file)).unwrap_or_default()
}

/// Waits until the plant is past round 30 and the dashboard serves the run.
fn wait_up_ready(dir: &Path, name: &str, ports: UpPorts) {
    let logs = || format!("--- {name}.log\n{}", read(dir, &format!("{name}.log")));
    wait_or(
        "the plant past round 30",
        READY,
        || get_json(ports.plant_http(), "/state").filter(|s| s["round"].as_u64().unwrap_or(0) > 30),
        logs,
    );
    wait_or(
        "the dashboard to serve the run",
        READY,
        || get_json(ports.dashboard, "/api/v1/run").filter(|r| r["agents_alive"] == 3),
        logs,
    );
}

/// `up` (embedded, or with `--processes`) stopped by SIGTERM to `up` alone (docker,
/// systemd) or by a Ctrl-C (SIGINT to the whole process group, as a terminal sends it):
/// exit 0, the plant's summary, and not one ERROR or WARN line from any role.
fn up_stops_cleanly(mode: &[&str], sig: &str) {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ports = UpPorts::free(3);
    let mut up = spawn_up(d, "up", ports, mode);
    wait_up_ready(d, "up", ports);
    signal(up.id(), sig, sig == "INT");
    let status = wait_exit(&mut up, "netmarl up", Duration::from_secs(60));
    let (log, out) = (read(d, "up.log"), read(d, "up.out"));
    assert!(status.success(), "{mode:?} {sig}: {status}\n{log}");
    assert!(out.contains("plant: "), "the plant's summary: {out}");
    let bad = problems(&log);
    assert!(
        bad.is_empty(),
        "{mode:?} {sig}: {} lines:\n{}",
        bad.len(),
        bad.join("\n")
    );
    assert!(
        !log.contains('\x1b'),
        "colour codes in a redirected log:\n{log}"
    );
}

#[test]
fn up_embedded_stops_cleanly_on_sigterm() {
    up_stops_cleanly(&[], "TERM");
}

#[test]
fn up_embedded_stops_cleanly_on_ctrl_c() {
    up_stops_cleanly(&[], "INT");
}

#[test]
fn up_processes_stops_cleanly_on_sigterm() {
    up_stops_cleanly(&["--processes"], "TERM");
}

#[test]
fn up_processes_stops_cleanly_on_ctrl_c() {
    up_stops_cleanly(&["--processes"], "INT");
}

/// A second `up` on the ports of a running one: one line naming the port, whose it is and
/// the flag that moves it; non-zero exit; nothing started, the first run untouched.
#[test]
fn a_second_up_on_taken_ports_prints_one_actionable_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ports = UpPorts::free(3);
    let mut first = spawn_up(d, "first", ports, &[]);
    wait_up_ready(d, "first", ports);
    let token = read(d, "data/dashboard.token");
    let mut second = spawn_up(d, "second", ports, &[]);
    let status = wait_exit(&mut second, "the second up", Duration::from_secs(30));
    let log = read(d, "second.log");
    assert!(!status.success(), "{log}");
    let lines: Vec<&str> = log.lines().collect();
    assert_eq!(lines.len(), 1, "one line: {log}");
    let line = lines[0];
    assert!(
        line.starts_with(&format!(
            "error: tcp/127.0.0.1:{} (the plant's zenoh endpoint) is already in use",
            ports.base
        )),
        "{line}"
    );
    for flag in ["--base-port", "--http-port", "--dashboard"] {
        assert!(line.contains(flag), "{flag}: {line}");
    }
    assert_eq!(
        read(d, "second.out"),
        "",
        "nothing printed, nothing started"
    );
    assert_eq!(
        read(d, "data/dashboard.token"),
        token,
        "the running run's token stays"
    );
    assert!(
        http_get(ports.plant_http(), "/healthz").is_some(),
        "the first run goes on"
    );
    signal(first.id(), "TERM", false);
    assert!(wait_exit(&mut first, "the first up", Duration::from_secs(60)).success());
}

/// Ports and the data directory of the roles started one by one.
struct Roles {
    dir: PathBuf,
    data: PathBuf,
    zenoh: u16,
    http: u16,
    dashboard: SocketAddr,
    started: usize,
}

impl Roles {
    fn new(dir: &Path) -> Self {
        let zenoh = free_ports(&[[127, 0, 0, 1]], 3);
        let http = free_ports(&[[127, 0, 0, 1]], 4);
        Self {
            dir: dir.to_owned(),
            data: dir.join("data"),
            zenoh,
            http,
            dashboard: SocketAddr::from(([127, 0, 0, 1], http + 3)),
            started: 0,
        }
    }

    fn endpoint(&self, k: u16) -> String {
        format!("tcp/127.0.0.1:{}", self.zenoh + k)
    }

    fn http(&self, k: u16) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, 1], self.http + k))
    }

    fn start(&mut self, args: Vec<String>, extra: &[&str]) -> Proc {
        self.started += 1;
        let mut args = args;
        args.extend(extra.iter().map(|s| s.to_string()));
        let log = self.dir.join(format!("{}-{}.log", self.started, args[0]));
        Proc::start(args, log)
    }

    /// `netmarl plant --n 2 --seed <seed>` on its endpoint, data and HTTP.
    fn plant(&mut self, seed: u64, extra: &[&str]) -> Proc {
        let s = |x: &str| x.to_owned();
        let args = vec![
            s("plant"),
            s("--n"),
            s("2"),
            s("--seed"),
            seed.to_string(),
            s("--checkpoint-every"),
            s("5"),
            s("--start-timeout-ms"),
            s("120000"),
            s("--listen"),
            self.endpoint(0),
            s("--http"),
            self.http(0).to_string(),
            s("--data-dir"),
            self.data.display().to_string(),
        ];
        self.start(args, extra)
    }

    /// `netmarl agent --id i --discovery off`: agent 0 dials the plant and agent 1, agent 1
    /// the plant.
    fn agent(&mut self, i: u16, extra: &[&str]) -> Proc {
        let s = |x: &str| x.to_owned();
        let mut args = vec![
            s("agent"),
            s("--id"),
            i.to_string(),
            s("--listen"),
            self.endpoint(1 + i),
            s("--connect"),
            self.endpoint(0),
            s("--http"),
            self.http(1 + i).to_string(),
            s("--data-dir"),
            self.data.display().to_string(),
            s("--discovery"),
            s("off"),
        ];
        if i == 0 {
            args.extend([s("--connect"), self.endpoint(2)]);
        }
        self.start(args, extra)
    }

    /// `netmarl dashboard --discovery off` dialing every role, its history in the data
    /// directory.
    fn dashboard(&mut self, extra: &[&str]) -> Proc {
        let s = |x: &str| x.to_owned();
        let mut args = vec![
            s("dashboard"),
            s("--http"),
            self.dashboard.to_string(),
            s("--db"),
            self.data.join("dashboard.sqlite").display().to_string(),
            s("--discovery"),
            s("off"),
        ];
        for k in 0..3 {
            args.extend([s("--connect"), self.endpoint(k)]);
        }
        self.start(args, extra)
    }

    /// Waits until the plant is past `round` and the dashboard sees both agents.
    fn wait_running(&self, round: u64, procs: &[&Proc]) {
        let logs = || {
            procs
                .iter()
                .map(|p| format!("--- {}\n{}", p.log.display(), p.log_text()))
                .collect::<String>()
        };
        wait_or(
            &format!("the plant past round {round}"),
            READY,
            || get_json(self.http(0), "/state").filter(|s| s["round"].as_u64() > Some(round)),
            logs,
        );
        wait_or(
            "the dashboard to see both agents",
            READY,
            || get_json(self.dashboard, "/api/v1/run").filter(|r| r["agents_alive"] == 2),
            logs,
        );
    }
}

/// Stops every role at once (SIGTERM to some, SIGINT to the others, as `docker compose
/// stop` and a Ctrl-C would) and checks each exits 0 without an ERROR or WARN line.
fn stop_all_cleanly(procs: Vec<(&mut Proc, &str)>) {
    for (p, sig) in &procs {
        signal(p.child.as_ref().expect("running").id(), sig, false);
    }
    let mut report = Vec::new();
    for (p, sig) in procs {
        let mut c = p.child.take().unwrap();
        let status = wait_exit(&mut c, &p.args[0], Duration::from_secs(30));
        let log = p.log_text();
        let bad = problems(&log);
        if !status.success() || !bad.is_empty() {
            report.push(format!(
                "{} (SIG{sig}) exited {status}; {} problem lines:\n{}",
                p.args[0],
                bad.len(),
                bad.join("\n")
            ));
        }
    }
    assert!(report.is_empty(), "{}", report.join("\n"));
}

/// A role refused the data directory: non-zero exit and exactly one line, the error,
/// naming the directory and `--fresh`.
fn assert_refused(p: &mut Proc, data: &Path) {
    let mut c = p.child.take().expect("running");
    let status = wait_exit(&mut c, &p.args[0], READY);
    let log = p.log_text();
    assert!(
        !status.success(),
        "{} accepted another run's directory:\n{log}",
        p.args[0]
    );
    let bad = problems(&log);
    assert_eq!(bad.len(), 1, "{}: one line, the error:\n{log}", p.args[0]);
    let line = &bad[0];
    assert!(line.starts_with("error:"), "{line}");
    assert!(
        line.contains(&data.display().to_string()),
        "names the directory: {line}"
    );
    assert!(line.contains("--fresh"), "names --fresh: {line}");
    // Nothing else but tracing's own lines (a timestamp first) and the dashboard's note.
    for l in log.lines().filter(|l| !l.is_empty() && *l != line.as_str()) {
        assert!(
            l.starts_with(|c: char| c.is_ascii_digit()) || l.starts_with("note:"),
            "{}: a line of neither the error nor a log record: {l:?}\n{log}",
            p.args[0]
        );
    }
}

/// The plant, both agents and the dashboard started together on loopback: a clean stop
/// of each prints no ERROR or WARN line; restarted under another run spec (another
/// seed), each refuses the data directory in one line naming it and `--fresh`, and each
/// accepts `--fresh`.
#[test]
fn every_role_stops_cleanly_refuses_another_runs_data_dir_and_accepts_fresh() {
    let tmp = tempfile::tempdir().unwrap();
    let mut r = Roles::new(tmp.path());
    let mut a0 = r.agent(0, &[]);
    let mut a1 = r.agent(1, &[]);
    let mut dash = r.dashboard(&[]);
    let mut plant = r.plant(1, &[]);
    r.wait_running(30, &[&plant, &a0, &a1, &dash]);
    stop_all_cleanly(vec![
        (&mut plant, "TERM"),
        (&mut a0, "TERM"),
        (&mut a1, "INT"),
        (&mut dash, "INT"),
    ]);
    let data = r.data.clone();
    // Seed 2 is another run: the plant refuses at once.
    assert_refused(&mut r.plant(2, &[]), &data);
    let mut plant = r.plant(2, &["--fresh"]);
    // The agents and the dashboard learn the spec from the plant, then refuse.
    assert_refused(&mut r.agent(0, &[]), &data);
    assert_refused(&mut r.dashboard(&[]), &data);
    let mut a0 = r.agent(0, &["--fresh"]);
    let mut a1 = r.agent(1, &["--fresh"]);
    let mut dash = r.dashboard(&["--fresh"]);
    r.wait_running(10, &[&plant, &a0, &a1, &dash]);
    stop_all_cleanly(vec![
        (&mut plant, "INT"),
        (&mut a0, "INT"),
        (&mut a1, "TERM"),
        (&mut dash, "TERM"),
    ]);
}
