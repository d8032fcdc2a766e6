# One cell on one edge box: the service, Prometheus (alerts) and Grafana (dashboard).
#
#   cd deploy && cp env.example .env && $EDITOR .env    # real keys and passwords
#   docker compose up -d --build        # Compose v2; Debian's docker-compose 1.29: docker-compose up -d --build
#
# Valid for docker-compose 1.29 and Compose v2 alike (so no top-level `name:`, which 1.29
# refuses; the project name comes from COMPOSE_PROJECT_NAME in .env). The build takes
# BASE_IMAGE from .env or the shell (offline: a local base, docs/deploy.md) and trusts the
# CA certificates in deploy/ca/ (a TLS-inspecting proxy).
#
# REST http://BOX:8000, OPC UA opc.tcp://BOX:4840/apo-morl/, stop port http://BOX:8002 (e-stops only), Grafana http://BOX:3000,
# Prometheus http://BOX:9090. See docs/deploy.md.

services:
  apo-morl:
    image: ${APO_IMAGE:-apo-morl:0.1.0}
    build:
      context: ..
      dockerfile: Dockerfile
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    restart: unless-stopped
    # The OPC UA server certificate names this host; a fixed hostname keeps it valid
    # across container re-creation (otherwise a new certificate on every upgrade).
    hostname: apo-morl-cell-01
    ports:
      - "8000:8000"
      - "4840:4840"
      - "8002:8002"  # the stop port: POST /estop and /stop only, off the REST event loop
    environment:
      APO_HTTP_PORT: "8000"
      APO_STOP_PORT: "8002"
      APO_OPCUA_PORT: "4840"
      APO_DATA_DIR: /var/lib/apo-morl
      APO_LOG_LEVEL: ${APO_LOG_LEVEL:-INFO}
      # Secrets come from deploy/.env (see env.example); the service refuses placeholders.
      APO_API_KEY_VIEWER: ${APO_API_KEY_VIEWER:?set APO_API_KEY_VIEWER in deploy/.env}
      APO_API_KEY_OPERATOR: ${APO_API_KEY_OPERATOR:?set APO_API_KEY_OPERATOR in deploy/.env}
      APO_API_KEY_ADMIN: ${APO_API_KEY_ADMIN:?set APO_API_KEY_ADMIN in deploy/.env}
      APO_OPCUA_USERS: ${APO_OPCUA_USERS:?set APO_OPCUA_USERS in deploy/.env}
    volumes:
      - apo-data:/var/lib/apo-morl
    # The image's HEALTHCHECK polls /readyz; the control loop wants a quiet CPU.
    cpus: 2
    # The control core asks for SCHED_FIFO 10; the service runs as uid 10001, which may
    # take a real-time priority up to RLIMIT_RTPRIO without any capability.
    ulimits:
      rtprio: 10
    mem_limit: 2g
    stop_grace_period: 15s

  prometheus:
    image: prom/prometheus:v2.53.2
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      - --web.enable-lifecycle
    ports:
      - "9090:9090"
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    depends_on:
      - apo-morl

  grafana:
    image: grafana/grafana:11.2.0
    restart: unless-stopped
    ports:
      - "3000:3000"
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD in deploy/.env}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/apo-morl.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    depends_on:
      - prometheus

volumes:
  apo-data:
  prometheus-data:
  grafana-data:
