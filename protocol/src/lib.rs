//! The network contract of netmarl, owned here and nowhere else: key expressions under a
//! run prefix, serde wire types (JSON, so any zenoh client can read them), the protocol
//! version, one validating decode path with rejections counted by reason, and the zenoh
//! configuration every process is built from.

pub mod checkpoint;
pub mod keys;
pub mod net;
pub mod wire;

pub use keys::Keys;
pub use net::{NetOptions, zenoh_config};
pub use wire::{
    ActionMsg, GossipMsg, PROTOCOL_VERSION, PlantMsg, Reject, RejectCounters, RewardMsg, RunSpec,
    TelemetryMsg, Timing, Window, decode_action, decode_gossip, decode_plant, decode_reward,
    encode,
};
pub use zenoh;
