# The edge-controller runtime image: HTTP on 8000, zenoh on 7447, no torch.
#   docker build -t wncs-edge .                                  (base: python:3.11-slim)
#   docker build --build-arg BASE_IMAGE=my/python:3.11 -t wncs-edge .
#   docker run -p 8000:8000 -p 7447:7447 wncs-edge
# Secured (docs/service.md, Security): secrets mounted read-only at /etc/wncs, e.g.
#   docker run -p 8000:8000 -p 7447:7447 -v /srv/wncs:/etc/wncs:ro --env-file /srv/wncs.env \
#     -e WNCS_ZENOH__LISTEN='["tls/0.0.0.0:7447"]' -e WNCS_ZENOH__USERS=/etc/wncs/zenoh-users \
#     -e WNCS_ZENOH__TLS_CERT=/etc/wncs/tls/service.pem -e WNCS_ZENOH__TLS_KEY=/etc/wncs/tls/service.key \
#     -e WNCS_ZENOH__ACL=/etc/wncs/zenoh-acl.json5 wncs-edge
# With an HTTP token set (WNCS_SECURITY__TOKEN) and zenoh left open the service refuses to start.
# Dependencies come from a wheelhouse in build/wheels/ when it holds wheels (made outside
# the image, e.g. `pip wheel -w build/wheels ".[service]" "setuptools>=68"`; no index is
# contacted then), else from the package index (PIP_INDEX_URL overrides it).
# The slot kernels (wncs/kernels.py, numba) are compiled here (python -P: the installed
# package, not /src) into its cache, site-packages/wncs/__pycache__/numba, which the image
# ships read-only: the service loads them at start, before /readyz; on a CPU other than the
# build host's it compiles them in memory at start (seconds) and writes nothing. No
# compiler and no writable cache at run time; WNCS_KERNELS=numpy runs the numpy references.
# Works with the classic builder and with BuildKit.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
ARG PIP_INDEX_URL
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
# The wildcard lets the build go on when build/wheels does not exist (pyproject.toml always
# matches); the wheels land in /tmp/wheels.
COPY pyproject.toml build/wheel[s] /tmp/wheels/
COPY pyproject.toml README.md ./
COPY wncs wncs
COPY service service
# runtime dependencies only: the package and its 'service' extra (no train, no dev, no torch)
RUN set -eu; \
    python3 -m venv /opt/venv; \
    if ls /tmp/wheels/*.whl >/dev/null 2>&1; then \
      echo "installing from the wheelhouse"; \
      /opt/venv/bin/pip install --no-index --find-links /tmp/wheels ".[service]"; \
    else \
      echo "installing from the package index"; \
      /opt/venv/bin/pip install ${PIP_INDEX_URL:+--index-url "$PIP_INDEX_URL"} ".[service]"; \
    fi; \
    /opt/venv/bin/python -c "import importlib.util as u, sys; sys.exit('torch is installed' if u.find_spec('torch') else 0)"; \
    /opt/venv/bin/python -c "import service.app, onnxruntime, zenoh, uvicorn, prometheus_client"; \
    /opt/venv/bin/python -P -c "import sys; from wncs import kernels; \
sys.exit(0 if kernels.warm(kernels.DEFAULT_CACHE) else f'slot kernels: {kernels.status()}')"; \
    /opt/venv/bin/pip uninstall -y -q pip setuptools wheel 2>/dev/null || true; \
    rm -rf /tmp/wheels

FROM ${BASE_IMAGE} AS runtime
LABEL org.opencontainers.image.title="wncs-edge" \
      org.opencontainers.image.description="Edge controller for wireless networked control systems: HTTP /step (8000) and zenoh (7447)"
RUN set -eu; \
    getent group wncs >/dev/null || groupadd --system --gid 10001 wncs; \
    getent passwd wncs >/dev/null || useradd --system --uid 10001 --gid 10001 \
        --create-home --home-dir /home/wncs --shell /usr/sbin/nologin wncs; \
    mkdir -p /app /var/lib/wncs /etc/wncs; \
    chown 10001:10001 /var/lib/wncs
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
# read-only for the service user: only the state directory is writable; /etc/wncs is where
# credentials, certificates and the zenoh ACL are mounted (docker run -v …:/etc/wncs:ro)
COPY scenarios scenarios
COPY models models
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    WNCS_ROOT=/app \
    WNCS_HOST=0.0.0.0 \
    WNCS_PORT=8000 \
    WNCS_ZENOH__ENABLED=true \
    WNCS_ZENOH__LISTEN='["tcp/0.0.0.0:7447"]' \
    WNCS_STATE__DIR=/var/lib/wncs
USER 10001:10001
EXPOSE 8000 7447
VOLUME ["/var/lib/wncs"]
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD ["python", "-c", "import sys, urllib.request as u; sys.exit(0 if u.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"]
STOPSIGNAL SIGTERM
CMD ["python", "-m", "service"]

# The simulator harness (python -m sim) on top of the runtime image, for deploy/compose.yaml:
#   docker build --target sim -t wncs-edge-sim .
# sim/ needs nothing the runtime image lacks (numpy, gymnasium, zenoh, the scenarios).
FROM runtime AS sim
COPY sim sim
RUN python -c "import sim.transports, sim.harness"
CMD ["python", "-m", "sim", "run", "--help"]

# The default target stays the runtime image (docker build . and scripts/docker-smoke).
FROM runtime
