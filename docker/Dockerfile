# CPU image of fapc-server. Build from the repository root:
#   docker build -f docker/Dockerfile -t fapc-server:cpu .
# Multi-stage: wheels are built in a full image, the runtime image gets only the venv.
#
# Build arguments (defaults = a normal machine with internet):
#   PYTHON_IMAGE     base of both stages: a Debian-based image with python3.11 as `python`
#                    (python:3.11-slim; docker/build_offline.sh makes one with debootstrap)
#   TORCH_SPEC       the torch requirement (torch==2.13.0)
#   TORCH_INDEX_URL  where torch comes from: the CPU index, so pip never pulls a CUDA build
#   PIP_NO_INDEX     1 = install only from docker/wheels/ (no index at all; offline builds)
# docker/wheels/ (empty apart from its README unless docker/build_offline.sh filled it) is
# always given to pip as --find-links, so a local wheel there is preferred when it matches.
ARG PYTHON_IMAGE=python:3.11-slim

FROM ${PYTHON_IMAGE} AS build
ARG TORCH_SPEC=torch==2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# read by pip from the environment of the RUN steps below (0 = use the indexes)
ARG PIP_NO_INDEX=0
WORKDIR /src
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH PIP_DISABLE_PIP_VERSION_CHECK=1
COPY docker/wheels /wheels
# torch first, from TORCH_INDEX_URL (or /wheels), so the project install finds it satisfied.
RUN pip install --no-cache-dir --find-links /wheels --index-url "${TORCH_INDEX_URL}" \
      "${TORCH_SPEC}"
COPY pyproject.toml README.md ./
COPY fapc ./fapc
COPY server ./server
COPY client ./client
# The check runs outside /src (whose fapc/ would shadow the installed package) and fails
# the build when a CUDA torch slipped in (a wheel in /wheels or another index).
# [onnxruntime]: the light encoder's fastest CPU runtime (model.runtime auto, docs/model.md)
RUN pip install --no-cache-dir --find-links /wheels ".[onnxruntime]" \
 && cd / && python -c "import fapc.server, fapc.client, torch; \
assert torch.version.cuda is None, 'CUDA build of torch in the CPU image'; \
print('torch', torch.__version__)"

# No system libraries beyond the base: opencv-python-headless bundles its own (cv2 encodes
# and decodes JPEG/PNG without libGL/GLib; libgl1 would add 350 MB of Mesa).
FROM ${PYTHON_IMAGE}
# /snapshots: the snapshot folder (snapshots.path) when a volume is mounted there; owned by
# fapc so that a fresh named volume (which copies the image's folder) is writable.
RUN useradd --create-home --uid 10001 fapc && install -d -o fapc -g fapc /snapshots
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
