# ratebench on its virtual bench, with Prometheus and a provisioned Grafana dashboard.
#
#   mkdir -p docker/secrets && (umask 022; head -c 32 /dev/urandom | base64 > docker/secrets/ratebench_token)
#   docker compose -f docker/compose.yaml up --build
#
# Grafana: http://127.0.0.1:3000 (dashboard "ratebench"; anonymous viewing, admin/admin to edit),
# Prometheus: http://127.0.0.1:9090, ratebench: http://127.0.0.1:9187/metrics (with the token:
#   curl -H "Authorization: Bearer $(cat docker/secrets/ratebench_token)" ...).
# Every port is published on the host's loopback only.
name: ratebench

services:
  ratebench:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ratebench:local
    command: ["run", "--virtual", "--listen", "0.0.0.0:9187", "--token-file", "/run/secrets/ratebench_token"]
    secrets:
      - source: ratebench_token
        target: /run/secrets/ratebench_token
    ports:
      - "127.0.0.1:9187:9187"
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=2d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
      - prometheus-data:/prometheus
    secrets:
      # prometheus.yml names it relative to its own folder.
      - source: ratebench_token
        target: /etc/prometheus/ratebench_token
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - ratebench
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_SECURITY_ADMIN_PASSWORD: admin
      # The dashboard refreshes every second, like the scrape; Grafana's floor is 5 s otherwise.
      GF_DASHBOARDS_MIN_REFRESH_INTERVAL: 1s
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/ratebench.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

secrets:
  ratebench_token:
    file: ./secrets/ratebench_token

volumes:
  prometheus-data:
  grafana-data:
