//! One agent = one zenoh peer: drives `marl_core::Agent` from network events
//! (observation, private reward, neighbours' gossip) and publishes its action and gossip.
//!
//! Not built yet: it arrives with the networked runtime (issue 3).
