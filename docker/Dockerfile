# CPU image of fapc-server. Build from the repository root:
#   docker build -f docker/Dockerfile -t fapc-server:cpu .
# Multi-stage: wheels are built in a full image, the runtime image gets only the venv.
FROM python:3.11-slim AS build
WORKDIR /src
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first, from the CPU index, so pip never pulls a CUDA build into this image.
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY fapc ./fapc
COPY server ./server
COPY client ./client
RUN pip install --no-cache-dir .

FROM python:3.11-slim
RUN useradd --create-home --uid 10001 fapc \
 && apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*
COPY --from=build /opt/venv /opt/venv
COPY docker/healthcheck.py /app/docker/healthcheck.py
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 FAPC_HOST=[::] FAPC_PORT=50051
USER fapc
WORKDIR /home/fapc
EXPOSE 50051 9464
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
  CMD ["python", "/app/docker/healthcheck.py", "--target", "localhost:50051"]
# SIGTERM drains: health NOT_SERVING, no new sessions, in-flight frames finish (grace_s).
STOPSIGNAL SIGTERM
ENTRYPOINT ["fapc-server"]
CMD ["--log-format", "json"]
