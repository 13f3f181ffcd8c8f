#!/usr/bin/env python3
"""Evaluates the Grafana dashboard's PromQL through a live Prometheus; checks its alert rules.

Run by tests/prometheus/live.sh once the server has scraped `ratebench run --virtual` for a
while; standard library only.

    evaluate.py PROMETHEUS_URL DASHBOARD_JSON DATASOURCE_YAML ALERTS_YML

1. `up{job="ratebench"}` is 1 (else: the target's scrape error);
2. every expression of every panel, with Grafana's variables replaced as Grafana would at the
   dashboard's default time range (below), is queried at the current time through
   `/api/v1/query`: each must succeed and return at least one sample that is a number (a NaN, as
   `histogram_quantile` gives on no observations, draws nothing);
3. every alert rule of ALERTS_YML is loaded by the server (`/api/v1/rules`), with health `ok`,
   no error, and evaluated;
4. the alerts pending or firing (`/api/v1/alerts`) are listed, with figures of the run (scrapes,
   deadline misses, channel drop-outs), but are no failure: on a loaded machine running a debug
   build the virtual bench's channels do drop out and control deadlines are missed, and the
   alerts that say so are right (the rules' logic is tested by docker/prometheus/alerts.test.yml).

Variables: `$__interval` is the data source's `timeInterval` (the minimum interval; at the
dashboard's default range of a few minutes Grafana's range / width is below it),
`$__rate_interval` is max(`$__interval` + scrape interval, 4 × scrape interval) (Grafana's rule,
with the data source's `timeInterval` as the scrape interval), `$__range` is the dashboard's
default time range. A template variable takes its saved current value; another `$` is an error.

Exit status 0 when every check passes, 1 otherwise; each failure is named on stderr.
"""

import json
import math
import re
import sys
import time
import urllib.error
import urllib.parse
import urllib.request

FAILURES = []
# An expression without data is queried again: a rate over 4 s can miss its two samples when a
# loaded machine delays a few scrapes in a row (a refreshing dashboard would draw it a second
# later). One that never returns data still fails.
ATTEMPTS = 3
RETRY_S = 2


def fail(what):
    FAILURES.append(what)
    print(f"live: FAILED: {what}", file=sys.stderr, flush=True)


def ok(what):
    print(f"live: ok: {what}", flush=True)


def api(base, path, **params):
    """GET base + path with params; the decoded JSON body, or raises RuntimeError naming why."""
    url = base + path + ("?" + urllib.parse.urlencode(params) if params else "")
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            body = r.read()
    except urllib.error.HTTPError as e:
        # Prometheus answers a bad query with 400 and a JSON error.
        body = e.read()
        try:
            doc = json.loads(body)
        except ValueError:
            raise RuntimeError(f"HTTP {e.code} from {url}: {body[:200]!r}") from None
        raise RuntimeError(f"HTTP {e.code}: {doc.get('errorType')}: {doc.get('error')}") from None
    except (urllib.error.URLError, OSError) as e:
        raise RuntimeError(f"{url}: {e}") from None
    doc = json.loads(body)
    if doc.get("status") != "success":
        raise RuntimeError(f"{doc.get('errorType')}: {doc.get('error')}")
    return doc["data"]


def seconds(text):
    """'5m', '1s', '1h30m' -> seconds."""
    units = {"ms": 0.001, "s": 1, "m": 60, "h": 3600, "d": 86400, "w": 604800}
    parts = re.findall(r"(\d+(?:\.\d+)?)(ms|s|m|h|d|w)", text)
    if not parts or "".join(a + b for a, b in parts) != text:
        raise ValueError(f"not a duration: {text!r}")
    return sum(float(a) * units[b] for a, b in parts)


def duration(s):
    """Seconds -> a PromQL duration (whole milliseconds)."""
    ms = round(s * 1000)
    return f"{ms // 1000}s" if ms % 1000 == 0 else f"{ms}ms"


def panels(items):
    for p in items:
        yield p
        yield from panels(p.get("panels", []))


def variables(dashboard, datasource_text):
    m = re.search(r"^\s*timeInterval:\s*['\"]?(\S+?)['\"]?\s*$", datasource_text, re.M)
    scrape = seconds(m.group(1)) if m else 15.0  # Grafana's default when unset
    interval = scrape
    rate_interval = max(interval + scrape, 4 * scrape)
    start = (dashboard.get("time") or {}).get("from", "now-6h")
    m = re.fullmatch(r"now-(\S+)", start)
    if not m:
        raise ValueError(f"dashboard time.from {start!r}: only now-<duration> is understood")
    values = {
        "__rate_interval": duration(rate_interval),
        "__interval": duration(interval),
        "__range": duration(seconds(m.group(1))),
    }
    for v in (dashboard.get("templating") or {}).get("list", []):
        cur = (v.get("current") or {}).get("value")
        if cur is None:
            raise ValueError(f"template variable {v.get('name')!r} has no current value")
        values[v["name"]] = "|".join(cur) if isinstance(cur, list) else str(cur)
    return values


def substitute(expr, values):
    def one(m):
        name = m.group(1) or m.group(2)
        if name not in values:
            raise KeyError(name)
        return values[name]

    return re.sub(r"\$\{(\w+)\}|\$(\w+)", one, expr)


def check_up(base):
    try:
        res = api(base, "/api/v1/query", query='up{job="ratebench"}')["result"]
    except RuntimeError as e:
        fail(f"query up: {e}")
        return False
    if res and all(r["value"][1] == "1" for r in res):
        ok(f"the ratebench target is up ({len(res)} target)")
        return True
    why = "no target"
    try:
        why = "; ".join(
            f"{t['scrapeUrl']}: {t['health']}: {t['lastError']}"
            for t in api(base, "/api/v1/targets")["activeTargets"]
        )
    except RuntimeError as e:
        why = str(e)
    fail(f"the ratebench target is not up: {why}")
    return False


def check_dashboard(base, dashboard, values):
    n = 0
    for p in panels(dashboard.get("panels", [])):
        if p.get("type") == "row":
            continue
        for t in p.get("targets") or []:
            expr = (t.get("expr") or "").strip()
            where = f"panel {p.get('id')} {p.get('title')!r} query {t.get('refId', '?')}"
            n += 1
            try:
                q = substitute(expr, values)
            except KeyError as e:
                fail(f"{where}: unknown variable ${e.args[0]} in {expr!r}")
                continue
            error, empty, res = None, None, []
            for attempt in range(1, ATTEMPTS + 1):
                if attempt > 1:
                    time.sleep(RETRY_S)
                try:
                    data = api(base, "/api/v1/query", query=q)
                except RuntimeError as e:
                    error = str(e)
                    break
                res = data["result"]
                if data["resultType"] == "scalar":
                    res = [{"metric": {}, "value": res}]
                if not res:
                    empty = "no data"
                elif all(math.isnan(float(r["value"][1])) for r in res):
                    empty = f"{len(res)} series, every value NaN"
                else:
                    empty = None
                    break
            if error:
                fail(f"{where}: {q!r}: error: {error}")
                continue
            if empty:
                fail(f"{where}: {q!r}: {empty} ({ATTEMPTS} queries {RETRY_S} s apart)")
                continue
            if attempt > 1:
                print(f"live: note: {where}: data only at query {attempt}", flush=True)
            shown = ", ".join(
                f"{','.join(f'{k}={v}' for k, v in sorted(r['metric'].items()) if k not in ('job', 'instance', '__name__')) or '-'}"
                f" {float(r['value'][1]):.6g}"
                for r in res[:6]
            )
            more = f", ... ({len(res)} series)" if len(res) > 6 else ""
            ok(f"{where}: {q!r}: {shown}{more}")
    return n


def check_rules(base, alerts_text, alerts_file):
    expected = re.findall(r"^\s*-\s*alert:\s*(\S+)\s*$", alerts_text, re.M)
    if not expected:
        fail(f"{alerts_file}: no alert rule found")
        return
    try:
        groups = api(base, "/api/v1/rules")["groups"]
    except RuntimeError as e:
        fail(f"/api/v1/rules: {e}")
        return
    loaded = {}
    for g in groups:
        for r in g.get("rules", []):
            loaded[r.get("name")] = (g, r)
    for name in expected:
        if name not in loaded:
            fail(f"alert rule {name} of {alerts_file} is not loaded by the server")
            continue
        g, r = loaded[name]
        problems = []
        if r.get("health") != "ok":
            problems.append(f"health {r.get('health')!r}")
        if r.get("lastError"):
            problems.append(f"error {r['lastError']!r}")
        if str(r.get("lastEvaluation", "")).startswith("0001-"):
            problems.append("never evaluated")
        if problems:
            fail(f"alert rule {name} (group {g.get('name')}, {g.get('file')}): {', '.join(problems)}")
        else:
            ok(f"alert rule {name}: loaded, health ok, state {r.get('state')}")


def report_alerts(base):
    try:
        alerts = api(base, "/api/v1/alerts")["alerts"]
    except RuntimeError as e:
        fail(f"/api/v1/alerts: {e}")
        return
    for a in alerts:
        labels = ",".join(
            f"{k}={v}" for k, v in sorted(a["labels"].items()) if k not in ("alertname", "instance", "job")
        )
        print(
            f"live: note: alert {a['labels'].get('alertname')} {{{labels}}} {a['state']}"
            f" since {a.get('activeAt')}: {a.get('annotations', {}).get('summary')}",
            flush=True,
        )
    if not alerts:
        print("live: note: no alert pending or firing", flush=True)


FIGURES = [
    ("scrapes in the last 2 min", 'count_over_time(up{job="ratebench"}[2m])'),
    ("slowest scrape, s", 'max_over_time(scrape_duration_seconds{job="ratebench"}[2m])'),
    ("samples per scrape", 'scrape_samples_scraped{job="ratebench"}'),
    ("control cycles", "ratebench_control_loop_period_seconds_count"),
    ("deadline misses", "ratebench_control_deadline_misses_total"),
    ("loop period p99 over 1 min, s",
     "histogram_quantile(0.99, sum by (le) (rate(ratebench_control_loop_period_seconds_bucket[1m])))"),
    ("channel drop-outs by reason", "ratebench_channel_rejections_total > 0"),
    ("quick stops", "sum(ratebench_quick_stops_total)"),
]


def report_figures(base):
    for what, q in FIGURES:
        try:
            res = api(base, "/api/v1/query", query=q)["result"]
        except RuntimeError as e:
            fail(f"figure {what}: {q!r}: {e}")
            continue
        shown = ", ".join(
            (",".join(f"{k}={v}" for k, v in sorted(r["metric"].items())
                      if k not in ("job", "instance", "__name__")) + " " if len(res) > 1 else "")
            + f"{float(r['value'][1]):.6g}"
            for r in res
        )
        print(f"live: figure: {what}: {shown or 'none'}", flush=True)


def main(argv):
    if len(argv) != 5:
        sys.exit(__doc__)
    base, dashboard_path, datasource_path, alerts_path = argv[1:]
    base = base.rstrip("/")
    with open(dashboard_path, encoding="utf-8") as f:
        dashboard = json.load(f)
    with open(datasource_path, encoding="utf-8") as f:
        datasource_text = f.read()
    with open(alerts_path, encoding="utf-8") as f:
        alerts_text = f.read()
    values = variables(dashboard, datasource_text)
    print("live: dashboard variables: " + ", ".join(f"${k} = {v}" for k, v in values.items()), flush=True)
    check_up(base)
    n = check_dashboard(base, dashboard, values)
    check_rules(base, alerts_text, alerts_path)
    report_alerts(base)
    report_figures(base)
    if FAILURES:
        print(f"live: {len(FAILURES)} of the checks failed ({n} dashboard expressions):", file=sys.stderr)
        for f in FAILURES:
            print(f"live:   {f}", file=sys.stderr)
        return 1
    print(f"live: every check passed ({n} dashboard expressions returned data)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
