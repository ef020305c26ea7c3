//! The dashboard against a real run: `netmarl up --no-dashboard` (plant and agents,
//! embedded) and `netmarl dashboard` as its own process, so it can be killed and started
//! again. Every value the dashboard reports is checked against the agents' own `/state`;
//! the history of another run spec is refused, and `--fresh` discards it. Every wait is
//! bounded; no assertion is on speed.

use std::net::SocketAddr;
use std::time::Duration;

use serde_json::Value;

mod common;
use common::{
    Proc, bits, free_ports, get_json, http, problems, state, wait_exit, wait_for, wait_or,
};

const N: usize = 6;
const TOKEN: &str = "test-token-0123456789abcdef";

fn auth() -> String {
    format!("Bearer {TOKEN}")
}

#[test]
fn the_dashboard_reports_what_the_agents_report_and_keeps_history_across_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let base = free_ports(&[[127, 0, 0, 1]], N as u16 + 1);
    let http_base = free_ports(&[[127, 0, 0, 1]], N as u16 + 2);
    let dash: SocketAddr = ([127, 0, 0, 1], http_base + N as u16 + 1).into();
    let agent_http: Vec<SocketAddr> = (0..N)
        .map(|i| ([127, 0, 0, 1], http_base + 1 + i as u16).into())
        .collect();
    let plant_http: SocketAddr = ([127, 0, 0, 1], http_base).into();
    let s = |x: &dyn ToString| x.to_string();
    let mut up = Proc::start(
        vec![
            s(&"up"),
            s(&"--n"),
            s(&N),
            s(&"--fresh"),
            s(&"--no-dashboard"),
            s(&"--data-dir"),
            d.join("run").display().to_string(),
            s(&"--base-port"),
            s(&base),
            s(&"--http-port"),
            s(&http_base),
        ],
        d.join("up.log"),
    );
    std::fs::write(d.join("token"), format!("{TOKEN}\n")).unwrap();
    let mut dash_args = vec![
        s(&"dashboard"),
        s(&"--http"),
        s(&dash),
        s(&"--db"),
        d.join("hist")
            .join("dashboard.sqlite")
            .display()
            .to_string(),
        s(&"--token-file"),
        d.join("token").display().to_string(),
    ];
    // The plant's locator only: the dashboard finds the agents by discovery (the default).
    dash_args.push(s(&"--connect"));
    dash_args.push(format!("tcp/127.0.0.1:{base}"));
    let mut dashboard = Proc::start(dash_args.clone(), d.join("dashboard.log"));
    let logs = || {
        let mut out = String::new();
        for f in ["up.log", "dashboard.log"] {
            out += &format!(
                "--- {f}\n{}\n",
                std::fs::read_to_string(d.join(f)).unwrap_or_default()
            );
        }
        out
    };

    // 1. The run is under way and every agent is seen.
    let run = wait_for(
        "the dashboard to see round 300",
        Duration::from_secs(90),
        || {
            get_json(dash, "/api/v1/run").filter(|r| {
                r["round"].as_u64().unwrap_or(0) >= 300
                    && r["agents_alive"] == N
                    && r["plant_alive"] == true
            })
        },
    );
    assert_eq!(run["n"], N);
    assert_eq!(run["agents_expected"], N);
    assert_eq!(run["spec"]["agents"]["n"], N);
    assert!(run["reward"]["window"].as_f64().unwrap().is_finite());

    // 2. Pause (with the token): the whole run holds still, so values can be compared exactly.
    let (code, body) = http(
        dash,
        "POST",
        "/api/v1/run/pause",
        &[("Authorization", &auth())],
        b"",
    )
    .expect("dashboard answers");
    assert_eq!(code, 200, "{body}\n{}", logs());
    let reply: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(reply["paused"], true);
    let frozen = wait_for("the run to hold still", Duration::from_secs(20), || {
        let a = get_json(dash, "/api/v1/agents")?;
        std::thread::sleep(Duration::from_millis(300));
        let b = get_json(dash, "/api/v1/agents")?;
        let rounds = |v: &Value| -> Vec<Value> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|r| r["round"].clone())
                .collect()
        };
        let run = get_json(dash, "/api/v1/run")?;
        (run["paused"] == true && rounds(&a) == rounds(&b)).then_some(b)
    });
    let rows = frozen.as_array().unwrap();
    assert_eq!(rows.len(), N);
    let plant = state(plant_http).unwrap();
    let run = get_json(dash, "/api/v1/run").unwrap();
    assert_eq!(run["round"], plant["round"]);
    assert_eq!(run["reward"]["window"], plant["mean_reward_window"]);
    assert_eq!(run["reward"]["running"], plant["mean_reward_running"]);
    assert_eq!(run["s"], plant["s"]);
    let topo = get_json(dash, "/api/v1/topology").unwrap();
    assert_eq!(topo["nodes"].as_array().unwrap().len(), N);
    // Nothing is cut: every intended edge of the shown round is live, and they are the
    // edges of the run's schedule for that round.
    let shown: Vec<[u64; 2]> = topo["edges"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            assert_eq!(e["state"], "live", "{e}");
            [e["a"].as_u64().unwrap(), e["b"].as_u64().unwrap()]
        })
        .collect();
    let intended: Vec<[u64; 2]> = serde_json::from_value(topo["intended"].clone()).unwrap();
    assert_eq!(shown, intended, "round {}", topo["round"]);
    for i in 0..N {
        let own = state(agent_http[i]).unwrap();
        let row = &rows[i];
        assert_eq!(row["id"], i);
        assert_eq!(row["alive"], true);
        let (r_row, r_own) = (
            row["round"].as_u64().unwrap(),
            own["round"].as_u64().unwrap(),
        );
        assert!(
            r_row.abs_diff(r_own) <= 1,
            "agent {i}: dashboard round {r_row}, own {r_own}"
        );
        assert_eq!(row["steps"], own["steps"], "agent {i}");
        assert_eq!(row["mu"], own["mu"], "agent {i}");
        assert_eq!(row["neighbours"], own["neighbours"], "agent {i}");
        assert_eq!(row["q_probe"], own["q_probe"], "agent {i}");
        // The live fetch from the agent's queryable is its state, bit for bit.
        let live = get_json(dash, &format!("/api/v1/agents/{i}")).unwrap();
        assert_eq!(live["round"], own["round"]);
        assert_eq!(bits(&live["theta"]), bits(&own["theta"]), "agent {i} theta");
        assert_eq!(bits(&live["w"]), bits(&own["w"]), "agent {i} w");
        assert_eq!(live["weights"], own["weights"]);
        // The polled counters catch up with the agent's (one poll per second).
        wait_for(
            "the state poll to catch up",
            Duration::from_secs(10),
            || {
                let rows = get_json(dash, "/api/v1/agents")?;
                let row = &rows[i];
                (row["gossip_sent"] == own["counters"]["gossip_sent"]
                    && row["gossip_received"] == own["counters"]["gossip_received"]
                    && row["checkpoint_round"] == own["checkpoint_round"])
                    .then_some(())
            },
        );
        // The per-edge totals are the agent's own: each neighbour's gossip, delivered,
        // late and missing, as agent i counted it. The edge window is fed by the state
        // polls only (the live fetch above refreshed the agent's row, not the window), so
        // an edge shows once a poll has seen it: wait for that poll.
        let own_edges = own["edges"].as_object().unwrap();
        let edges = wait_or(
            "the edge window to hold agent i's edges",
            Duration::from_secs(10),
            || {
                let edges = get_json(dash, "/api/v1/edges")?;
                let listed = edges["edges"].as_array()?;
                own_edges
                    .keys()
                    .all(|j| {
                        let j: usize = j.parse().unwrap();
                        listed.iter().any(|e| e["from"] == j && e["to"] == i)
                    })
                    .then_some(edges)
            },
            || format!("agent {i}'s own edges: {}", own["edges"]),
        );
        for (j, counts) in own_edges {
            let j: usize = j.parse().unwrap();
            let e = edges["edges"]
                .as_array()
                .unwrap()
                .iter()
                .find(|e| e["from"] == j && e["to"] == i)
                .expect("waited for above");
            for field in ["delivered", "late", "missing"] {
                assert_eq!(e["total"][field], counts[field], "{j} -> {i} {field}: {e}");
            }
        }
        // Every neighbour it mixed shows as heard on the right edge of the graph.
        for j in own["neighbours"].as_array().unwrap() {
            let j = j.as_u64().unwrap() as usize;
            let (a, b) = (i.min(j), i.max(j));
            let e = topo["edges"]
                .as_array()
                .unwrap()
                .iter()
                .find(|e| e["a"] == a && e["b"] == b)
                .unwrap_or_else(|| panic!("edge {a}-{b} missing: {topo}"));
            let heard = if i == a {
                &e["a_heard_b"]
            } else {
                &e["b_heard_a"]
            };
            assert_eq!(heard, true, "{i} heard {j}: {e}");
        }
    }

    // 3. Resume: rounds advance again.
    let (code, body) = http(
        dash,
        "POST",
        "/api/v1/run/resume",
        &[("Authorization", &auth())],
        b"",
    )
    .unwrap();
    assert_eq!(code, 200, "{body}");
    let paused_at = run["round"].as_u64().unwrap();
    wait_for(
        "rounds to advance after resume",
        Duration::from_secs(20),
        || {
            get_json(dash, "/api/v1/run").filter(|r| {
                r["paused"] == false && r["round"].as_u64().unwrap_or(0) > paused_at + 50
            })
        },
    );

    // 4. Errors: unknown agent, no token, wrong token, oversize body.
    let (code, body) = http(dash, "GET", "/api/v1/agents/99", &[], b"").unwrap();
    assert_eq!(code, 404);
    assert!(serde_json::from_str::<Value>(&body).unwrap()["error"].is_string());
    let (code, _) = http(dash, "POST", "/api/v1/run/pause", &[], b"").unwrap();
    assert_eq!(code, 401);
    let (code, _) = http(
        dash,
        "POST",
        "/api/v1/run/pause",
        &[("Authorization", "Bearer nope")],
        b"",
    )
    .unwrap();
    assert_eq!(code, 401);
    let big = vec![b'{'; 100_000];
    let (code, _) = http(
        dash,
        "POST",
        "/api/v1/run/pause",
        &[("Authorization", &auth())],
        &big,
    )
    .unwrap();
    assert_eq!(code, 413);
    assert_eq!(get_json(dash, "/api/v1/run").unwrap()["paused"], false);

    // 5. Every route used here is in the OpenAPI document; metrics carry per-agent series.
    let doc = get_json(dash, "/api/v1/openapi.json").unwrap();
    for p in [
        "/api/v1/run",
        "/api/v1/agents",
        "/api/v1/agents/{id}",
        "/api/v1/topology",
        "/api/v1/edges",
        "/api/v1/history",
        "/api/v1/run/pause",
        "/api/v1/run/resume",
        "/api/v1/openapi.json",
        "/metrics",
        "/",
    ] {
        assert!(
            doc["paths"][p].is_object(),
            "{p} not in the OpenAPI document"
        );
    }
    let (code, metrics) = http(dash, "GET", "/metrics", &[], b"").unwrap();
    assert_eq!(code, 200);
    for i in 0..N {
        assert!(metrics.contains(&format!("netmarl_agent_round{{agent=\"{i}\"}}")));
        assert!(metrics.contains(&format!(
            "netmarl_agent_rejected_messages_total{{agent=\"{i}\",reason=\"stale\"}}"
        )));
    }

    // 6. History survives a kill -9 of the dashboard.
    let before = wait_for("history to fill", Duration::from_secs(30), || {
        get_json(dash, "/api/v1/history?series=reward_window,q&points=2000")
            .filter(|h| h["series"][0]["stored"].as_u64().unwrap_or(0) >= 20)
    });
    let pts = |h: &Value| h["series"][0]["points"].as_array().unwrap().clone();
    let (first, last) = (
        pts(&before)[0].clone(),
        pts(&before).last().unwrap().clone(),
    );
    assert_eq!(
        before["series"].as_array().unwrap().len(),
        1 + 5,
        "reward + q of 5 agents"
    );
    dashboard.kill9();
    dashboard.spawn();
    let after = wait_or(
        "the restarted dashboard's history",
        Duration::from_secs(60),
        || {
            get_json(
                dash,
                &format!(
                    "/api/v1/history?series=reward_window&points=2000&to={}",
                    last[0].as_f64().unwrap() as u64
                ),
            )
        },
        logs,
    );
    let kept = pts(&after);
    assert!(
        after["series"][0]["stored"].as_u64().unwrap()
            >= before["series"][0]["stored"].as_u64().unwrap(),
        "rows lost: {after}"
    );
    assert_eq!(
        kept[0], first,
        "the first point before the restart is still served"
    );
    assert!(
        kept.contains(&last),
        "the last point before the restart is still served"
    );
    // And the restarted dashboard records on.
    wait_for(
        "new history after the restart",
        Duration::from_secs(30),
        || {
            let h = get_json(dash, "/api/v1/history?series=reward_window&points=2000")?;
            let p = pts(&h);
            (p.last()?[0].as_f64()? > last[0].as_f64()?).then_some(())
        },
    );

    let h = get_json(dash, "/api/v1/history?series=reward_window&points=2000").unwrap();
    let old_last = pts(&h).last().unwrap()[0].as_f64().unwrap() as u64;
    let st = dashboard.terminate().unwrap();
    assert!(st.success(), "dashboard exited with {st}\n{}", logs());
    refuses_another_runs_history_and_fresh_discards_it(d, dash, &dash_args, old_last);

    // 8. The run stops cleanly.
    let st = up.terminate().unwrap();
    assert!(st.success(), "up exited with {st}\n{}", logs());
}

/// Step 7: the stamp of the history says another seed: the dashboard refuses in one line
/// naming the directory and `--fresh`, and touches nothing; with `--fresh` it discards
/// the old curves (whose last round is `old_last`), records anew, and stops without an
/// ERROR or WARN line.
fn refuses_another_runs_history_and_fresh_discards_it(
    d: &std::path::Path,
    dash: SocketAddr,
    dash_args: &[String],
    old_last: u64,
) {
    let hist = d.join("hist");
    let stamp = hist.join("dashboard.spec.json");
    let mut other: Value = serde_json::from_slice(&std::fs::read(&stamp).unwrap()).unwrap();
    let seed = other["config"]["seed"].as_u64().unwrap();
    other["config"]["seed"] = (seed + 1).into();
    std::fs::write(&stamp, serde_json::to_vec(&other).unwrap()).unwrap();
    let db_size = std::fs::metadata(hist.join("dashboard.sqlite"))
        .unwrap()
        .len();

    let mut refused = Proc::start(dash_args.to_vec(), d.join("refused.log"));
    let status = wait_exit(
        refused.child.as_mut().unwrap(),
        "the refusing dashboard",
        Duration::from_secs(60),
    );
    let text = std::fs::read_to_string(d.join("refused.log")).unwrap();
    assert!(!status.success(), "{text}");
    let line = text
        .lines()
        .find(|l| l.contains("--fresh"))
        .unwrap_or_else(|| panic!("no line names --fresh:\n{text}"));
    assert!(line.contains(&hist.display().to_string()), "{line}");
    assert!(
        line.contains(&format!("seed {} -> {seed}", seed + 1)),
        "{line}"
    );
    assert_eq!(
        std::fs::metadata(hist.join("dashboard.sqlite"))
            .unwrap()
            .len(),
        db_size,
        "a refusal touches nothing"
    );

    let mut args = dash_args.to_vec();
    args.push("--fresh".into());
    let mut fresh = Proc::start(args, d.join("fresh.log"));
    let h = wait_for("fresh history", Duration::from_secs(60), || {
        get_json(dash, "/api/v1/history?series=reward_window&points=2000")
            .filter(|h| h["series"][0]["stored"].as_u64().unwrap_or(0) >= 3)
    });
    let first = h["series"][0]["points"][0][0].as_f64().unwrap() as u64;
    assert!(
        first > old_last,
        "the old history is gone: first point at round {first}, the old one ended at {old_last}"
    );
    let st = fresh.terminate().unwrap();
    let log = std::fs::read_to_string(d.join("fresh.log")).unwrap();
    assert!(st.success(), "{log}");
    assert_eq!(problems(&log), Vec::<String>::new(), "a clean stop:\n{log}");
}
