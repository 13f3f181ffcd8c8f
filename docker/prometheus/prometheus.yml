# Prometheus for ratebench (docker/compose.yaml): scrapes the service every second.
global:
  scrape_interval: 1s
  scrape_timeout: 1s
  evaluation_interval: 1s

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
