//! The network contract of netmarl, owned here and nowhere else: key expressions under a
//! run prefix, serde wire types (the per-round messages in postcard, a documented compact
//! binary format; everything else JSON, so any zenoh client can read them), the protocol
//! version, one validating decode path for every payload a peer sends (messages and
//! query replies alike) with rejections counted by reason, and the zenoh configuration
//! every process is built from.

pub mod checkpoint;
pub mod keys;
pub mod net;
pub mod secure;
pub mod spec_form;
pub mod view;
pub mod wire;

pub use keys::Keys;
pub use net::{NetOptions, SpecError, fetch_spec, router_config, zenoh_config};
pub use view::{AgentView, Counters, EdgeCounters, decode_state};
pub use wire::{
    ActionMsg, BadSpec, Command, ControlReply, ControlRequest, Deadlines, GossipMsg,
    PROTOCOL_VERSION, PlantMsg, PlantStatusMsg, Reject, RejectCounters, RewardMsg, RunSpec,
    TelemetryMsg, Timing, TimingError, Window, decode_action, decode_control, decode_control_reply,
    decode_gossip, decode_plant, decode_plant_status, decode_reward, decode_spec, decode_telemetry,
    encode, encode_round,
};
pub use zenoh;
