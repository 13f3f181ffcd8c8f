#!/usr/bin/env bash
# tests/prometheus/live.sh: the shipped Prometheus setup against a running service.
#
#   1. builds `ratebench` (cargo build -p ratebench; a no-op when it is up to date) and starts
#      `ratebench run --virtual` on a free loopback port, with a bearer token (0600);
#   2. starts Debian's `prometheus` server on another free loopback port, with the shipped
#      docker/prometheus/prometheus.yml (scrape every 1 s with the token, the alert rules of
#      alerts.yml, evaluated every 1 s) where only the target is changed to that port;
#   3. posts a rate profile (10 °/s, as in the README), so that the motion series have data,
#      and lets the server scrape for RATEBENCH_LIVE_SECONDS (default 60);
#   4. tests/prometheus/evaluate.py: every PromQL expression of the Grafana dashboard, through
#      the server's /api/v1/query, must return data; every alert rule must be loaded with health
#      ok (/api/v1/rules). The alerts pending or firing at the end and a few figures of the run
#      are printed, not judged (a loaded machine running a debug build does miss deadlines and
#      drop channels, and the alerts then say so rightly).
# Both processes are stopped on exit (SIGTERM, then SIGKILL after 20 s), whatever happens.
#
# Without `prometheus` (apt-get install prometheus) or python3 it prints `SKIPPED:` and exits 0,
# unless RATEBENCH_REQUIRE_TOOLS=1 (CI), which makes that a failure.
#
# Usage: bash tests/prometheus/live.sh   (from any directory; about 1.5 min after the build).
# To test this script itself, RATEBENCH_LIVE_DASHBOARD and RATEBENCH_LIVE_ALERTS replace the
# dashboard and the rule file (default: docker/grafana/dashboards/ratebench.json and
# docker/prometheus/alerts.yml).
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
seconds="${RATEBENCH_LIVE_SECONDS:-60}"
dashboard="${RATEBENCH_LIVE_DASHBOARD:-docker/grafana/dashboards/ratebench.json}"
alerts="${RATEBENCH_LIVE_ALERTS:-docker/prometheus/alerts.yml}"

say() { printf 'live: %s\n' "$*"; }
die() {
    printf 'live: FAILED: %s\n' "$*" >&2
    exit 1
}
skip_or_fail() {
    if [ "${RATEBENCH_REQUIRE_TOOLS:-}" = 1 ]; then
        die "$1, and RATEBENCH_REQUIRE_TOOLS=1 makes that a failure"
    fi
    echo "SKIPPED: tests/prometheus/live.sh: $1"
    exit 0
}

command -v prometheus >/dev/null ||
    skip_or_fail "prometheus not installed (apt-get install -y --no-install-recommends prometheus)"
command -v python3 >/dev/null || skip_or_fail "python3 not installed"
command -v cargo >/dev/null || die "cargo not found (the service is built with cargo build -p ratebench)"

tmp="$(mktemp -d)"
rb_pid=""
prom_pid=""
stop() { # stop PID NAME: SIGTERM, up to 20 s, then SIGKILL
    local pid="$1" name="$2" i
    [ -n "$pid" ] || return 0
    kill -0 "$pid" 2>/dev/null || return 0
    kill -TERM "$pid" 2>/dev/null || true
    for ((i = 0; i < 200; i++)); do
        kill -0 "$pid" 2>/dev/null || break
        sleep 0.1
    done
    if kill -0 "$pid" 2>/dev/null; then
        say "$name (pid $pid) still running 20 s after SIGTERM: SIGKILL"
        kill -KILL "$pid" 2>/dev/null || true
    fi
    local rc=0
    wait "$pid" 2>/dev/null || rc=$?
    say "$name exited with status $rc"
}
cleanup() {
    local rc=$?
    trap - EXIT INT TERM
    stop "$prom_pid" prometheus
    stop "$rb_pid" ratebench
    if [ "$rc" -ne 0 ]; then
        for log in ratebench prometheus; do
            if [ -s "$tmp/$log.log" ]; then
                echo "live: the last lines of $log's log:" >&2
                tail -n 25 "$tmp/$log.log" | sed 's/^/live:   /' >&2
            fi
        done
    fi
    rm -rf "$tmp"
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# 1. The service.
say "cargo build --locked -p ratebench"
cargo build --locked -p ratebench >"$tmp/build.log" 2>&1 || {
    tail -n 30 "$tmp/build.log" >&2
    die "cargo build --locked -p ratebench"
}
target_dir="$(cargo metadata --format-version 1 --no-deps |
    python3 -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')"
bin="$target_dir/debug/ratebench"
[ -x "$bin" ] || die "$bin missing after cargo build -p ratebench"

# Two distinct free loopback ports (both held while they are chosen).
read -r rb_port prom_port < <(python3 -c '
import socket
a, b = socket.socket(), socket.socket()
a.bind(("127.0.0.1", 0)); b.bind(("127.0.0.1", 0))
print(a.getsockname()[1], b.getsockname()[1])')
rb="127.0.0.1:$rb_port"
prom="http://127.0.0.1:$prom_port"

mkdir -p "$tmp/prometheus"
token_file="$tmp/prometheus/ratebench_token"
(umask 077 && python3 -c 'import secrets; print(secrets.token_urlsafe(32))' >"$token_file")
token="$(cat "$token_file")"

say "ratebench run --virtual --listen $rb (log: ratebench.log)"
NO_COLOR=1 "$bin" run --virtual --listen "$rb" --token-file "$token_file" >"$tmp/ratebench.log" 2>&1 &
rb_pid=$!

# GET/POST with the token: http METHOD PATH [JSON]; prints the status code, the body to $tmp/body.
http() {
    python3 - "$1" "http://$rb$2" "$token" "${3:-}" >"$tmp/status" <<'EOF'
import sys, urllib.request, urllib.error
method, url, token, body = sys.argv[1:5]
req = urllib.request.Request(url, method=method, data=body.encode() if body else None)
req.add_header("Authorization", f"Bearer {token}")
if body:
    req.add_header("Content-Type", "application/json")
try:
    with urllib.request.urlopen(req, timeout=5) as r:
        code, data = r.status, r.read()
except urllib.error.HTTPError as e:
    code, data = e.code, e.read()
except OSError as e:
    code, data = 0, str(e).encode()
sys.stdout.write(str(code))
sys.stderr.buffer.write(data)
EOF
} 2>"$tmp/body"

for ((i = 0; ; i++)); do
    kill -0 "$rb_pid" 2>/dev/null || die "ratebench exited before serving /metrics"
    http GET /metrics || true
    [ "$(cat "$tmp/status")" = 200 ] && break
    [ "$i" -lt 600 ] || die "ratebench serves no /metrics on $rb after 60 s (last: HTTP $(cat "$tmp/status"))"
    sleep 0.1
done
say "ratebench serves /metrics on $rb (after $((i / 10)).$((i % 10)) s)"

# 2. Prometheus, with the shipped config and rules beside a copy of the token.
sed "s/\"ratebench:9187\"/\"$rb\"/" docker/prometheus/prometheus.yml >"$tmp/prometheus/prometheus.yml"
grep -q "\"$rb\"" "$tmp/prometheus/prometheus.yml" ||
    die "docker/prometheus/prometheus.yml has no target \"ratebench:9187\" to point at $rb"
cp "$alerts" "$tmp/prometheus/alerts.yml"
say "prometheus $(prometheus --version 2>&1 | head -n 1 | cut -d' ' -f3) on $prom, scraping $rb (log: prometheus.log)"
prometheus --config.file="$tmp/prometheus/prometheus.yml" \
    --storage.tsdb.path="$tmp/prometheus/data" \
    --web.listen-address="127.0.0.1:$prom_port" \
    >"$tmp/prometheus.log" 2>&1 &
prom_pid=$!
for ((i = 0; ; i++)); do
    kill -0 "$prom_pid" 2>/dev/null || die "prometheus exited at start"
    python3 -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1], timeout=2)' \
        "$prom/-/ready" 2>/dev/null && break
    [ "$i" -lt 300 ] || die "prometheus not ready on $prom after 30 s"
    sleep 0.1
done
say "prometheus ready"

# 3. Motion: the README's profile, 10 °/s.
http POST /profile '{"unit":"deg","segment":[{"kind":"ramp","rate":10,"accel":5}]}' || true
code="$(cat "$tmp/status")"
[ "$code" = 202 ] || die "POST /profile: HTTP $code: $(cat "$tmp/body")"
say "POST /profile (ramp to 10 °/s at 5 °/s²): HTTP $code; scraping for $seconds s"
for ((i = 0; i < seconds; i++)); do
    kill -0 "$rb_pid" 2>/dev/null || die "ratebench exited during the run"
    kill -0 "$prom_pid" 2>/dev/null || die "prometheus exited during the run"
    sleep 1
done
http GET /status || true
python3 - "$tmp/body" <<'EOF' || true
import json, sys
s = json.load(open(sys.argv[1]))
print("live: /status after the run: rate {:.6g} rad/s, uncertainty {:.3g} rad/s, drive {}, quick stop {}".format(
    s.get("rate_rad_s") or float("nan"), s.get("uncertainty_rad_s") or float("nan"),
    s.get("drive_state"), s.get("quick_stop") or "none latched"))
EOF

# 4.
python3 tests/prometheus/evaluate.py "$prom" "$dashboard" \
    docker/grafana/provisioning/datasources/prometheus.yaml "$alerts"
