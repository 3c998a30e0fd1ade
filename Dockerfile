# endo-ik service image: the ONNX policy served over Zenoh. No torch: the service needs none.
#   docker build -t endo-ik-service .                                   # BASE_IMAGE: any Debian-like Python 3.11
#   docker run ... --entrypoint endo-ik endo-ik-service site init site   # a site: CA, certificates, configs
#   docker run -p 7447:7447 --user "$(id -u):$(id -g)" -v "$PWD/site/services/service-left:/etc/endo-ik:ro" \
#       -v "$PWD/recordings:/data/recordings" endo-ik-service --instrument left      (README, Deployment)
# scripts/image_check.py builds and runs it exactly so (with podman); tests/test_install.py runs its install,
# start and health commands in a clean virtual environment.
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

# The service's own environment, apart from the base's Python (and its PEP 668 marker, if any). The kernels'
# compiled cache is baked in at build time (ready in about two seconds instead of compiling at every start)
# and world-writable, so that any uid can run the image (Kubernetes and OpenShift pick one).
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/endo-ik/bin:$PATH \
    NUMBA_CACHE_DIR=/opt/endo-ik-cache/numba \
    ENDO_IK_RECORDINGS=/data/recordings \
    ENDO_IK_RUNTIME_FILE=/tmp/endo-ik-serve.json \
    ZENOH_CONFIG=/etc/endo-ik/service.json5

RUN python3 -m venv /opt/endo-ik \
    && useradd --no-create-home --home-dir /data --uid 10001 endo \
    && mkdir -p /data/recordings "$NUMBA_CACHE_DIR" \
    && chmod 1777 /data/recordings

# Exact versions of every third-party package the service runs (requirements/service.txt, kept current with
# pyproject.toml by tests/test_lock.py), then the project itself without resolving anything again.
WORKDIR /src
COPY requirements/service.txt requirements/service.txt
RUN python -m pip install --no-cache-dir -r requirements/service.txt
COPY pyproject.toml README.md ./
COPY service ./service
COPY training ./training
COPY schemas ./schemas
RUN python -m pip install --no-cache-dir --no-deps .
WORKDIR /data
RUN rm -rf /src && endo-ik warm-up && chmod -R a+rwX /opt/endo-ik-cache

USER 10001
VOLUME ["/data/recordings"]
EXPOSE 7447/tcp
STOPSIGNAL SIGTERM
# Secure by default: the service serves the site's identity mounted at /etc/endo-ik (ZENOH_CONFIG above: a folder
# of `endo-ik site init`, services/<service>/, its service.json5, certificate and key), mutual TLS on every link
# and the site's access rules; without it, it says what to mount and exits 2. Arguments after the image name
# (`--instrument left`) replace CMD, not that. The health check asks the service of this container, on whatever
# endpoint it listens (it writes ENDO_IK_RUNTIME_FILE), with the same identity.
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
    CMD ["endo-ik", "health", "--self", "--config", "/etc/endo-ik/client.json5", "--timeout", "3"]
ENTRYPOINT ["endo-ik", "serve"]
CMD ["--recordings", "/data/recordings"]
