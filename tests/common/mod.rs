//! Helpers shared by the multi-process test binaries: free ports, a tiny HTTP client,
//! bounded waits and role processes that can be killed and restarted.
#![allow(dead_code)]

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use serde_json::Value;

/// The binary under test.
pub const EXE: &str = env!("CARGO_BIN_EXE_netmarl");

/// A free block of `count` ports on every address in `ips`, TCP and UDP (checked by
/// binding: QUIC and the lossy lane's `udp/` twin of a `tcp/` endpoint bind UDP), below
/// Linux's ephemeral range (32768-60999): there, an outgoing connection of the run itself
/// could take a port between this check and the role's bind.
pub fn free_ports(ips: &[[u8; 4]], count: u16) -> u16 {
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let offset = (std::process::id() * 211) % 12_000;
    loop {
        let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        assert!(k < 500, "no free port block");
        let base = (20_000 + (offset + k * 97) % 12_000) as u16;
        let all_free = (0..count).all(|p| {
            ips.iter().all(|ip| {
                let addr = SocketAddr::from((*ip, base + p));
                std::net::TcpListener::bind(addr).is_ok() && std::net::UdpSocket::bind(addr).is_ok()
            })
        });
        if all_free {
            return base;
        }
    }
}

/// `GET path`: the body when it answers 200.
pub fn http_get(addr: SocketAddr, path: &str) -> Option<String> {
    http(addr, "GET", path, &[], b"").and_then(|(status, body)| (status == 200).then_some(body))
}

/// The bit patterns of a JSON array of numbers (exact float comparisons).
pub fn bits(v: &Value) -> Vec<u64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap().to_bits())
        .collect()
}

pub fn state(addr: SocketAddr) -> Option<Value> {
    state_as(addr, None)
}

/// `/state` as JSON, presenting `token` (a secure run's reader token) when given.
pub fn state_as(addr: SocketAddr, token: Option<&str>) -> Option<Value> {
    let auth = token.map(|t| format!("Bearer {t}"));
    let headers: Vec<(&str, &str)> = auth.iter().map(|a| ("Authorization", a.as_str())).collect();
    let (status, body) = http(addr, "GET", "/state", &headers, b"")?;
    (status == 200).then_some(())?;
    serde_json::from_str(&body).ok()
}

pub fn wait_for<T>(what: &str, timeout: Duration, f: impl FnMut() -> Option<T>) -> T {
    wait_or(what, timeout, f, String::new)
}

/// [`wait_for`], with `context()` (logs, say) in the timeout's panic message.
pub fn wait_or<T>(
    what: &str,
    timeout: Duration,
    mut f: impl FnMut() -> Option<T>,
    context: impl Fn() -> String,
) -> T {
    let started = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            started.elapsed() < timeout,
            "timed out after {timeout:?} waiting for {what}\n{}",
            context()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// One role process that can be killed and started again with the same arguments.
pub struct Proc {
    pub args: Vec<String>,
    pub child: Option<Child>,
    pub log: PathBuf,
    pub out: PathBuf,
    /// Run as this user id (and group id), from this copy of the binary.
    pub as_user: Option<(u32, PathBuf)>,
}

impl Proc {
    pub fn start(args: Vec<String>, log: PathBuf) -> Self {
        Self::start_as(args, log, None)
    }

    /// Like [`Self::start`], as user id `uid` when given, so that iptables' `owner`
    /// match can tell this process's packets from others' on the same address. The
    /// binary is run from a copy beside `log` (the build directory may not be readable
    /// by that user), whose directory must let the user create files.
    pub fn start_as(args: Vec<String>, log: PathBuf, uid: Option<u32>) -> Self {
        let out = log.with_extension("out");
        let as_user = uid.map(|uid| {
            let exe = log.with_file_name("netmarl-as-user");
            if !exe.exists() {
                std::fs::copy(EXE, &exe).expect("copy the binary for another user");
            }
            (uid, exe)
        });
        let mut p = Self {
            args,
            child: None,
            log,
            out,
            as_user,
        };
        p.spawn();
        p
    }
    pub fn spawn(&mut self) {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.log)
            .unwrap();
        let out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.out)
            .unwrap();
        let mut cmd = match &self.as_user {
            Some((uid, exe)) => {
                use std::os::unix::process::CommandExt;
                let mut c = Command::new(exe);
                c.uid(*uid).gid(*uid);
                c
            }
            None => Command::new(EXE),
        };
        let child = cmd
            .args(&self.args)
            .env("RUST_LOG", protocol::secure::DEFAULT_LOG_FILTER)
            .stdout(out)
            .stderr(log)
            .spawn()
            .unwrap();
        self.child = Some(child);
    }
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.kill().unwrap();
            c.wait().unwrap();
        }
    }
    pub fn terminate(&mut self) -> Option<std::process::ExitStatus> {
        let mut c = self.child.take()?;
        Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status()
            .unwrap();
        let started = Instant::now();
        loop {
            if let Some(s) = c.try_wait().unwrap() {
                return Some(s);
            }
            if started.elapsed() > Duration::from_secs(20) {
                c.kill().ok();
                return c.wait().ok();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    /// Waits for the process to exit and returns the last JSON line it printed.
    pub fn finish(&mut self, timeout: Duration) -> Value {
        let mut c = self.child.take().expect("running");
        let started = Instant::now();
        let status = loop {
            if let Some(s) = c.try_wait().unwrap() {
                break s;
            }
            assert!(
                started.elapsed() < timeout,
                "{:?} did not finish within {timeout:?}",
                self.args.first()
            );
            std::thread::sleep(Duration::from_millis(50));
        };
        assert!(
            status.success(),
            "{:?} exited with {status}",
            self.args.first()
        );
        let text = std::fs::read_to_string(&self.out).unwrap();
        serde_json::from_str(text.lines().last().expect("a final line")).unwrap()
    }
    pub fn alive(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| c.try_wait().unwrap().is_none())
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.kill().ok();
            c.wait().ok();
        }
    }
}

/// One HTTP/1.0 request: `(status, body)`, or none when the server is unreachable.
pub fn http(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &[u8],
) -> Option<(u16, String)> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_millis(500)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    let mut req = format!(
        "{method} {path} HTTP/1.0\r\nHost: x\r\nContent-Length: {}\r\n",
        body.len()
    );
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    s.write_all(req.as_bytes()).ok()?;
    // The server may answer (413) before reading the whole body: ignore a failed write.
    let _ = s.write_all(body);
    let mut buf = Vec::new();
    let _ = s.read_to_end(&mut buf);
    let text = String::from_utf8_lossy(&buf).into_owned();
    let (head, body) = text.split_once("\r\n\r\n")?;
    let status = head.split_whitespace().nth(1)?.parse().ok()?;
    Some((status, body.to_owned()))
}

/// `GET path` as JSON, when it answers 200.
pub fn get_json(addr: SocketAddr, path: &str) -> Option<Value> {
    serde_json::from_str(&http_get(addr, path)?).ok()
}

/// The lines of a role's log that a clean run must not print: tracing's `ERROR` and
/// `WARN` levels (in the level column, colour codes or not) and `error:` lines of `main`.
pub fn problems(log: &str) -> Vec<String> {
    log.lines()
        .filter(|l| {
            l.starts_with("error:")
                || l.split_whitespace()
                    .take(2)
                    .any(|w| w.contains("ERROR") || w.contains("WARN"))
        })
        .map(str::to_owned)
        .collect()
}

/// Sends `signal` (`TERM`, `INT`) to `pid`, or to process group `-pid` when `group`.
pub fn signal(pid: u32, signal: &str, group: bool) {
    let target = if group {
        format!("-{pid}")
    } else {
        pid.to_string()
    };
    let status = Command::new("kill")
        .args([&format!("-{signal}"), "--", &target])
        .status()
        .unwrap();
    assert!(status.success(), "kill -{signal} {target}");
}

/// Waits up to `timeout` for `child` to exit; kills it and panics past the deadline.
pub fn wait_exit(child: &mut Child, what: &str, timeout: Duration) -> std::process::ExitStatus {
    let started = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if started.elapsed() > timeout {
            child.kill().ok();
            child.wait().ok();
            panic!("{what} did not exit within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

impl Proc {
    /// Sends `sig` to the process and waits (bounded) for its exit status.
    pub fn stop_with(&mut self, sig: &str) -> std::process::ExitStatus {
        let mut c = self.child.take().expect("running");
        signal(c.id(), sig, false);
        wait_exit(&mut c, &self.args[0], Duration::from_secs(30))
    }

    /// The process's log (stderr) so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}
