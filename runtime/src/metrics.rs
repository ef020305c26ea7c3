//! Metric helpers over prometheus-client: values read from a view at scrape time become
//! counters and gauges of a fresh registry, rendered as OpenMetrics.

use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
pub use prometheus_client::registry::Registry;

/// The content type of what [`render`] writes (prometheus-client writes OpenMetrics:
/// counters end in `_total` and the text ends in `# EOF`).
pub const OPENMETRICS: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// Registers a counter holding `value`.
pub fn counter(reg: &mut Registry, name: &str, help: &str, value: u64) {
    let c = Counter::<u64>::default();
    c.inc_by(value);
    reg.register(name, help, c);
}

/// Registers an integer gauge holding `value`.
pub fn gauge(reg: &mut Registry, name: &str, help: &str, value: i64) {
    let g = Gauge::<i64>::default();
    g.set(value);
    reg.register(name, help, g);
}

/// Registers a float gauge holding `value`.
pub fn gauge_f64(reg: &mut Registry, name: &str, help: &str, value: f64) {
    let g = Gauge::<f64, std::sync::atomic::AtomicU64>::default();
    g.set(value);
    reg.register(name, help, g);
}

/// Registers one integer gauge per value of `label`: `values` as `(label value, gauge)`.
pub fn gauges_by(reg: &mut Registry, name: &str, help: &str, label: &str, values: &[(&str, i64)]) {
    let family = Family::<Vec<(String, String)>, Gauge>::default();
    for (value, g) in values {
        family
            .get_or_create(&vec![(label.to_owned(), (*value).to_owned())])
            .set(*g);
    }
    reg.register(name, help, family);
}

/// A histogram of durations in seconds: 0.5 ms to ~4 s in powers of two.
pub fn seconds_histogram() -> Histogram {
    Histogram::new(exponential_buckets(0.0005, 2.0, 14))
}

/// The registry as OpenMetrics text.
pub fn render(reg: &Registry) -> Result<String, std::fmt::Error> {
    let mut out = String::new();
    encode(&mut out, reg)?;
    Ok(out)
}

/// The registry as an HTTP response (500 if encoding fails).
pub fn response(reg: &Registry) -> Response {
    match render(reg) {
        Ok(text) => (StatusCode::OK, [(header::CONTENT_TYPE, OPENMETRICS)], text).into_response(),
        Err(_) => (StatusCode::INTERNAL_SERVER_ERROR, "encoding failed\n").into_response(),
    }
}

/// A metric's name and help text.
pub type Described<'a> = (&'a str, &'a str);

/// Registers one peer's edges per `label` value (`from` for an agent's neighbours, `agent`
/// for the plant's agents): the messages by outcome (delivered / late / missing), the wait
/// armed for the peer in seconds, and, when `delay` names it, the quantile of its in-time
/// delays in seconds.
pub fn edges(
    reg: &mut Registry,
    label: &str,
    edges: &std::collections::BTreeMap<usize, protocol::EdgeCounters>,
    messages: Described<'_>,
    wait: Described<'_>,
    delay: Option<Described<'_>>,
) {
    type Labels = Vec<(String, String)>;
    type FloatGauge = Gauge<f64, std::sync::atomic::AtomicU64>;
    let by_outcome = Family::<Labels, Counter<u64>>::default();
    let waits = Family::<Labels, FloatGauge>::default();
    let delays = Family::<Labels, FloatGauge>::default();
    for (peer, e) in edges {
        let peer = (label.to_owned(), peer.to_string());
        for (outcome, n) in [
            ("delivered", e.delivered),
            ("late", e.late),
            ("missing", e.missing),
        ] {
            by_outcome
                .get_or_create(&vec![
                    peer.clone(),
                    ("outcome".to_owned(), outcome.to_owned()),
                ])
                .inc_by(n);
        }
        waits
            .get_or_create(&vec![peer.clone()])
            .set(e.wait_ms / 1e3);
        delays.get_or_create(&vec![peer]).set(e.delay_p90_ms / 1e3);
    }
    reg.register(messages.0, messages.1, by_outcome);
    reg.register(wait.0, wait.1, waits);
    if let Some((name, help)) = delay {
        reg.register(name, help, delays);
    }
}
