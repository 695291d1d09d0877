# Local deployment of ciqld: `CIQL_TOKEN=$(openssl rand -hex 16) docker compose up -d`, then
# `CIQL_TOKEN=... ciql --addr http://127.0.0.1:50051 info`. The database and checkpoints live
# in the named volume ciql-data; the token is required on every call except health.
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
    volumes:
      - ciql-data:/var/lib/ciql
    restart: unless-stopped
    # SIGTERM saves running jobs' runs; they resume at the next start.
    stop_grace_period: 90s

volumes:
  ciql-data: {}
