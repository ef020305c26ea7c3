//! `netmarl dashboard`: the REST API, Prometheus metrics, history and the live page, and
//! the bearer token of its mutating endpoints (also written by `netmarl up`).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use protocol::NetOptions;

use super::{runtime, shutdown_signal};
use crate::args::{HttpAuthArgs, NetArgs};

/// Where the dashboard listens unless told otherwise.
pub const DEFAULT_DASHBOARD: &str = "127.0.0.1:18000";

/// The environment variable that holds the token (it wins over any file).
const TOKEN_ENV: &str = "NETMARL_DASHBOARD_TOKEN";

/// `netmarl dashboard`.
#[derive(Debug, Args)]
pub struct DashboardArgs {
    /// Run id.
    #[arg(long, default_value = "default", env = "NETMARL_RUN")]
    run: String,
    #[command(flatten)]
    net: NetArgs,
    /// HTTP address of the API and the page (keep it on 127.0.0.1 unless a proxy guards it).
    #[arg(long, default_value = DEFAULT_DASHBOARD, env = "NETMARL_DASHBOARD_ADDR")]
    http: SocketAddr,
    #[command(flatten)]
    http_auth: HttpAuthArgs,
    /// History database (SQLite); curves survive a restart.
    #[arg(
        long,
        default_value = "netmarl-data/dashboard.sqlite",
        env = "NETMARL_DASHBOARD_DB"
    )]
    db: PathBuf,
    /// Keep no history (no database file).
    #[arg(long)]
    no_history: bool,
    /// Discard a history of another run instead of refusing it.
    #[arg(long)]
    fresh: bool,
    /// Rows kept per history series (oldest dropped first).
    #[arg(long, default_value_t = 100_000)]
    retention: u64,
    /// File holding the bearer token of the mutating endpoints (pause, resume).
    #[arg(long, env = "NETMARL_DASHBOARD_TOKEN_FILE")]
    token_file: Option<PathBuf>,
    /// How long to wait for the plant's run spec, seconds.
    #[arg(long, default_value_t = 60)]
    spec_timeout_s: u64,
}

/// Runs the dashboard until a shutdown signal.
pub fn dashboard(args: DashboardArgs) -> Result<ExitCode> {
    let token = read_token(args.token_file.as_deref())?;
    if token.is_none() {
        eprintln!("note: no token ({TOKEN_ENV} or --token-file): pause/resume answer 401");
    }
    let mut opts = options(
        &args.run,
        args.net.options(),
        args.http,
        (!args.no_history).then_some(args.db),
        token,
    );
    opts.reader = args.http_auth.reader(&args.net)?;
    opts.retention = args.retention;
    opts.fresh = args.fresh;
    opts.spec_timeout = Duration::from_secs(args.spec_timeout_s);
    println!("dashboard: http://{}/", args.http);
    runtime()?
        .block_on(dashboard::run(opts, shutdown_signal()))
        .context("dashboard failed")?;
    Ok(ExitCode::SUCCESS)
}

/// The dashboard's options for run `run`, everything else at its default.
pub fn options(
    run: &str,
    net: NetOptions,
    http: SocketAddr,
    db: Option<PathBuf>,
    token: Option<String>,
) -> dashboard::DashboardOptions {
    dashboard::DashboardOptions {
        net,
        db,
        token,
        ..dashboard::DashboardOptions::new(run, http)
    }
}

/// Whether the token comes from the environment (then no file is written or read).
pub fn token_from_env() -> bool {
    std::env::var(TOKEN_ENV).is_ok_and(|t| !t.trim().is_empty())
}

/// The bearer token: `NETMARL_DASHBOARD_TOKEN`, else the first line of `file`.
pub fn read_token(file: Option<&Path>) -> Result<Option<String>> {
    if let Ok(t) = std::env::var(TOKEN_ENV)
        && !t.trim().is_empty()
    {
        return Ok(Some(t.trim().to_owned()));
    }
    let Some(file) = file else { return Ok(None) };
    let text = std::fs::read_to_string(file)
        .with_context(|| format!("cannot read the token file {}", file.display()))?;
    let token = text.lines().next().unwrap_or("").trim().to_owned();
    if token.len() < 16 {
        bail!(
            "the token in {} is shorter than 16 characters",
            file.display()
        );
    }
    Ok(Some(token))
}

/// Writes a fresh random token to `dir/dashboard.token` (mode 0600, replacing the last
/// one: a token lives as long as one `netmarl up`). Returns the file.
pub fn write_token(dir: &Path) -> Result<PathBuf> {
    use rand::Rng;
    use std::io::Write;
    let path = dir.join("dashboard.token");
    let token: String = (0..32)
        .map(|_| format!("{:x}", rand::rng().random_range(0..16u8)))
        .collect();
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create(true).truncate(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut opts, 0o600);
    let mut f = opts
        .open(&path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    writeln!(f, "{token}").with_context(|| format!("cannot write {}", path.display()))?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_written_token_is_read_back_and_a_short_one_is_refused() {
        if token_from_env() {
            return; // the environment wins over any file
        }
        let dir = tempfile::tempdir().unwrap();
        let file = write_token(dir.path()).unwrap();
        let token = read_token(Some(&file)).unwrap().unwrap();
        assert_eq!(token.len(), 32);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&file).unwrap().permissions().mode();
            assert_eq!(mode & 0o077, 0, "owner-only: {mode:o}");
        }
        std::fs::write(&file, "short\n").unwrap();
        let err = read_token(Some(&file)).unwrap_err().to_string();
        assert!(err.contains("shorter than 16"), "{err}");
        assert_eq!(read_token(None).unwrap(), None);
    }
}
