# Prometheus for compose's `observability` profile: scrapes every ciqld process's
# --metrics-addr (CIQL_METRICS_ADDR=0.0.0.0:9464 in compose.yaml). Targets of a profile that
# is not running show as down and cost nothing.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: ciqld
    static_configs:
      - targets: ["ciqld:9464"]
        labels: { role: serve }
      - targets: ["api:9464"]
        labels: { role: serve }
      - targets: ["worker-1:9464", "worker-2:9464"]
        labels: { role: worker }
