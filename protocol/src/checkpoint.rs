//! Checkpoint files: the on-disk contract, crash-safe.
//!
//! Layout: one header line `{"format", "version", "round", "len", "crc32"}` then `len`
//! bytes of JSON body. Writing goes to a temp file in the same directory, fsync, rename
//! over the target (the old target is kept as `<name>.prev` first, through a second link,
//! so the target name never goes missing), fsync the directory.
//! A kill at any point leaves either the old or the new checkpoint whole; loading
//! verifies length and checksum and falls back to `.prev`.

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize, de::DeserializeOwned};
use thiserror::Error;

const VERSION: u32 = 1;

#[derive(Serialize, Deserialize)]
struct Header {
    format: String,
    version: u32,
    round: u64,
    len: usize,
    crc32: u32,
}

/// Why a checkpoint could not be written or read.
#[derive(Debug, Error)]
pub enum CheckpointError {
    /// File system error.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// Both generations are unreadable or torn.
    #[error("checkpoint {0}: no intact generation (torn or corrupt)")]
    Corrupt(PathBuf),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_owned(),
        source,
    }
}

fn prev_of(path: &Path) -> PathBuf {
    let mut p = path.as_os_str().to_owned();
    p.push(".prev");
    PathBuf::from(p)
}

/// Writes `body` as checkpoint `format` of `round` to `path`, atomically.
pub fn save<T: Serialize>(
    path: &Path,
    format: &str,
    round: u64,
    body: &T,
) -> Result<(), CheckpointError> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    fs::create_dir_all(dir).map_err(io(dir))?;
    let body = serde_json::to_vec(body).expect("checkpoint bodies serialise");
    let header = Header {
        format: format.to_owned(),
        version: VERSION,
        round,
        len: body.len(),
        crc32: crc32fast::hash(&body),
    };
    let mut tmp_name = path.as_os_str().to_owned();
    tmp_name.push(".tmp");
    let tmp = PathBuf::from(tmp_name);
    {
        let mut f = File::create(&tmp).map_err(io(&tmp))?;
        let mut head = serde_json::to_vec(&header).expect("header serialises");
        head.push(b'\n');
        f.write_all(&head).map_err(io(&tmp))?;
        f.write_all(&body).map_err(io(&tmp))?;
        f.sync_all().map_err(io(&tmp))?;
    }
    // Keep the current generation as `.prev` without ever unlinking `path`: a second name
    // for it is made (hard link, or a copy where links are not supported) and renamed over
    // `.prev`. Renaming `path` itself away would leave a window in which no newest
    // generation exists, and a kill there would fall back to `.prev` needlessly.
    if path.exists() {
        let mut link_name = path.as_os_str().to_owned();
        link_name.push(".prev.tmp");
        let link = PathBuf::from(link_name);
        let _ = fs::remove_file(&link);
        if fs::hard_link(path, &link).is_err() {
            fs::copy(path, &link).map_err(io(&link))?;
        }
        fs::rename(&link, prev_of(path)).map_err(io(&link))?;
    }
    fs::rename(&tmp, path).map_err(io(path))?;
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io(dir))?;
    Ok(())
}

fn read_one<T: DeserializeOwned>(path: &Path, format: &str) -> Option<(u64, T)> {
    let bytes = fs::read(path).ok()?;
    let nl = bytes.iter().position(|&b| b == b'\n')?;
    let header: Header = serde_json::from_slice(&bytes[..nl]).ok()?;
    let body = &bytes[nl + 1..];
    if header.format != format
        || header.version != VERSION
        || header.len != body.len()
        || header.crc32 != crc32fast::hash(body)
    {
        return None;
    }
    Some((header.round, serde_json::from_slice(body).ok()?))
}

/// What [`load`] found.
#[derive(Debug, PartialEq)]
pub enum Loaded<T> {
    /// No checkpoint exists: a fresh start.
    Fresh,
    /// The checkpoint at `path` (`from_previous`: the newest was torn, `.prev` was used).
    Found {
        /// Round it was taken at.
        round: u64,
        /// Its body.
        body: T,
        /// Whether the newest generation was damaged and the previous one was used.
        from_previous: bool,
    },
}

/// Loads the newest intact generation of checkpoint `path`.
pub fn load<T: DeserializeOwned>(path: &Path, format: &str) -> Result<Loaded<T>, CheckpointError> {
    if !path.exists() && !prev_of(path).exists() {
        return Ok(Loaded::Fresh);
    }
    if let Some((round, body)) = read_one(path, format) {
        return Ok(Loaded::Found {
            round,
            body,
            from_previous: false,
        });
    }
    if let Some((round, body)) = read_one(&prev_of(path), format) {
        return Ok(Loaded::Found {
            round,
            body,
            from_previous: true,
        });
    }
    Err(CheckpointError::Corrupt(path.to_owned()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_keeps_the_previous_generation_and_detects_torn_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.ckpt");
        assert_eq!(load::<Vec<f64>>(&p, "x").unwrap(), Loaded::Fresh);
        save(&p, "x", 10, &vec![1.0, 2.5]).unwrap();
        save(&p, "x", 20, &vec![3.0]).unwrap();
        assert_eq!(
            load::<Vec<f64>>(&p, "x").unwrap(),
            Loaded::Found {
                round: 20,
                body: vec![3.0],
                from_previous: false
            }
        );
        // Tear the newest generation: the previous one is used.
        let bytes = fs::read(&p).unwrap();
        fs::write(&p, &bytes[..bytes.len() - 2]).unwrap();
        assert_eq!(
            load::<Vec<f64>>(&p, "x").unwrap(),
            Loaded::Found {
                round: 10,
                body: vec![1.0, 2.5],
                from_previous: true
            }
        );
        fs::write(prev_of(&p), b"garbage").unwrap();
        assert!(matches!(
            load::<Vec<f64>>(&p, "x"),
            Err(CheckpointError::Corrupt(_))
        ));
        // Another format is not this checkpoint.
        save(&p, "x", 30, &vec![4.0]).unwrap();
        assert!(load::<Vec<f64>>(&p, "y").is_err());
    }
    #[test]
    fn the_newest_generation_is_readable_at_every_instant_of_a_save() {
        // A reader polls while a writer saves repeatedly: it must never find the newest
        // name missing or unreadable (a kill at that instant would restore `.prev`).
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.ckpt");
        save(&p, "x", 0, &vec![0.0; 64]).unwrap();
        let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let reader = {
            let (p, done) = (p.clone(), done.clone());
            std::thread::spawn(move || {
                let (mut reads, mut bad) = (0u64, 0u64);
                while !done.load(std::sync::atomic::Ordering::Relaxed) {
                    match load::<Vec<f64>>(&p, "x") {
                        Ok(Loaded::Found {
                            from_previous: false,
                            ..
                        }) => {}
                        _ => bad += 1,
                    }
                    reads += 1;
                }
                (reads, bad)
            })
        };
        for round in 1..=300 {
            save(&p, "x", round, &vec![round as f64; 64]).unwrap();
        }
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        let (reads, bad) = reader.join().unwrap();
        assert!(reads > 0);
        assert_eq!(
            bad, 0,
            "{bad} of {reads} reads found no intact newest generation"
        );
        match load::<Vec<f64>>(&prev_of(&p), "x").unwrap() {
            Loaded::Found { round, .. } => assert_eq!(round, 299),
            Loaded::Fresh => panic!("no previous generation"),
        }
    }
}
