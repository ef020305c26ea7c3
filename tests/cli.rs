//! End-to-end tests of the `netmarl` binary (one integration-test binary for the CLI).

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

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

fn nonempty(p: &Path) -> bool {
    std::fs::metadata(p).map(|m| m.len() > 0).unwrap_or(false)
}

#[test]
fn bad_arguments_are_refused_with_a_clear_message() {
    let cases: [(&[&str], &str); 4] = [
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
