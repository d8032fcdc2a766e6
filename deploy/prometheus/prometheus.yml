# Prometheus for one cell: scrapes the edge service every 5 s and evaluates alerts.yml.
# In docker-compose.yml the service is reachable as apo-morl:8000; on a bare-metal box
# replace the target with 127.0.0.1:8000.
global:
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 5s
  external_labels:
    cell: cell-01

rule_files:
  - alerts.yml

# Uncomment when an Alertmanager runs next to Prometheus (alerts show on
# http://PROMETHEUS:9090/alerts either way).
# alerting:
#   alertmanagers:
#     - static_configs:
#         - targets: ["alertmanager:9093"]

scrape_configs:
  - job_name: apo-morl
    metrics_path: /metrics
    static_configs:
      - targets: ["apo-morl:8000"]
        labels:
          cell: cell-01

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
