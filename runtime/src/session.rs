//! A daemon's zenoh session: its own, or the one an embedded run shares between roles.

use std::time::Duration;

use protocol::NetOptions;
use protocol::net::Discovery;
use protocol::zenoh;
use protocol::zenoh::internal::runtime::{Runtime, RuntimeBuilder};

use crate::error::{RuntimeError, ZenohResult};

/// Where a daemon's zenoh session comes from.
#[derive(Clone, Debug)]
pub enum Network {
    /// A session of its own, opened from these options and closed at the daemon's end.
    Own(NetOptions),
    /// The session every role of an embedded run shares: left open, the run closes it.
    Shared(zenoh::Session),
}

impl From<NetOptions> for Network {
    fn from(net: NetOptions) -> Self {
        Self::Own(net)
    }
}

/// The session a daemon runs on, and whether closing it is the daemon's job.
#[derive(Debug)]
pub struct SessionHandle {
    session: zenoh::Session,
    owned: bool,
    /// With discovery on: the zenoh runtime the session was built on (closed after the
    /// session) and the loop dialing lost gossip peers again ([`crate::redial`]).
    own_runtime: Option<(Runtime, tokio::task::JoinHandle<()>)>,
}

impl SessionHandle {
    /// Shares `shared` (an embedded run's session, closed by the run) or opens one from
    /// `net`, first checking that every listen endpoint is free (with the lossy lane, the
    /// UDP companion of a `tcp/` endpoint too: [`protocol::net::lane_endpoints`]).
    pub async fn open(
        net: &NetOptions,
        shared: Option<&zenoh::Session>,
    ) -> Result<Self, RuntimeError> {
        if let Some(s) = shared {
            return Ok(Self {
                session: s.clone(),
                owned: false,
                own_runtime: None,
            });
        }
        for configured in &net.listen {
            let lane =
                protocol::net::lane_endpoints(std::slice::from_ref(configured), net.lossy_lane);
            for endpoint in lane {
                if check_free(&endpoint).is_err() {
                    let endpoint = if endpoint.starts_with("udp/")
                        && !configured.starts_with("udp/")
                    {
                        format!(
                            "{endpoint} (the lossy lane beside {configured}; --lossy-lane off goes without it)"
                        )
                    } else {
                        configured.clone()
                    };
                    return Err(RuntimeError::PortInUse { endpoint });
                }
            }
        }
        let config = protocol::zenoh_config(net)?;
        if net.discovery == Discovery::Off {
            let session = zenoh::open(config).await.zenoh("open a session")?;
            return Ok(Self {
                session,
                owned: true,
                own_runtime: None,
            });
        }
        if net.connect.len() > 1 {
            tracing::warn!(
                endpoints = net.connect.len(),
                "discovery is on and several endpoints are dialed: discovery dials the peers it finds too, and a pair that both sides dial can be left split; give one rendezvous (the plant's or a router's locator), or --discovery off for an explicit endpoint list"
            );
        }
        // Discovery on: the session is built on a runtime of our own, as `zenoh::open`
        // does inside (build, init the session on it, start), so that lost gossip peers
        // can be dialed again through it.
        let mut runtime = RuntimeBuilder::new(config)
            .build()
            .await
            .zenoh("build the zenoh runtime")?;
        let session = zenoh::session::init(runtime.clone().into())
            .await
            .zenoh("open a session")?;
        runtime.start().await.zenoh("start the zenoh runtime")?;
        let configured = protocol::net::lane_endpoints(&net.connect, net.lossy_lane);
        let redial = tokio::spawn(crate::redial::run(
            session.clone(),
            runtime.clone(),
            configured,
            Duration::from_millis(net.lease_ms),
        ));
        Ok(Self {
            session,
            owned: true,
            own_runtime: Some((runtime, redial)),
        })
    }

    /// The session `network` names: the shared one, or a new one (see [`Self::open`]).
    pub async fn connect(network: &Network) -> Result<Self, RuntimeError> {
        match network {
            Network::Own(net) => Self::open(net, None).await,
            Network::Shared(s) => Self::open(&NetOptions::default(), Some(s)).await,
        }
    }

    /// The session.
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Closes the session if the daemon opened it (a shared one belongs to its run).
    /// Call it after every publisher, subscriber, queryable and token is undeclared.
    pub async fn close(self) -> Result<(), RuntimeError> {
        if let Some((_, redial)) = &self.own_runtime {
            redial.abort();
        }
        if self.owned {
            self.session.close().await.zenoh("close the session")?;
        }
        if let Some((runtime, _)) = self.own_runtime {
            runtime.close().await.zenoh("close the zenoh runtime")?;
        }
        Ok(())
    }
}

/// Fails with [`RuntimeError::PortInUse`] when `endpoint` (`tcp/host:port`,
/// `udp/host:port` or `quic/host:port`, zenoh options after `?` or `#` ignored) names a
/// port another process holds. Port 0, other protocols and names that do not resolve are left to zenoh.
pub fn check_free(endpoint: &str) -> Result<(), RuntimeError> {
    let Some((proto, rest)) = endpoint.split_once('/') else {
        return Ok(());
    };
    let addr = rest.split(['?', '#']).next().unwrap_or(rest);
    let Ok(addr) = addr.parse::<std::net::SocketAddr>() else {
        return Ok(());
    };
    if addr.port() == 0 {
        return Ok(());
    }
    let taken = match proto {
        "tcp" => std::net::TcpListener::bind(addr).is_err_and(in_use),
        "quic" | "udp" => std::net::UdpSocket::bind(addr).is_err_and(in_use),
        _ => false,
    };
    if taken {
        return Err(RuntimeError::PortInUse {
            endpoint: endpoint.to_owned(),
        });
    }
    Ok(())
}

fn in_use(e: std::io::Error) -> bool {
    e.kind() == std::io::ErrorKind::AddrInUse
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_taken_port_is_named_and_a_free_one_passes() {
        let held = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = held.local_addr().unwrap().port();
        let endpoint = format!("tcp/127.0.0.1:{port}#bind=127.0.0.1:{port}");
        let err = check_free(&endpoint).unwrap_err();
        assert!(
            err.to_string().starts_with(&endpoint) && err.to_string().contains("in use"),
            "{err}"
        );
        drop(held);
        check_free(&endpoint).unwrap();
        check_free("tcp/127.0.0.1:0").unwrap();
        check_free("tcp/localhost:7447").unwrap();
    }

    #[test]
    fn a_taken_udp_port_blocks_quic() {
        let held = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = held.local_addr().unwrap().port();
        assert!(check_free(&format!("quic/127.0.0.1:{port}")).is_err());
        assert!(check_free(&format!("tcp/127.0.0.1:{port}")).is_ok());
    }

    #[test]
    fn the_lossy_lanes_udp_port_is_checked_before_a_session_opens() {
        let held = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = held.local_addr().unwrap().port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let net = NetOptions {
            listen: vec![endpoint],
            lossy_lane: true,
            ..NetOptions::default()
        };
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let err = rt.block_on(SessionHandle::open(&net, None)).unwrap_err();
        assert!(
            err.to_string().starts_with(&format!(
                "udp/127.0.0.1:{port} (the lossy lane beside tcp/127.0.0.1:{port}; --lossy-lane off"
            )),
            "{err}"
        );
    }
}
