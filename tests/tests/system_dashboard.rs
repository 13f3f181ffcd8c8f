//! The Grafana dashboard shipped in `docker/grafana/dashboards/ratebench.json` queries only
//! what a running ratebench exports: every `ratebench_*` metric in its PromQL exists in a live
//! scrape of the service on the virtual bench, with the labels the queries group by and the
//! label values they match on.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use ratebench_system_tests::{Scrape, System, SystemOptions, exclusive};

/// Every `expr` string of the dashboard (panels, their targets, nested rows, templating).
fn exprs(v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                match (k.as_str(), x) {
                    ("expr" | "query", serde_json::Value::String(s)) => out.push(s.clone()),
                    _ => exprs(x, out),
                }
            }
        }
        serde_json::Value::Array(a) => a.iter().for_each(|x| exprs(x, out)),
        _ => {}
    }
}

/// A metric selector in an expression: the name, the label matchers written `k="v"` after it
/// (in braces), and the labels of the `by (...)` clauses of the whole expression.
#[derive(Debug)]
struct Selector {
    name: String,
    matchers: Vec<(String, String)>,
}

fn is_name_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '_' || c == ':'
}

fn selectors(expr: &str) -> Vec<Selector> {
    let mut out = Vec::new();
    let mut rest = expr;
    while let Some(i) = rest.find("ratebench_") {
        let before = rest[..i].chars().next_back();
        let tail = &rest[i..];
        let len = tail.find(|c: char| !is_name_char(c)).unwrap_or(tail.len());
        let name = &tail[..len];
        rest = &tail[len..];
        if before.is_some_and(is_name_char) {
            continue;
        }
        let mut matchers = Vec::new();
        if let Some(inner) = rest.strip_prefix('{').and_then(|r| r.split_once('}')) {
            for m in inner.0.split(',') {
                if let Some((k, v)) = m.split_once('=')
                    && !k.ends_with('!')
                    && !v.starts_with('~')
                {
                    matchers.push((k.trim().to_string(), v.trim().trim_matches('"').to_string()));
                }
            }
        }
        out.push(Selector {
            name: name.to_string(),
            matchers,
        });
    }
    out
}

/// The labels of every `by (...)` clause.
fn by_labels(expr: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = expr;
    while let Some(i) = rest.find("by (") {
        rest = &rest[i + 4..];
        if let Some((inner, r)) = rest.split_once(')') {
            out.extend(inner.split(',').map(|l| l.trim().to_string()));
            rest = r;
        }
    }
    out
}

/// The family a sample name belongs to (histograms: without `_bucket`, `_sum`, `_count`).
fn family<'a>(scrape: &Scrape, name: &'a str) -> &'a str {
    for suffix in ["_bucket", "_sum", "_count"] {
        if let Some(base) = name.strip_suffix(suffix)
            && scrape
                .types
                .get(base)
                .is_some_and(|t| t == "histogram" || t == "summary")
        {
            return base;
        }
    }
    name
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_metric_the_dashboard_queries_exists_in_a_live_scrape() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../docker/grafana/dashboards/ratebench.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let dashboard: serde_json::Value = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("{} is not JSON: {e}", path.display()));
    let mut all = Vec::new();
    exprs(&dashboard, &mut all);
    assert!(
        all.len() >= 10,
        "only {} queries found in {}: the dashboard or this parser is wrong",
        all.len(),
        path.display()
    );

    let _x = exclusive().await;
    let sys = System::start_running(SystemOptions::new(61)).await;
    // Move, so that every series that only appears once something happened is there.
    sys.post_profile(r#"{"unit":"deg","segment":[{"kind":"constant","rate":10.0}]}"#)
        .await
        .expect("POST /profile");
    tokio::time::sleep(Duration::from_millis(500)).await;
    let scrape = sys.scrape().await.expect("scrape");
    sys.stop(Duration::from_secs(15)).await.expect("stop");

    let names = scrape.names();
    let mut labels_of: BTreeMap<&str, BTreeSet<&str>> = BTreeMap::new();
    for m in &scrape.samples {
        labels_of
            .entry(family(&scrape, &m.name))
            .or_default()
            .extend(m.labels.keys().map(String::as_str));
    }
    let mut problems = Vec::new();
    let mut queried = BTreeSet::new();
    for expr in &all {
        let sels = selectors(expr);
        for s in &sels {
            queried.insert(s.name.clone());
            if !names.contains(&s.name) {
                problems.push(format!("{:?}: no series {} in the scrape", expr, s.name));
                continue;
            }
            for (k, v) in &s.matchers {
                let found = scrape.samples.iter().any(|m| {
                    m.name == s.name && m.labels.get(k).map(String::as_str) == Some(v.as_str())
                });
                if !found {
                    problems.push(format!("{expr:?}: no series {}{{{k}=\"{v}\"}}", s.name));
                }
            }
        }
        for l in by_labels(expr) {
            let has = l == "le"
                || sels.iter().any(|s| {
                    labels_of
                        .get(family(&scrape, &s.name))
                        .is_some_and(|ls| ls.contains(l.as_str()))
                });
            if !has {
                problems.push(format!(
                    "{expr:?}: groups by {l}, which its metrics do not have"
                ));
            }
        }
    }
    println!(
        "the dashboard queries {} metrics: {queried:?}",
        queried.len()
    );
    assert!(
        queried.len() >= 15,
        "only {} metrics queried",
        queried.len()
    );
    assert!(
        problems.is_empty(),
        "the dashboard queries what ratebench does not export:\n{}",
        problems.join("\n")
    );
}

#[test]
fn selector_parser_finds_names_matchers_and_groupings() {
    let e = r#"sum by (channel, reason) (rate(ratebench_x_total{state="ok", a!="b"}[5m])) + ratebench_y"#;
    let s = selectors(e);
    assert_eq!(s.len(), 2);
    assert_eq!(s[0].name, "ratebench_x_total");
    assert_eq!(s[0].matchers, vec![("state".to_string(), "ok".to_string())]);
    assert_eq!(s[1].name, "ratebench_y");
    assert!(s[1].matchers.is_empty());
    assert_eq!(by_labels(e), vec!["channel", "reason"]);
    assert!(selectors("not_ratebench_z + 1").is_empty());
}
