# endo-ik service image: the ONNX policy served over Zenoh. No torch: the service needs none.
#   docker build -t endo-ik-service .
#   docker run --net=host endo-ik-service                       # a peer on the host's network
#   docker run -p 7447:7447 -v $PWD/recordings:/data/recordings endo-ik-service
# The install, start and health commands below are the ones tests/test_install.py runs outside Docker.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    ENDO_IK_RECORDINGS=/data/recordings

RUN useradd --create-home --uid 10001 endo \
    && mkdir -p /data/recordings \
    && chown endo:endo /data/recordings

WORKDIR /app
COPY pyproject.toml README.md ./
COPY service ./service
COPY training ./training
COPY schemas ./schemas
RUN python -m pip install --no-cache-dir .

USER endo
VOLUME ["/data/recordings"]
EXPOSE 7447/tcp
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
    CMD ["endo-ik", "health", "--connect", "tcp/127.0.0.1:7447", "--timeout", "3"]
ENTRYPOINT ["endo-ik", "serve"]
CMD ["--listen", "tcp/0.0.0.0:7447", "--recordings", "/data/recordings"]
