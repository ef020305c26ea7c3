//! The loopback layout of a `netmarl up` run: every role's zenoh endpoint, whom it dials,
//! its HTTP address, and the key set when secure.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::{Result, bail};
use protocol::NetOptions;
use protocol::net::Discovery;
use protocol::secure::Role;

/// Endpoints and ports of a loopback deployment.
#[derive(Clone, Debug)]
pub struct Layout {
    /// The plant's listen endpoint (`tcp/127.0.0.1:<base>`).
    pub plant_listen: String,
    /// Agent i's listen endpoint (`tcp/127.0.0.1:<base + 1 + i>`).
    pub agent_listen: Vec<String>,
    /// What agent i dials: the plant only with discovery on (the rest found by gossip),
    /// else the plant and every agent j > i (one dialer per edge).
    pub agent_connect: Vec<Vec<String>>,
    /// The plant's `/healthz`, `/state`, `/metrics`.
    pub plant_http: SocketAddr,
    /// Agent i's `/healthz`, `/state`, `/metrics`.
    pub agent_http: Vec<SocketAddr>,
    /// The run's key directory (`netmarl keys`) when secure: every role gets its config.
    pub keys: Option<PathBuf>,
    /// Every role's [`NetOptions::lossy_lane`] (on unless [`Self::lossy_lane`] turns it off).
    pub lossy_lane: bool,
    /// Every role's [`NetOptions::discovery`] ([`Self::discovery`]; off as built).
    pub discovery: Discovery,
}

impl Layout {
    /// The loopback layout for `n` agents: zenoh ports from `base`, HTTP ports from `http`.
    pub fn loopback(n: usize, base: u16, http: u16) -> Result<Self> {
        if base as usize + n + 1 > u16::MAX as usize || http as usize + n + 1 > u16::MAX as usize {
            bail!("ports run past 65535 for {n} agents: lower --base-port / --http-port");
        }
        let ep = |p: usize| format!("tcp/127.0.0.1:{p}");
        let plant_listen = ep(base as usize);
        let agent_listen: Vec<String> = (0..n).map(|i| ep(base as usize + 1 + i)).collect();
        let agent_connect = (0..n)
            .map(|i| {
                std::iter::once(plant_listen.clone())
                    .chain((i + 1..n).map(|j| agent_listen[j].clone()))
                    .collect()
            })
            .collect();
        let addr = |p: usize| SocketAddr::from(([127, 0, 0, 1], p as u16));
        Ok(Self {
            plant_listen,
            agent_listen,
            agent_connect,
            plant_http: addr(http as usize),
            agent_http: (0..n).map(|i| addr(http as usize + 1 + i)).collect(),
            keys: None,
            lossy_lane: false,
            discovery: Discovery::Off,
        })
    }

    /// A layout for `n` agents on one shared session: the plant's endpoint on an
    /// OS-chosen port, no agent endpoint, HTTP (if asked) on OS-chosen ports.
    pub fn shared(n: usize) -> Self {
        let any = SocketAddr::from(([127, 0, 0, 1], 0));
        Self {
            plant_listen: "tcp/127.0.0.1:0".into(),
            agent_listen: vec![String::new(); n],
            agent_connect: vec![Vec::new(); n],
            plant_http: any,
            agent_http: vec![any; n],
            keys: None,
            lossy_lane: false,
            discovery: Discovery::Off,
        }
    }

    /// Every role with the lossy lane on or off (`--lossy-lane`).
    pub fn lossy_lane(mut self, on: bool) -> Self {
        self.lossy_lane = on;
        self
    }

    /// Every role with discovery `d`: on, each agent and the dashboard dial the plant only
    /// and learn the others' locators from it (gossip); off, the explicit wiring.
    pub fn discovery(mut self, d: Discovery) -> Self {
        self.discovery = d;
        if d != Discovery::Off {
            // The plant's endpoint comes first in every list.
            self.agent_connect.iter_mut().for_each(|c| c.truncate(1));
        }
        self
    }

    /// `--lossy-lane` and `--discovery` as the layout has them, for every role started from
    /// it (explicit: an inherited NETMARL_LOSSY_LANE or NETMARL_DISCOVERY must not differ
    /// between the roles).
    pub fn mode_flags(&self) -> [&'static str; 4] {
        let lane = if self.lossy_lane { "on" } else { "off" };
        let discovery = crate::args::discovery_flag(self.discovery);
        ["--lossy-lane", lane, "--discovery", discovery]
    }

    /// The number of agents.
    pub fn n(&self) -> usize {
        self.agent_listen.len()
    }

    /// The dashboard dials the plant and, with discovery off, every agent (peers only see
    /// direct sessions; with discovery on it finds the agents by gossip).
    pub fn dashboard_net(&self) -> NetOptions {
        let agents = (self.discovery == Discovery::Off).then_some(&self.agent_listen);
        NetOptions {
            connect: std::iter::once(self.plant_listen.clone())
                .chain(agents.into_iter().flatten().cloned())
                .collect(),
            config_file: self.config(Role::Dashboard),
            lossy_lane: self.lossy_lane,
            discovery: self.discovery,
            ..NetOptions::default()
        }
    }

    /// The plant's zenoh options.
    pub fn plant_net(&self) -> NetOptions {
        NetOptions {
            listen: vec![self.plant_listen.clone()],
            config_file: self.config(Role::Plant),
            lossy_lane: self.lossy_lane,
            discovery: self.discovery,
            ..NetOptions::default()
        }
    }

    /// Agent `i`'s zenoh options.
    pub fn agent_net(&self, i: usize) -> NetOptions {
        NetOptions {
            listen: vec![self.agent_listen[i].clone()],
            connect: self.agent_connect[i].clone(),
            config_file: self.config(Role::Agent(i)),
            lossy_lane: self.lossy_lane,
            discovery: self.discovery,
            ..NetOptions::default()
        }
    }

    /// The role's zenoh config file, when secure.
    pub fn config(&self, role: Role) -> Option<PathBuf> {
        self.keys.as_deref().map(|d| role.config_file(d))
    }

    /// Who may read the roles' HTTP: the key set's reader token when secure.
    pub fn reader(&self) -> anyhow::Result<Option<runtime::http::ReaderAuth>> {
        let Some(dir) = &self.keys else {
            return Ok(None);
        };
        let digest = protocol::secure::read_http_digest(dir)?;
        Ok(Some(runtime::http::ReaderAuth::new(digest)))
    }

    /// Switches to secure: `quic/` endpoints and the key set in `keys`.
    pub fn secure(mut self, keys: PathBuf) -> Self {
        let quic = |e: &mut String| {
            if let Some(rest) = e.strip_prefix("tcp/") {
                *e = format!("quic/{rest}");
            }
        };
        quic(&mut self.plant_listen);
        self.agent_listen.iter_mut().for_each(quic);
        self.agent_connect.iter_mut().flatten().for_each(quic);
        self.keys = Some(keys);
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_dialer_per_edge() {
        let l = Layout::loopback(4, 30000, 31000).unwrap();
        assert_eq!(
            l.agent_connect[0],
            vec![
                "tcp/127.0.0.1:30000",
                "tcp/127.0.0.1:30002",
                "tcp/127.0.0.1:30003",
                "tcp/127.0.0.1:30004"
            ]
        );
        assert_eq!(l.agent_connect[3], vec!["tcp/127.0.0.1:30000"]);
        assert_eq!(l.agent_http[3], SocketAddr::from(([127, 0, 0, 1], 31004)));
        assert!(Layout::loopback(10, 65530, 1000).is_err());
        assert!(Layout::loopback(10, 1000, 65530).is_err());
    }

    #[test]
    fn with_discovery_the_agents_and_the_dashboard_dial_the_plant_only() {
        let l = Layout::loopback(4, 30000, 31000)
            .unwrap()
            .discovery(Discovery::Gossip);
        for i in 0..4 {
            assert_eq!(
                l.agent_net(i).connect,
                vec!["tcp/127.0.0.1:30000"],
                "agent {i}"
            );
            assert_eq!(l.agent_net(i).discovery, Discovery::Gossip);
        }
        assert_eq!(l.dashboard_net().connect, vec!["tcp/127.0.0.1:30000"]);
        assert_eq!(l.dashboard_net().discovery, Discovery::Gossip);
        assert_eq!(l.plant_net().discovery, Discovery::Gossip);
        let off = Layout::loopback(4, 30000, 31000)
            .unwrap()
            .discovery(Discovery::Off);
        assert_eq!(off.agent_net(0).connect.len(), 4);
        assert_eq!(off.dashboard_net().connect.len(), 5);
    }

    #[test]
    fn secure_switches_every_endpoint_to_quic_and_names_each_roles_config() {
        let l = Layout::loopback(3, 30000, 31000)
            .unwrap()
            .secure(PathBuf::from("/k"));
        let all = std::iter::once(&l.plant_listen)
            .chain(&l.agent_listen)
            .chain(l.agent_connect.iter().flatten());
        for e in all {
            assert!(e.starts_with("quic/127.0.0.1:"), "{e}");
        }
        assert_eq!(
            l.agent_net(2).config_file,
            Some(PathBuf::from("/k/agent-2.json5"))
        );
        assert_eq!(l.plant_net().listen, vec!["quic/127.0.0.1:30000"]);
        assert_eq!(l.dashboard_net().connect.len(), 4);
    }
}
