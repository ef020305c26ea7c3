//! One rule for every role's data directory.
//!
//! A role (`plant`, `agent-<i>`) owns its checkpoint files in the directory, those whose
//! names start with `<role>.ckpt` (`plant.ckpt`, `agent-3.ckpt.prev`, ...; the dashboard
//! owns its history file and companions, [`claim_file`]), and stamps them with the run
//! they belong to in `<role>.spec.json`. Other files are nobody's: a user's `plant.log`
//! beside the checkpoints is neither refused nor removed (a first version owned every
//! `<role>.*` file and refused a directory holding the benchmark's own logs). The stamp is the run id and the
//! algorithm's configuration (N, seed, presets, stepsizes, topology). Deadlines, pacing
//! and the checkpoint interval may change between restarts; anything else means the
//! files are another run's, and resuming them would be silently wrong. So [`claim`]:
//!
//! - stamps an empty directory (creating it) and returns;
//! - accepts the role's files when the stamp matches (a restart resumes);
//! - refuses, in one line naming the directory and `--fresh`, when the stamp differs or
//!   the role's files carry no stamp;
//! - with `fresh`, removes the role's files first, never another role's.

use std::path::{Path, PathBuf};

use marl_core::StepRule;
use protocol::RunSpec;
use serde_json::Value;
use thiserror::Error;

/// Why a role cannot use its data directory.
#[derive(Debug, Error)]
pub enum DataDirError {
    /// The directory holds this role's files of another run.
    #[error(
        "{} holds {role} state of another run ({differs}); pass --fresh to discard it, or use another directory",
        dir.display()
    )]
    OtherRun {
        /// The directory.
        dir: PathBuf,
        /// The role.
        role: String,
        /// What differs, e.g. `n 3 -> 4, seed 1 -> 2`.
        differs: String,
    },
    /// The directory or a file in it cannot be read, written or removed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DataDirError + '_ {
    move |source| DataDirError::Io {
        path: path.to_owned(),
        source,
    }
}

/// A role's data directory as its options name it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DataDir {
    /// The directory.
    pub path: PathBuf,
    /// Discard the role's files of another run instead of refusing them.
    pub fresh: bool,
}

impl DataDir {
    /// `path`, keeping what is there.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self {
            path: path.into(),
            fresh: false,
        }
    }

    /// Claims the directory for `role` of the run `spec` ([`claim`]).
    pub fn claim(&self, role: &str, spec: &RunSpec) -> Result<(), DataDirError> {
        claim(&self.path, role, spec, self.fresh)
    }

    /// The path of `file` in the directory.
    pub fn file(&self, file: &str) -> PathBuf {
        self.path.join(file)
    }
}

/// What identifies a run's files: the run id and the algorithm's configuration.
fn stamp(spec: &RunSpec) -> Value {
    serde_json::json!({ "run": spec.run, "config": spec.config })
}

/// A stamp with its step rule named by what it does at the run's N: a stamp written
/// before the rule existed (no `step_rule`, which means the paper's schedule) matches a
/// run whose rule gives the same stepsizes (every `scaled` run of N <= 20), and is
/// refused where the stepsizes differ.
fn canonical(stamp: &Value) -> Value {
    let mut out = stamp.clone();
    let parsed = stamp
        .get("config")
        .and_then(|c| serde_json::from_value::<marl_core::RunConfig>(c.clone()).ok());
    if let (Some(mut cfg), Some(slot)) = (parsed, out.get_mut("config")) {
        if cfg.step_rule.kappa(cfg.n) == StepRule::Paper.kappa(cfg.n) {
            cfg.step_rule = StepRule::Paper;
        }
        *slot = serde_json::to_value(&cfg).expect("a config serialises");
    }
    out
}

/// The stamp file of `role` in `dir`.
pub fn stamp_path(dir: &Path, role: &str) -> PathBuf {
    dir.join(format!("{role}.spec.json"))
}

/// The checkpoint files of `role` in `dir` (names starting with `<role>.ckpt`).
pub fn role_files(dir: &Path, role: &str) -> Result<Vec<PathBuf>, DataDirError> {
    files_with_prefix(dir, &format!("{role}.ckpt"))
}

/// The files in `dir` whose names start with `prefix`, sorted.
fn files_with_prefix(dir: &Path, prefix: &str) -> Result<Vec<PathBuf>, DataDirError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(dir)(e)),
    };
    let mut files = Vec::new();
    for entry in entries {
        let path = entry.map_err(io(dir))?.path();
        if path
            .file_name()
            .and_then(|f| f.to_str())
            .is_some_and(|f| f.starts_with(prefix))
            && path.is_file()
        {
            files.push(path);
        }
    }
    files.sort();
    Ok(files)
}

/// Claims `dir` for `role` of the run `spec` (see the module doc).
pub fn claim(dir: &Path, role: &str, spec: &RunSpec, fresh: bool) -> Result<(), DataDirError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let files = role_files(dir, role)?;
    settle(dir, role, files, &stamp_path(dir, role), spec, fresh)
}

/// Claims one file of `role` and its companions (its name followed by `-` or `.`, such as
/// SQLite's `-wal` and `-shm`) by the same rule, leaving the role's other files alone.
/// The stamp is the role's (`<role>.spec.json`) when the file is one of the role's own
/// (its name starts with `<role>.`), else `<file name>.spec.json` beside it, so a file
/// named freely shares its stamp with nothing else.
pub fn claim_file(
    path: &Path,
    role: &str,
    spec: &RunSpec,
    fresh: bool,
) -> Result<(), DataDirError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .and_then(|f| f.to_str())
        .ok_or_else(|| DataDirError::Io {
            path: path.to_owned(),
            source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file name"),
        })?;
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let stamp_file = if name.starts_with(&format!("{role}.")) {
        stamp_path(dir, role)
    } else {
        dir.join(format!("{name}.spec.json"))
    };
    let companion = |p: &PathBuf| {
        let rest = p
            .file_name()
            .and_then(|f| f.to_str())
            .map(|f| &f[name.len()..]);
        rest.is_some_and(|r| r.is_empty() || r.starts_with(['-', '.'])) && *p != stamp_file
    };
    let files: Vec<PathBuf> = files_with_prefix(dir, name)?
        .into_iter()
        .filter(companion)
        .collect();
    settle(dir, role, files, &stamp_file, spec, fresh)
}

/// Accepts, refuses or (`fresh`) clears `files`, whose run is stamped in `stamp_file`.
fn settle(
    dir: &Path,
    role: &str,
    files: Vec<PathBuf>,
    stamp_file: &Path,
    spec: &RunSpec,
    fresh: bool,
) -> Result<(), DataDirError> {
    if fresh {
        for f in &files {
            std::fs::remove_file(f).map_err(io(f))?;
        }
    }
    let ours = stamp(spec);
    if !fresh && !files.is_empty() {
        let theirs = match std::fs::read(stamp_file) {
            Ok(bytes) => serde_json::from_slice::<Value>(&bytes).ok(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(io(stamp_file)(e)),
        };
        match theirs {
            Some(t) if canonical(&t) == canonical(&ours) => return Ok(()),
            theirs => {
                return Err(DataDirError::OtherRun {
                    dir: dir.to_owned(),
                    role: role.to_owned(),
                    differs: match theirs {
                        Some(t) => differences(&t, &ours),
                        None => "its files carry no run stamp".into(),
                    },
                });
            }
        }
    }
    write_atomically(stamp_file, &serde_json::to_vec_pretty(&ours).expect("json"))
}

fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), DataDirError> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

/// Up to three differing fields, `name old -> new`, run id and config fields by name.
fn differences(old: &Value, new: &Value) -> String {
    let mut out = Vec::new();
    let field = |v: &Value, k: &str| v.get(k).cloned().unwrap_or(Value::Null);
    if field(old, "run") != field(new, "run") {
        out.push(format!(
            "run {} -> {}",
            field(old, "run"),
            field(new, "run")
        ));
    }
    let (oc, nc) = (field(old, "config"), field(new, "config"));
    let mut keys: Vec<&String> = oc
        .as_object()
        .into_iter()
        .chain(nc.as_object())
        .flat_map(|m| m.keys())
        .collect();
    keys.sort();
    keys.dedup();
    for k in keys {
        let (o, n) = (field(&oc, k), field(&nc, k));
        if o != n {
            out.push(format!("{k} {} -> {}", short(&o), short(&n)));
        }
    }
    let more = out.len().saturating_sub(3);
    out.truncate(3);
    if more > 0 {
        out.push(format!("{more} more"));
    }
    if out.is_empty() {
        "an unreadable run stamp".into()
    } else {
        out.join(", ")
    }
}

fn short(v: &Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 40 {
        format!("{}…", s.chars().take(40).collect::<String>())
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(n: usize, seed: u64) -> RunSpec {
        let config = marl_core_config(n, seed);
        RunSpec {
            v: protocol::PROTOCOL_VERSION,
            run: "t".into(),
            config,
            timing: protocol::Timing::default(),
            checkpoint_every: 10,
        }
    }

    fn marl_core_config(n: usize, seed: u64) -> marl_core::RunConfig {
        marl_core::RunConfig {
            n,
            seed,
            ..Default::default()
        }
    }

    /// A stamp written before the step rule existed: the config without `step_rule`.
    fn legacy_stamp(dir: &Path, spec: &RunSpec) {
        let mut v = stamp(spec);
        v["config"].as_object_mut().unwrap().remove("step_rule");
        std::fs::write(stamp_path(dir, "plant"), serde_json::to_vec(&v).unwrap()).unwrap();
    }

    #[test]
    fn a_stamp_without_a_step_rule_resumes_only_where_the_stepsizes_agree() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("data");
        for (n, resumes) in [(20, true), (21, false), (100, false)] {
            claim(&d, "plant", &spec(n, 1), true).unwrap();
            std::fs::write(d.join("plant.ckpt"), b"x").unwrap();
            legacy_stamp(&d, &spec(n, 1));
            let got = claim(&d, "plant", &spec(n, 1), false);
            assert_eq!(got.is_ok(), resumes, "N = {n}: {got:?}");
            if let Err(e) = got {
                assert!(e.to_string().contains("step_rule"), "{e}");
            }
            let mut paper = spec(n, 1);
            paper.config.step_rule = StepRule::Paper;
            claim(&d, "plant", &paper, false).expect("the legacy stamp is the paper's rule");
        }
    }

    #[test]
    fn stamps_resumes_refuses_and_fresh_removes_only_the_role() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("data");
        claim(&d, "plant", &spec(3, 1), false).unwrap();
        std::fs::write(d.join("plant.ckpt"), b"x").unwrap();
        std::fs::write(d.join("agent-1.ckpt"), b"y").unwrap();
        // Same run, other timing: resumes.
        let mut retimed = spec(3, 1);
        retimed.checkpoint_every = 99;
        claim(&d, "plant", &retimed, false).unwrap();
        // Other N and seed: one line naming the directory and --fresh.
        let err = claim(&d, "plant", &spec(4, 2), false)
            .unwrap_err()
            .to_string();
        assert!(!err.contains('\n'), "{err}");
        assert!(err.contains(&d.display().to_string()), "{err}");
        assert!(err.contains("--fresh"), "{err}");
        assert!(
            err.contains("n 3 -> 4") && err.contains("seed 1 -> 2"),
            "{err}"
        );
        // --fresh: the plant's files go, agent 1's stay, the new stamp is written.
        claim(&d, "plant", &spec(4, 2), true).unwrap();
        assert!(!d.join("plant.ckpt").exists());
        assert!(d.join("agent-1.ckpt").exists());
        claim(&d, "plant", &spec(4, 2), false).unwrap();
    }

    #[test]
    fn unstamped_files_are_refused_and_prefixes_do_not_collide() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("agent-1.ckpt"), b"x").unwrap();
        let err = claim(dir.path(), "agent-1", &spec(3, 1), false).unwrap_err();
        assert!(err.to_string().contains("no run stamp"), "{err}");
        // agent-10's files are not agent-1's.
        let other = tempfile::tempdir().unwrap();
        std::fs::write(other.path().join("agent-10.ckpt"), b"x").unwrap();
        claim(other.path(), "agent-1", &spec(3, 1), false).unwrap();
        assert!(role_files(other.path(), "agent-1").unwrap().is_empty());
        assert!(stamp_path(other.path(), "agent-1").is_file());
    }

    #[test]
    fn a_log_beside_the_checkpoints_is_nobodys() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::write(d.join("plant.log"), b"a user's log").unwrap();
        claim(d, "plant", &spec(3, 1), false).unwrap();
        std::fs::write(d.join("plant.ckpt"), b"x").unwrap();
        claim(d, "plant", &spec(4, 1), true).unwrap();
        assert!(
            d.join("plant.log").is_file(),
            "--fresh removes checkpoints, not logs"
        );
        assert!(!d.join("plant.ckpt").exists());
    }

    #[test]
    fn a_claimed_file_keeps_to_its_companions_and_its_own_stamp() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        // The role's own file: the role's stamp; its other files are not looked at.
        std::fs::write(d.join("dashboard.token"), b"t").unwrap();
        let db = d.join("dashboard.sqlite");
        claim_file(&db, "dashboard", &spec(3, 1), false).unwrap();
        assert!(stamp_path(d, "dashboard").is_file());
        std::fs::write(&db, b"x").unwrap();
        std::fs::write(d.join("dashboard.sqlite-wal"), b"x").unwrap();
        claim_file(&db, "dashboard", &spec(3, 1), false).unwrap();
        let err = claim_file(&db, "dashboard", &spec(4, 1), false).unwrap_err();
        assert!(err.to_string().contains("--fresh"), "{err}");
        claim_file(&db, "dashboard", &spec(4, 1), true).unwrap();
        assert!(!db.exists() && !d.join("dashboard.sqlite-wal").exists());
        assert!(d.join("dashboard.token").exists(), "not a history file");
        // A freely named file: its own stamp beside it, so another file's run is not its.
        let free = d.join("hist");
        std::fs::write(&free, b"x").unwrap();
        std::fs::write(d.join("history.csv"), b"not a companion").unwrap();
        let err = claim_file(&free, "dashboard", &spec(3, 1), false).unwrap_err();
        assert!(err.to_string().contains("no run stamp"), "{err}");
        claim_file(&free, "dashboard", &spec(3, 1), true).unwrap();
        assert!(d.join("hist.spec.json").is_file());
        assert!(d.join("history.csv").exists());
        std::fs::write(&free, b"x").unwrap();
        claim_file(&free, "dashboard", &spec(3, 1), false).unwrap();
        assert!(claim_file(&free, "dashboard", &spec(3, 2), false).is_err());
        // The role's stamp still says N = 4: the two claims did not touch each other.
        claim_file(&db, "dashboard", &spec(4, 1), false).unwrap();
    }
}
