//! `netmarl healthcheck`: container healthchecks without curl.

use std::io::{Read, Write};
use std::net::SocketAddr;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;

/// `netmarl healthcheck`.
#[derive(Debug, Args)]
pub struct HealthcheckArgs {
    /// Address of the HTTP endpoint.
    #[arg(default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    /// Path asked.
    #[arg(long, default_value = "/healthz")]
    path: String,
    /// Give up after this many milliseconds.
    #[arg(long, default_value_t = 2000)]
    timeout_ms: u64,
}

/// GET `path` on `addr`; success when it answers 200.
pub fn healthcheck(args: HealthcheckArgs) -> Result<ExitCode> {
    let timeout = Duration::from_millis(args.timeout_ms);
    let mut s = std::net::TcpStream::connect_timeout(&args.addr, timeout)
        .with_context(|| format!("cannot connect to {}", args.addr))?;
    s.set_read_timeout(Some(timeout))?;
    s.set_write_timeout(Some(timeout))?;
    write!(
        s,
        "GET {} HTTP/1.0\r\nHost: {}\r\n\r\n",
        args.path, args.addr
    )?;
    let mut head = [0u8; 64];
    let n = s.read(&mut head).context("no answer")?;
    let line = String::from_utf8_lossy(&head[..n]);
    let status = line.split_whitespace().nth(1).unwrap_or("");
    if status == "200" {
        Ok(ExitCode::SUCCESS)
    } else {
        eprintln!(
            "unhealthy: {} answered {:?}",
            args.addr,
            line.lines().next().unwrap_or("")
        );
        Ok(ExitCode::FAILURE)
    }
}
