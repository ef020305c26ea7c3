//! The axum dashboard: REST status and agent-state API, Prometheus metrics, live page.
//!
//! Not built yet: it arrives with the dashboard issue (issue 4).
