# The edge-controller runtime image: HTTP on 8000, zenoh on 7447, no torch.
#   docker build -t wncs-edge .                        (base: python:3.11-slim)
#   docker build --build-arg BASE_IMAGE=my/python:3.11 -t wncs-edge .
#   docker run -p 8000:8000 -p 7447:7447 wncs-edge
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
ARG PIP_INDEX_URL
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY wncs wncs
COPY service service
# runtime dependencies only: the package and its 'service' extra (no train, no dev, no torch)
RUN python3 -m venv /opt/venv \
 && /opt/venv/bin/pip install ${PIP_INDEX_URL:+--index-url "$PIP_INDEX_URL"} ".[service]" \
 && /opt/venv/bin/python -c "import importlib.util as u, sys; sys.exit(bool(u.find_spec('torch')))"

FROM ${BASE_IMAGE}
RUN (getent passwd wncs >/dev/null || useradd --system --uid 10001 --create-home --home-dir /app wncs) \
 && mkdir -p /app /var/lib/wncs && chown wncs /app /var/lib/wncs
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
COPY --chown=wncs scenarios scenarios
COPY --chown=wncs models models
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    WNCS_ROOT=/app \
    WNCS_HOST=0.0.0.0 \
    WNCS_PORT=8000 \
    WNCS_ZENOH__ENABLED=true \
    WNCS_ZENOH__LISTEN='["tcp/0.0.0.0:7447"]' \
    WNCS_STATE__DIR=/var/lib/wncs
USER wncs
EXPOSE 8000 7447
VOLUME ["/var/lib/wncs"]
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD ["python", "-c", "import sys, urllib.request as u; sys.exit(0 if u.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"]
CMD ["python", "-m", "service"]
