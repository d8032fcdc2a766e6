# Prometheus for one cell: scrapes the edge service every 5 s and evaluates alerts.yml.
# In docker-compose.yml the service is reachable as apo-morl:8000; on a bare-metal box
# replace the target with 127.0.0.1:8000.
#
# Outside --dev /metrics needs a viewer key (APO_METRICS_REQUIRE_KEY): put the viewer key,
# and nothing else, in apo-viewer.key next to this file (git-ignored; docs/deploy.md):
#   grep '^APO_API_KEY_VIEWER=' .env | cut -d= -f2- | tr -d '\n' > prometheus/apo-viewer.key
# With the service on HTTPS, add `scheme: https` and a tls_config with its CA (docs/deploy.md#https).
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
    authorization:
      type: Bearer
      credentials_file: apo-viewer.key  # relative to this file: /etc/prometheus/ in compose
    static_configs:
      - targets: ["apo-morl:8000"]
        labels:
          cell: cell-01

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
