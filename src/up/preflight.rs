//! What `netmarl up` checks before it starts anything, so a failure is one line the user
//! can act on instead of one error per role: every port it will use is free, and every
//! role's files in the data directory belong to this run (or `--fresh` discards them).

use std::net::SocketAddr;
use std::path::Path;

use anyhow::{Result, bail};
use protocol::RunSpec;
use protocol::secure::Role;

use super::layout::Layout;

/// One port a run will listen on.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PortUse {
    /// Whose it is, e.g. `the plant's zenoh endpoint`.
    pub whose: String,
    /// What binds it.
    pub port: Port,
    /// The flag that moves it.
    pub flag: &'static str,
}

/// How a port is bound.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Port {
    /// A zenoh listen endpoint (`tcp/…`, `quic/…`, or `udp/…`: a lossy lane's).
    Zenoh(String),
    /// An HTTP server.
    Http(SocketAddr),
}

impl Port {
    /// What the line shows: the endpoint or the address.
    fn shown(&self) -> String {
        match self {
            Port::Zenoh(e) => e.clone(),
            Port::Http(a) => a.to_string(),
        }
    }

    /// Whether another process holds it now.
    fn taken(&self) -> bool {
        match self {
            Port::Zenoh(e) => runtime::session::check_free(e).is_err(),
            Port::Http(a) => std::net::TcpListener::bind(a)
                .is_err_and(|e| e.kind() == std::io::ErrorKind::AddrInUse),
        }
    }
}

/// Which roles run, and how (what decides which ports are bound).
#[derive(Clone, Copy, Debug)]
pub struct Plan {
    /// Only the plant's endpoint listens (one shared session).
    pub shared_session: bool,
    /// The roles serve `/healthz`, `/state`, `/metrics`.
    pub http: bool,
    /// The dashboard's address, when it runs.
    pub dashboard: Option<SocketAddr>,
}

/// Every port a run of `layout` binds under `plan`, in the order the line reports them:
/// with the lossy lane, each `tcp/` endpoint's UDP companion after it.
pub fn ports(layout: &Layout, plan: Plan) -> Vec<PortUse> {
    let zenoh = |whose: String, e: &str| {
        let lane = protocol::net::lane_endpoints(&[e.to_owned()], layout.lossy_lane);
        lane.into_iter()
            .map(|endpoint| {
                let whose = if endpoint.starts_with("udp/") && !e.starts_with("udp/") {
                    format!("{whose}'s lossy lane")
                } else {
                    whose.clone()
                };
                // A quic/ endpoint's lane is the same socket: show it as configured.
                let shown = if endpoint.starts_with("udp/") {
                    endpoint
                } else {
                    e.to_owned()
                };
                PortUse {
                    whose,
                    port: Port::Zenoh(shown),
                    flag: "--base-port",
                }
            })
            .collect::<Vec<_>>()
    };
    let http = |whose: String, a: SocketAddr| PortUse {
        whose,
        port: Port::Http(a),
        flag: "--http-port",
    };
    let mut out = zenoh("the plant's zenoh endpoint".into(), &layout.plant_listen);
    if !plan.shared_session {
        for (i, e) in layout.agent_listen.iter().enumerate() {
            out.extend(zenoh(format!("agent {i}'s zenoh endpoint"), e));
        }
    }
    if plan.http {
        out.push(http("the plant's HTTP status".into(), layout.plant_http));
        for (i, a) in layout.agent_http.iter().enumerate() {
            out.push(http(format!("agent {i}'s HTTP status"), *a));
        }
    }
    if let Some(addr) = plan.dashboard {
        out.push(PortUse {
            whose: "the dashboard".into(),
            port: Port::Http(addr),
            flag: "--dashboard",
        });
    }
    out
}

/// Fails with one line when any of `uses` is taken: the first taken port, whose it is,
/// how many more are taken, and the flags that move them.
pub fn check_ports(uses: &[PortUse]) -> Result<()> {
    let taken: Vec<&PortUse> = uses.iter().filter(|u| u.port.taken()).collect();
    let Some(first) = taken.first() else {
        return Ok(());
    };
    bail!("{}", taken_line(first, &taken));
}

fn taken_line(first: &PortUse, taken: &[&PortUse]) -> String {
    let mut flags: Vec<&str> = Vec::new();
    for u in taken {
        if !flags.contains(&u.flag) {
            flags.push(u.flag);
        }
    }
    let more = match taken.len() - 1 {
        0 => String::new(),
        1 => ", as is 1 more port of this run".into(),
        k => format!(", as are {k} more ports of this run"),
    };
    let flags = match flags.as_slice() {
        [one] => (*one).to_owned(),
        [init @ .., last] => format!("{} and {last}", init.join(", ")),
        [] => unreachable!("a taken port has a flag"),
    };
    format!(
        "{} ({}) is already in use{more}: is another netmarl running? Stop it, or move this run with {flags}",
        first.port.shown(),
        first.whose
    )
}

/// Claims the data directory for the plant and agents `0..n` and, when it runs, the
/// dashboard's history file `dashboard_db`, by the rules the roles apply themselves
/// (`runtime::data_dir::claim` and `claim_file`): one line naming the directory and
/// `--fresh` when a role's files are another run's; with `fresh`, every role's old files
/// go first. The roles claim again when they start (claiming is idempotent), so this only
/// moves the refusal before anything runs.
pub fn claim_all(
    dir: &Path,
    spec: &RunSpec,
    dashboard_db: Option<&Path>,
    fresh: bool,
) -> Result<()> {
    if fresh {
        remove_leftovers(dir, spec.config.n)?;
    }
    let roles = std::iter::once(Role::Plant).chain((0..spec.config.n).map(Role::Agent));
    for role in roles {
        runtime::data_dir::claim(dir, &role.name(), spec, fresh)?;
    }
    if let Some(db) = dashboard_db {
        runtime::data_dir::claim_file(db, &Role::Dashboard.name(), spec, fresh)?;
    }
    Ok(())
}

/// What `up --fresh` discards besides the files of this run's roles: agents beyond this
/// run's N (a smaller run leaves them to nobody) and `run-spec.json`, the whole-spec stamp
/// `up` kept before every role stamped its own files.
fn remove_leftovers(dir: &Path, n: usize) -> Result<()> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => bail!("cannot read {}: {e}", dir.display()),
    };
    for entry in entries {
        let path = entry?.path();
        let Some(name) = path.file_name().and_then(|f| f.to_str()) else {
            continue;
        };
        let beyond_n = name
            .strip_prefix("agent-")
            .and_then(|rest| rest.split_once('.'))
            .and_then(|(id, _)| id.parse::<usize>().ok())
            .is_some_and(|id| id >= n);
        if (beyond_n || name == "run-spec.json") && path.is_file() {
            std::fs::remove_file(&path)
                .map_err(|e| anyhow::anyhow!("cannot remove {}: {e}", path.display()))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(shared_session: bool, dashboard: Option<SocketAddr>) -> Plan {
        Plan {
            shared_session,
            http: true,
            dashboard,
        }
    }

    #[test]
    fn every_port_of_the_run_is_listed_with_its_flag() {
        let l = Layout::loopback(3, 30000, 31000).unwrap().lossy_lane(false);
        let dash = SocketAddr::from(([127, 0, 0, 1], 32000));
        let all = ports(&l, plan(false, Some(dash)));
        assert_eq!(all.len(), 4 + 4 + 1);
        assert_eq!(all.iter().filter(|u| u.flag == "--base-port").count(), 4);
        assert_eq!(all.iter().filter(|u| u.flag == "--http-port").count(), 4);
        assert_eq!(all.last().unwrap().port, Port::Http(dash));
        // One shared session: only the plant's endpoint listens.
        let shared = ports(&l, plan(true, None));
        assert_eq!(shared.iter().filter(|u| u.flag == "--base-port").count(), 1);
        assert!(shared.iter().all(|u| u.flag != "--dashboard"));
    }

    #[test]
    fn the_lossy_lane_adds_each_zenoh_ports_udp_twin() {
        let off = Layout::loopback(3, 30000, 31000).unwrap();
        let plain = ports(&off, plan(false, None));
        assert_eq!(
            plain.iter().filter(|u| u.flag == "--base-port").count(),
            4,
            "off by default: one TCP port per role"
        );
        let l = Layout::loopback(3, 30000, 31000).unwrap().lossy_lane(true);
        let zenoh = ports(&l, plan(false, None));
        let zenoh: Vec<_> = zenoh.iter().filter(|u| u.flag == "--base-port").collect();
        assert_eq!(zenoh.len(), 8);
        assert_eq!(zenoh[1].port, Port::Zenoh("udp/127.0.0.1:30000".into()));
        assert_eq!(zenoh[1].whose, "the plant's zenoh endpoint's lossy lane");
        assert_eq!(zenoh[7].port, Port::Zenoh("udp/127.0.0.1:30003".into()));
        // QUIC carries its lane in the same socket; the shared session's port 0 has none.
        let secure = Layout::loopback(3, 30000, 31000)
            .unwrap()
            .lossy_lane(true)
            .secure(std::path::PathBuf::from("/k"));
        let q = ports(&secure, plan(false, None));
        assert_eq!(q.iter().filter(|u| u.flag == "--base-port").count(), 4);
        assert_eq!(q[0].port, Port::Zenoh("quic/127.0.0.1:30000".into()));
        assert_eq!(ports(&Layout::shared(3), plan(true, None)).len(), 1 + 4);
    }

    #[test]
    fn a_taken_udp_twin_is_refused_by_name() {
        let held = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = held.local_addr().unwrap().port();
        let l = Layout::loopback(1, port, 1).unwrap().lossy_lane(true);
        let mut uses = ports(&l, plan(false, None));
        uses.truncate(2);
        let err = check_ports(&uses).unwrap_err().to_string();
        assert!(
            err.starts_with(&format!(
                "udp/127.0.0.1:{port} (the plant's zenoh endpoint's lossy lane) is already in use"
            )),
            "{err}"
        );
    }

    #[test]
    fn a_taken_port_is_one_line_naming_it_its_owner_and_the_flags() {
        let held = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let http_held = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = held.local_addr().unwrap().port();
        let l = Layout::loopback(2, port, 1).unwrap();
        let mut uses = ports(&l, plan(false, None));
        uses.retain(|u| u.flag == "--base-port");
        uses.push(PortUse {
            whose: "the dashboard".into(),
            port: Port::Http(http_held.local_addr().unwrap()),
            flag: "--dashboard",
        });
        let err = check_ports(&uses).unwrap_err().to_string();
        assert!(!err.contains('\n'), "{err}");
        assert!(
            err.starts_with(&format!(
                "tcp/127.0.0.1:{port} (the plant's zenoh endpoint) is already in use"
            )),
            "{err}"
        );
        assert!(err.contains("as is 1 more port"), "{err}");
        assert!(
            err.ends_with("move this run with --base-port and --dashboard"),
            "{err}"
        );
        drop((held, http_held));
        let free = Layout::loopback(2, port, 1).unwrap();
        let mut uses = ports(&free, plan(false, None));
        uses.retain(|u| u.flag == "--base-port");
        // Ports next to a just-released one may be held by other tests: only the plant's.
        uses.truncate(1);
        check_ports(&uses).unwrap();
    }

    #[test]
    fn claims_refuse_another_runs_files_before_anything_starts() {
        let dir = tempfile::tempdir().unwrap();
        let spec = |seed: &str| {
            crate::args::SpecArgs::from_flags(["--n", "2", "--seed", seed])
                .unwrap()
                .spec()
                .unwrap()
        };
        let db = dir.path().join("dashboard.sqlite");
        let claim = |seed, fresh| claim_all(dir.path(), &spec(seed), Some(&db), fresh);
        claim("1", false).unwrap();
        std::fs::write(dir.path().join("agent-1.ckpt"), b"x").unwrap();
        // Agent 7 of an earlier, larger run, and a file that only looks like an agent's.
        std::fs::write(dir.path().join("agent-7.ckpt"), b"x").unwrap();
        std::fs::write(dir.path().join("agent-x.notes"), b"x").unwrap();
        std::fs::write(&db, b"x").unwrap();
        std::fs::write(dir.path().join("run-spec.json"), b"{}").unwrap();
        std::fs::write(dir.path().join("dashboard.token"), b"t").unwrap();
        claim("1", false).unwrap();
        let err = claim("2", false).unwrap_err().to_string();
        assert!(
            err.contains(&dir.path().display().to_string()) && err.contains("--fresh"),
            "{err}"
        );
        assert!(err.contains("seed 1 -> 2"), "{err}");
        claim("2", true).unwrap();
        assert!(!dir.path().join("agent-1.ckpt").exists());
        assert!(
            !dir.path().join("agent-7.ckpt").exists(),
            "agents beyond N go"
        );
        assert!(dir.path().join("agent-x.notes").exists());
        assert!(!db.exists(), "the other run's history goes");
        assert!(!dir.path().join("run-spec.json").exists());
        // The token is up's, written every start, not part of the dashboard's history.
        assert!(dir.path().join("dashboard.token").exists());
        claim("2", false).unwrap();
        // Without the dashboard its history is not claimed.
        std::fs::write(&db, b"x").unwrap();
        claim_all(dir.path(), &spec("2"), None, false).unwrap();
    }
}
