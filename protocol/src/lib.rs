//! The network contract of netmarl, owned here and nowhere else: key expressions under a
//! run prefix, serde wire types (the per-round messages in postcard, a documented compact
//! binary format; everything else JSON, so any zenoh client can read them), the protocol
//! version, one validating decode path with rejections counted by reason, and the zenoh
//! configuration every process is built from.

pub mod checkpoint;
pub mod keys;
pub mod net;
pub mod secure;
pub mod view;
pub mod wire;

pub use keys::Keys;
pub use net::{NetOptions, SpecError, fetch_spec, zenoh_config};
pub use view::{AgentView, Counters};
pub use wire::{
    ActionMsg, Command, ControlReply, ControlRequest, GossipMsg, PROTOCOL_VERSION, PlantMsg,
    PlantStatusMsg, Reject, RejectCounters, RewardMsg, RunSpec, TelemetryMsg, Timing, Window,
    decode_action, decode_control, decode_gossip, decode_plant, decode_plant_status, decode_reward,
    decode_telemetry, encode, encode_round,
};
pub use zenoh;
