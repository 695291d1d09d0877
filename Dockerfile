# ciqld in a container. The build stage runs the project's own `make build` (its `make deps`
# limited to what a build needs, CIQL_DEPS=build); the runtime stage holds the binaries, the native libraries
# beside them (rpath $ORIGIN/../lib), the robosuite assets, and EGL with Mesa's software
# renderer (videos, with no GPU), run as a non-root user.

FROM rust:1.95-bookworm AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-pip make \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
# CIQL_DEPS=build: what building needs, not what only the tests use (PostgreSQL's server,
# Chromium, Prometheus, the Python SDK's test environment).
RUN CIQL_DEPS=build make build
RUN mkdir -p /opt/ciql/bin /opt/ciql/lib \
 && cp target/release/ciqld target/release/ciql /opt/ciql/bin/ \
 && cp -a .deps/libtorch/lib/. .deps/mujoco/lib/. /opt/ciql/lib/ \
 && cp -a .deps/robosuite/assets /opt/ciql/assets \
 && cp .deps/robosuite/LICENSE /opt/ciql/assets/LICENSE.robosuite

FROM debian:bookworm-slim AS runtime
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates libstdc++6 \
      libegl1 libegl-mesa0 libgl1-mesa-dri \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /var/lib/ciql ciql \
 && mkdir -p /var/lib/ciql /var/lib/ciql-artifacts \
 && chown ciql /var/lib/ciql /var/lib/ciql-artifacts
COPY --from=build /opt/ciql /opt/ciql
ENV CIQL_DATA_DIR=/var/lib/ciql \
    CIQL_LISTEN=0.0.0.0:50051 \
    CIQL_ASSETS=/opt/ciql/assets \
    PATH=/opt/ciql/bin:$PATH
VOLUME ["/var/lib/ciql"]
USER ciql
EXPOSE 50051
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s \
  CMD ["/opt/ciql/bin/ciql", "--addr", "http://127.0.0.1:50051", "health"]
ENTRYPOINT ["/opt/ciql/bin/ciqld"]
CMD ["serve"]
