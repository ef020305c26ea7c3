//! The network contract of netmarl: wire types, key expressions, protocol version and
//! the one validating decode path, plus the zenoh configuration shared by every process.
//!
//! Not built yet: it arrives with the networked runtime (issue 3). Only this crate will
//! own the wire; daemons depend on it, and it depends on `marl-core` for the model types.
