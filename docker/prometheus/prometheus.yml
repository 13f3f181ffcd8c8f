# Prometheus for ratebench (docker/compose.yaml): scrapes the service every second.
global:
  scrape_interval: 1s
  scrape_timeout: 1s
  evaluation_interval: 1s

# Alert rules (tests: alerts.test.yml). Relative to this file's folder: compose mounts it beside
# this file in /etc/prometheus/. No Alertmanager is configured: the alerts show in Prometheus
# (Alerts page, /api/v1/alerts) and Grafana; add `alerting: alertmanagers:` to send them on.
rule_files:
  - alerts.yml

scrape_configs:
  - job_name: ratebench
    metrics_path: /metrics
    scheme: http
    # Bound off loopback, ratebench requires its token on every request. A relative path is
    # relative to this file's folder: compose mounts the secret at
    # /etc/prometheus/ratebench_token, beside this file in /etc/prometheus/.
    authorization:
      type: Bearer
      credentials_file: ratebench_token
    static_configs:
      - targets: ["ratebench:9187"]
