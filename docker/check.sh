#!/usr/bin/env bash
# docker/check.sh: check what of docker/ can be checked without a Docker engine.
#
#   1. promtool check config on docker/prometheus/prometheus.yml (promtool from Debian's
#      `prometheus` package; installed here when missing and run as root);
#   2. the dashboard JSON parses (python3 -m json.tool);
#   3. every dashboard panel queries the provisioned Prometheus data source (by its uid) and has
#      a non-empty PromQL expression;
#   4. every expression is valid PromQL: promtool check rules on recording rules made of them,
#      with Grafana's $__rate_interval / $__interval / $__range replaced by fixed ranges;
#   5. the provisioning YAML files parse (only where python3 has the yaml module);
#   6. the alert rules (docker/prometheus/alerts.yml, which prometheus.yml loads): promtool check
#      rules, and their unit tests, promtool test rules docker/prometheus/alerts.test.yml.
# Whether every ratebench_* name the dashboard queries is exported is checked against a live
# scrape by a test of the service, not here; that every dashboard expression returns data from
# a real Prometheus scraping `ratebench run --virtual`, and that the rules load there, is checked
# by tests/prometheus/live.sh.
#
# Usage: bash docker/check.sh   (from any directory). Exits non-zero when a check fails.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here"
config=prometheus/prometheus.yml
alerts=prometheus/alerts.yml
alert_tests=prometheus/alerts.test.yml
dashboard=grafana/dashboards/ratebench.json
datasources=grafana/provisioning/datasources/prometheus.yaml
providers=grafana/provisioning/dashboards/ratebench.yaml

passed=0
failed=0
pass() {
    printf 'check.sh: ok: %s\n' "$*"
    passed=$((passed + 1))
}
fail() {
    printf 'check.sh: FAILED: %s\n' "$*" >&2
    failed=$((failed + 1))
}

if ! command -v promtool >/dev/null; then
    if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
        echo "check.sh: promtool not installed: apt-get install -y --no-install-recommends prometheus" >&2
        apt-get update -qq >&2
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends prometheus >&2
    fi
fi
command -v promtool >/dev/null || {
    echo "check.sh: FAILED: promtool not installed (apt-get install -y --no-install-recommends prometheus)" >&2
    exit 1
}
command -v python3 >/dev/null || {
    echo "check.sh: FAILED: python3 not installed" >&2
    exit 1
}

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# 1. The config names its token file relative to its own folder (compose mounts the secret
# there), and promtool checks that the file exists: check the unchanged config beside a
# stand-in token, and beside the rule file it loads (also checked there).
cp "$config" "$tmp/prometheus.yml"
cp "$alerts" "$tmp/alerts.yml"
echo "stand-in-token-for-promtool" >"$tmp/ratebench_token"
if promtool check config "$tmp/prometheus.yml"; then
    pass "promtool check config $config"
else
    fail "promtool check config $config"
fi

# 2.
if python3 -m json.tool "$dashboard" >/dev/null; then
    pass "$dashboard parses as JSON"
else
    fail "$dashboard does not parse as JSON"
fi

# 3. and the rules file for 4.
if python3 - "$dashboard" "$datasources" "$tmp/dashboard-rules.json" <<'EOF'
import json, re, sys

dashboard_path, datasources_path, rules_path = sys.argv[1:4]
with open(dashboard_path, encoding="utf-8") as f:
    dashboard = json.load(f)
with open(datasources_path, encoding="utf-8") as f:
    uids = re.findall(r"^\s*uid:\s*(\S+)\s*$", f.read(), re.M)
if not uids:
    sys.exit(f"{datasources_path}: no data source uid")

def panels(items):
    for p in items:
        yield p
        yield from panels(p.get("panels", []))

errors, rules = [], []
for p in panels(dashboard.get("panels", [])):
    if p.get("type") == "row":
        continue
    where = f"panel {p.get('id')} {p.get('title')!r}"
    ds = (p.get("datasource") or {}).get("uid")
    if ds not in uids:
        errors.append(f"{where}: data source uid {ds!r}, provisioned: {uids}")
    targets = p.get("targets") or []
    if not targets:
        errors.append(f"{where}: no queries")
    for t in targets:
        expr = (t.get("expr") or "").strip()
        ref = t.get("refId", "?")
        if not expr:
            errors.append(f"{where} query {ref}: empty expression")
            continue
        tds = (t.get("datasource") or {}).get("uid", ds)
        if tds not in uids:
            errors.append(f"{where} query {ref}: data source uid {tds!r}, provisioned: {uids}")
        fixed = (expr.replace("$__rate_interval", "1m")
                     .replace("$__interval", "1m")
                     .replace("$__range", "5m"))
        if "$" in fixed:
            errors.append(f"{where} query {ref}: unknown Grafana variable in {expr!r}")
        rules.append({"record": f"dashboard:panel{p.get('id')}:{ref}", "expr": fixed})
if errors:
    sys.exit("\n".join(errors))
# JSON is YAML: promtool reads this as a rules file.
with open(rules_path, "w", encoding="utf-8") as f:
    json.dump({"groups": [{"name": "dashboard", "rules": rules}]}, f, indent=1)
print(f"{len(rules)} queries in {sum(1 for p in panels(dashboard['panels']) if p.get('type') != 'row')} panels")
EOF
then
    pass "every panel of $dashboard queries the provisioned data source"
    # 4.
    if promtool check rules "$tmp/dashboard-rules.json"; then
        pass "every PromQL expression of $dashboard parses (promtool check rules)"
    else
        fail "a PromQL expression of $dashboard does not parse (promtool check rules)"
    fi
else
    fail "the panels of $dashboard (data source, queries)"
fi

# 5.
if python3 -c 'import yaml' 2>/dev/null; then
    if python3 - "$datasources" "$providers" compose.yaml <<'EOF'; then
import sys, yaml
for path in sys.argv[1:]:
    with open(path, encoding="utf-8") as f:
        yaml.safe_load(f)
EOF
        pass "$datasources, $providers and compose.yaml parse as YAML"
    else
        fail "a provisioning or compose YAML file does not parse"
    fi
else
    echo "check.sh: SKIPPED: YAML parse of the provisioning files (python3 has no yaml module)"
fi

# 6.
if promtool check rules "$alerts"; then
    pass "promtool check rules $alerts"
else
    fail "promtool check rules $alerts"
fi
# promtool resolves the test file's rule_files relative to the test file.
if promtool test rules "$alert_tests"; then
    pass "promtool test rules $alert_tests"
else
    fail "promtool test rules $alert_tests"
fi

echo "check.sh: $passed passed, $failed failed"
[ "$failed" -eq 0 ]
