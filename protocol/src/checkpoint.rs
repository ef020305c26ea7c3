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
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;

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

/// A checkpoint encoded for writing (header line and body), built on the caller's thread.
struct Encoded {
    round: u64,
    bytes: Vec<u8>,
}

/// Encodes `body` as checkpoint `format` of `round`.
fn encode<T: Serialize>(format: &str, round: u64, body: &T) -> Encoded {
    let body = serde_json::to_vec(body).expect("checkpoint bodies serialise");
    let header = Header {
        format: format.to_owned(),
        version: VERSION,
        round,
        len: body.len(),
        crc32: crc32fast::hash(&body),
    };
    let mut bytes = serde_json::to_vec(&header).expect("header serialises");
    bytes.push(b'\n');
    bytes.extend_from_slice(&body);
    Encoded { round, bytes }
}

/// Writes `body` as checkpoint `format` of `round` to `path`, atomically, on this thread.
pub fn save<T: Serialize>(
    path: &Path,
    format: &str,
    round: u64,
    body: &T,
) -> Result<(), CheckpointError> {
    write(path, &encode(format, round, body))
}

/// Writes an encoded checkpoint to `path`, atomically (see the module's layout).
fn write(path: &Path, ck: &Encoded) -> Result<(), CheckpointError> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    fs::create_dir_all(dir).map_err(io(dir))?;
    let mut tmp_name = path.as_os_str().to_owned();
    tmp_name.push(".tmp");
    let tmp = PathBuf::from(tmp_name);
    {
        let mut f = File::create(&tmp).map_err(io(&tmp))?;
        f.write_all(&ck.bytes).map_err(io(&tmp))?;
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

/// Writes checkpoints on a thread of its own, so a slow disk never holds the loop that
/// takes them: a plant on a clock keeps its ticks and an agent its round while an fsync
/// waits behind other writes (measured here under heavy writeback: tick p99 108 ms with
/// the write in the loop). At most one checkpoint waits: a newer one replaces it (it holds
/// everything the older did), so memory stays bounded whatever the disk does.
///
/// Durability lags by one write: a crash while a checkpoint waits or is being written
/// leaves the previous one whole, as a crash just before that round would. A write that
/// failed is reported by the next [`submit`](Writer::submit) or [`flush`](Writer::flush),
/// so a daemon stops on a broken disk one checkpoint later than a write in its loop would.
pub struct Writer {
    format: String,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

#[derive(Default)]
struct Shared {
    slot: Mutex<Slot>,
    changed: Condvar,
}

#[derive(Default)]
struct Slot {
    /// The checkpoint waiting to be written.
    next: Option<Encoded>,
    /// A write is under way.
    writing: bool,
    /// The owner is gone: write what waits, then end.
    closing: bool,
    /// The first failed write not yet reported.
    error: Option<CheckpointError>,
    /// The newest round on disk.
    written: Option<u64>,
    /// Checkpoints replaced before they were written.
    superseded: u64,
}

impl Writer {
    /// Starts the writer thread for checkpoints `format` in file `path`.
    pub fn spawn(path: PathBuf, format: &str) -> Result<Self, CheckpointError> {
        let shared = Arc::new(Shared::default());
        let theirs = shared.clone();
        let name = path.clone();
        let thread = std::thread::Builder::new()
            .name("checkpoint".into())
            .spawn(move || theirs.run(&path))
            .map_err(io(&name))?;
        Ok(Self {
            format: format.to_owned(),
            shared,
            thread: Some(thread),
        })
    }

    /// Encodes `body` as the checkpoint of `round` (on this thread) and queues it for
    /// writing; returns at once, replacing a checkpoint still waiting. Fails with the
    /// error of an earlier write (reported once).
    pub fn submit<T: Serialize>(&self, round: u64, body: &T) -> Result<(), CheckpointError> {
        let ck = encode(&self.format, round, body);
        let mut slot = self.shared.lock();
        if let Some(e) = slot.error.take() {
            return Err(e);
        }
        if slot.next.replace(ck).is_some() {
            slot.superseded += 1;
        }
        self.shared.changed.notify_all();
        Ok(())
    }

    /// As [`submit`](Writer::submit), but first waits until the previous checkpoint is
    /// on disk, so none is ever replaced unwritten and durability lags by at most one
    /// checkpoint: a kill loses fewer than two intervals of rounds whatever the disk
    /// does. For a loop that may wait on the disk once in a while (an agent); a loop on
    /// a clock (the plant) uses `submit`.
    pub fn submit_in_order<T: Serialize>(
        &self,
        round: u64,
        body: &T,
    ) -> Result<(), CheckpointError> {
        let ck = encode(&self.format, round, body);
        let mut slot = self.shared.wait_idle();
        if let Some(e) = slot.error.take() {
            return Err(e);
        }
        slot.next = Some(ck);
        self.shared.changed.notify_all();
        Ok(())
    }

    /// Waits until every queued checkpoint is on disk (a daemon's last one, before it
    /// exits); fails with the error of a write not yet reported.
    pub fn flush(&self) -> Result<(), CheckpointError> {
        self.shared.wait_idle().error.take().map_or(Ok(()), Err)
    }

    /// The newest round on disk, and how many checkpoints were replaced unwritten.
    pub fn progress(&self) -> (Option<u64>, u64) {
        let slot = self.shared.lock();
        (slot.written, slot.superseded)
    }
}

impl Drop for Writer {
    /// Writes what still waits, then joins the thread (an error nobody asked for is lost:
    /// call [`flush`](Writer::flush) first to see it).
    fn drop(&mut self) {
        self.shared.lock().closing = true;
        self.shared.changed.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Slot> {
        self.slot.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The slot once nothing waits and nothing is being written, or a write failed.
    fn wait_idle(&self) -> MutexGuard<'_, Slot> {
        let mut slot = self.lock();
        while slot.error.is_none() && (slot.writing || slot.next.is_some()) {
            slot = self
                .changed
                .wait(slot)
                .unwrap_or_else(PoisonError::into_inner);
        }
        slot
    }

    fn run(&self, path: &Path) {
        let mut slot = self.lock();
        loop {
            let Some(ck) = slot.next.take() else {
                if slot.closing {
                    return;
                }
                slot = self
                    .changed
                    .wait(slot)
                    .unwrap_or_else(PoisonError::into_inner);
                continue;
            };
            slot.writing = true;
            drop(slot);
            let done = write(path, &ck);
            slot = self.lock();
            slot.writing = false;
            match done {
                Ok(()) => slot.written = Some(ck.round),
                Err(e) => {
                    // Keep the first failure; later ones are usually the same disk.
                    slot.error.get_or_insert(e);
                }
            }
            self.changed.notify_all();
        }
    }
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
        assert_eq!(newest_round(&prev_of(&p)), 299);
    }

    /// The round of the intact checkpoint `path` holds (format "x", a list of numbers).
    fn newest_round(path: &Path) -> u64 {
        match load::<Vec<f64>>(path, "x").unwrap() {
            Loaded::Found { round, .. } => round,
            Loaded::Fresh => panic!("no checkpoint at {}", path.display()),
        }
    }

    #[test]
    fn the_writer_lands_the_newest_checkpoint_and_drop_writes_what_waits() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.ckpt");
        let w = Writer::spawn(p.clone(), "x").unwrap();
        for round in 1..=50u64 {
            w.submit(round, &vec![round as f64; 32]).unwrap();
        }
        w.flush().unwrap();
        let (written, superseded) = w.progress();
        assert_eq!(written, Some(50));
        assert!(superseded < 50, "at least the last one was written");
        assert_eq!(
            load::<Vec<f64>>(&p, "x").unwrap(),
            Loaded::Found {
                round: 50,
                body: vec![50.0; 32],
                from_previous: false
            }
        );
        // The same bytes as a write on the caller's thread.
        let q = dir.path().join("s.ckpt");
        save(&q, "x", 50, &vec![50.0; 32]).unwrap();
        assert_eq!(fs::read(&p).unwrap(), fs::read(&q).unwrap());
        // Dropped right after a submit: the waiting checkpoint is still written.
        w.submit(51, &vec![1.0]).unwrap();
        drop(w);
        assert_eq!(newest_round(&p), 51);
    }

    #[test]
    fn in_order_submits_never_replace_a_checkpoint_unwritten() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("o.ckpt");
        let w = Writer::spawn(p.clone(), "x").unwrap();
        for round in 1..=30u64 {
            w.submit_in_order(round, &vec![round as f64; 256]).unwrap();
            // When the submit of `round` returns, `round - 1` is on disk.
            let (written, superseded) = w.progress();
            assert!(
                written >= Some(round - 1).filter(|&r| r > 0),
                "round {round}: {written:?}"
            );
            assert_eq!(superseded, 0);
        }
        w.flush().unwrap();
        assert_eq!(w.progress(), (Some(30), 0));
        assert_eq!(newest_round(&p), 30);
    }

    #[test]
    fn a_failed_background_write_is_reported_once() {
        let dir = tempfile::tempdir().unwrap();
        // The checkpoint's directory cannot be made: a file holds its name.
        let blocker = dir.path().join("not-a-dir");
        fs::write(&blocker, b"x").unwrap();
        let w = Writer::spawn(blocker.join("c.ckpt"), "x").unwrap();
        w.submit(1, &1u8).unwrap();
        assert!(matches!(w.flush(), Err(CheckpointError::Io { .. })));
        // Reported once; a later failure is reported by the next call.
        assert!(w.flush().is_ok());
        w.submit(2, &2u8).unwrap();
        let again = w.flush().and_then(|()| w.submit(3, &3u8));
        assert!(again.is_err(), "the second failure reaches the caller");
        assert_eq!(w.progress().0, None);
    }
}
