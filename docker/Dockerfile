# The console and pipeline in one image (CPU). Build from the repository root:
#   docker build -f docker/Dockerfile -t hrt1 .
FROM python:3.11-slim
WORKDIR /opt/hrt1
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
# torch first, CPU wheel: a plain `torch` would pull a multi-GB CUDA build.
# Point pip at a CPU-only torch index of your choice (PIP_INDEX_URL) when building outside the lab.
RUN pip install --no-cache-dir torch==2.13.0
COPY pyproject.toml README.md ./
COPY pipeline ./pipeline
COPY server ./server
COPY robot_bridge ./robot_bridge
COPY webui ./webui
RUN pip install --no-cache-dir .
# the default hand landmarker, installed as .ci/setup does: mediapipe 0.10.21 (the last wheel with
# its model files) without its declared deps (numpy<2, opencv-contrib would replace the project's),
# then the two it needs at run time; the check fails the build when the model files are missing
COPY .ci/requirements-extra.txt /tmp/requirements-extra.txt
RUN pip install --no-cache-dir --no-deps mediapipe==0.10.21 \
    && pip install --no-cache-dir -r /tmp/requirements-extra.txt \
    && python -c "from pipeline.hands.mediapipe_backend import model_bundle; model_bundle()"
# the operator console: bound to all interfaces inside the container, so the token is required
# everywhere (it is printed once and kept in /data/token); 8000 = web + API, 8080 = 3D view
VOLUME /data
EXPOSE 8000 8080
ENTRYPOINT ["hrt1"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000", "--viser-port", "8080", "--data", "/data"]
