# Local deployment of ciqld: `CIQL_TOKEN=$(openssl rand -hex 16) docker compose up -d`, then
# `CIQL_TOKEN=... ciql --addr http://127.0.0.1:50051 info`. The database and checkpoints live
# in the named volume ciql-data; the token is required on every call except health.
#
# The `cluster` profile: PostgreSQL, one ciqld serve that trains nothing (port 50052), two
# ciqld workers, and a shared artifact volume:
#   export CIQL_TOKEN=$(openssl rand -hex 16) CIQL_PG_PASSWORD=$(openssl rand -hex 16)
#   docker compose --profile cluster up -d postgres api worker-1 worker-2
#   ciql --addr http://127.0.0.1:50052 info
# A worker on another machine runs the same image with `worker --name NAME`, CIQL_DATABASE
# pointing at this PostgreSQL and CIQL_ARTIFACTS at the same shared folder (README: Cluster);
# or every process sets CIQL_ARTIFACTS=s3://BUCKET/PREFIX and the AWS_* variables instead of
# the shared volume (README: Artifacts in a bucket).
services:
  ciqld:
    build:
      context: .
      target: runtime
    image: ciql:0.1.0
    command: ["serve"]
    ports:
      - "127.0.0.1:50051:50051"
    environment:
      CIQL_TOKEN: ${CIQL_TOKEN:?set CIQL_TOKEN, e.g. export CIQL_TOKEN=$(openssl rand -hex 16)}
      CIQL_LOG: info
      # Prometheus metrics, reached on compose's network only (not published).
      CIQL_METRICS_ADDR: 0.0.0.0:9464
    volumes:
      - ciql-data:/var/lib/ciql
    restart: unless-stopped
    # SIGTERM saves running jobs' runs; they resume at the next start.
    stop_grace_period: 90s

  # The web dashboard (`ciql ui`) of the ciqld above, on http://127.0.0.1:8080: each browser
  # logs in with CIQL_TOKEN. For the cluster profile's API: CIQL_UI_ADDR=http://api:50051.
  ui:
    image: ciql:0.1.0
    entrypoint: ["/opt/ciql/bin/ciql"]
    command: ["ui", "--listen", "0.0.0.0:8080"]
    ports:
      - "127.0.0.1:8080:8080"
    environment:
      CIQL_ADDR: ${CIQL_UI_ADDR:-http://ciqld:50051}
    # The image's own check asks gRPC health of a ciqld; the dashboard answers HTTP.
    healthcheck:
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /login HTTP/1.0\\r\\n\\r\\n' >&3 && head -1 <&3 | grep -q ' 200 '"]
      interval: 30s
      timeout: 5s
    restart: unless-stopped

  postgres:
    profiles: ["cluster"]
    image: postgres:15-bookworm
    environment:
      POSTGRES_USER: ciql
      # Not `${...:?}`: compose interpolates every service, also those of profiles not started,
      # so a mandatory value here would stop `docker compose up` of the single server. Without
      # it PostgreSQL refuses to initialise and says so in its log.
      POSTGRES_PASSWORD: ${CIQL_PG_PASSWORD:-}
      POSTGRES_DB: ciql
    volumes:
      - ciql-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "ciql", "-d", "ciql"]
      interval: 5s
      retries: 12
    restart: unless-stopped

  api:
    profiles: ["cluster"]
    image: ciql:0.1.0
    command: ["serve", "--max-concurrent-jobs", "0", "--name", "api"]
    ports:
      - "127.0.0.1:50052:50051"
    environment:
      CIQL_TOKEN: ${CIQL_TOKEN:?set CIQL_TOKEN}
      CIQL_DATABASE: postgres://ciql:${CIQL_PG_PASSWORD:-}@postgres:5432/ciql
      CIQL_ARTIFACTS: /var/lib/ciql-artifacts
      CIQL_LOG: info
      CIQL_METRICS_ADDR: 0.0.0.0:9464
    volumes:
      - ciql-artifacts:/var/lib/ciql-artifacts
    depends_on:
      postgres:
        condition: service_healthy
    restart: unless-stopped
    stop_grace_period: 30s

  worker-1:
    profiles: ["cluster"]
    image: ciql:0.1.0
    command: ["worker", "--name", "worker-1"]
    environment:
      CIQL_DATABASE: postgres://ciql:${CIQL_PG_PASSWORD:-}@postgres:5432/ciql
      CIQL_ARTIFACTS: /var/lib/ciql-artifacts
      CIQL_LOG: info
      CIQL_METRICS_ADDR: 0.0.0.0:9464
      CIQL_HEALTH_FILE: /tmp/ciql-health.json
    # A worker serves no gRPC: the image's check would fail for ever. Healthy is its own
    # heartbeat within the lease (30 s) and the database answering it.
    healthcheck:
      test: ["CMD", "/opt/ciql/bin/ciqld", "health"]
      interval: 10s
      timeout: 5s
      start_period: 30s
    volumes:
      - ciql-artifacts:/var/lib/ciql-artifacts
    depends_on:
      postgres:
        condition: service_healthy
    restart: unless-stopped
    # SIGTERM: running jobs save their runs and go back to the queue for any worker.
    stop_grace_period: 90s

  worker-2:
    profiles: ["cluster"]
    image: ciql:0.1.0
    command: ["worker", "--name", "worker-2"]
    environment:
      CIQL_DATABASE: postgres://ciql:${CIQL_PG_PASSWORD:-}@postgres:5432/ciql
      CIQL_ARTIFACTS: /var/lib/ciql-artifacts
      CIQL_LOG: info
      CIQL_METRICS_ADDR: 0.0.0.0:9464
      CIQL_HEALTH_FILE: /tmp/ciql-health.json
    # A worker serves no gRPC: the image's check would fail for ever. Healthy is its own
    # heartbeat within the lease (30 s) and the database answering it.
    healthcheck:
      test: ["CMD", "/opt/ciql/bin/ciqld", "health"]
      interval: 10s
      timeout: 5s
      start_period: 30s
    volumes:
      - ciql-artifacts:/var/lib/ciql-artifacts
    depends_on:
      postgres:
        condition: service_healthy
    restart: unless-stopped
    stop_grace_period: 90s

  # The `observability` profile: Prometheus scraping every ciqld process above (whichever
  # profile runs them) and Grafana with the ciql board (deploy/grafana), on loopback:
  #   export CIQL_GRAFANA_PASSWORD=$(openssl rand -hex 16)
  #   docker compose --profile observability up -d prometheus grafana
  #   open http://127.0.0.1:3000 (admin / $CIQL_GRAFANA_PASSWORD), board "ciql"
  prometheus:
    profiles: ["observability"]
    image: prom/prometheus:v2.55.1
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus", "--storage.tsdb.retention.time=15d"]
    ports:
      - "127.0.0.1:9090:9090"
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ciql-prometheus:/prometheus
    restart: unless-stopped

  grafana:
    profiles: ["observability"]
    image: grafana/grafana-oss:11.4.0
    # The admin password is required when this profile starts, not when compose reads the file
    # (it interpolates every service, also those of profiles not started).
    entrypoint: ["/bin/sh", "-c", "if [ -z \"$$GF_SECURITY_ADMIN_PASSWORD\" ]; then echo 'set CIQL_GRAFANA_PASSWORD, e.g. export CIQL_GRAFANA_PASSWORD=$$(openssl rand -hex 16)' >&2; exit 1; fi; exec /run.sh"]
    ports:
      - "127.0.0.1:3000:3000"
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${CIQL_GRAFANA_PASSWORD:-}
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/ciql.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
      - ciql-grafana:/var/lib/grafana
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  ciql-data: {}
  ciql-pg: {}
  ciql-artifacts: {}
  ciql-prometheus: {}
  ciql-grafana: {}
