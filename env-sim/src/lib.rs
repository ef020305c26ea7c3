//! The plant service standing in for the hardware: drives `marl_core::env::Plant`,
//! collects actions, publishes observations and each agent's private reward.
//!
//! Not built yet: it arrives with the networked runtime (issue 3).
