# Multi-stage build of terrasense with its libtorch (from the pinned PyTorch wheel).
# Build from the repository root:  docker build -f docker/Dockerfile -t terrasense .
# Not built in this project's CI (no Docker engine there); kept simple and checked by reading.

FROM rust:1.95-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-venv && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY scripts/ scripts/
# The venv (torch==2.13.0 + ImageNet weights) is its own layer: it changes rarely.
# A fixed venv path, so the binary's rpath (torch/lib inside it) is the same in the runtime stage.
ENV TERRASENSE_VENV=/opt/venv
RUN bash scripts/setup-venv.sh
COPY . .
RUN bash scripts/setup-venv.sh \
 && VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH LIBTORCH_USE_PYTORCH=1 cargo build --release --locked

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates libgomp1 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home /var/lib/terrasense terrasense
# The binary's rpath points at the venv's torch/lib, so the libraries keep their build path.
# libtorch_cuda is linked (for --device auto on GPU hosts) and needs the nvidia-* wheels' libs.
COPY --from=build /opt/venv/lib/python3.11/site-packages/torch/lib /opt/venv/lib/python3.11/site-packages/torch/lib
COPY --from=build /opt/venv/lib/python3.11/site-packages/nvidia /opt/venv/lib/python3.11/site-packages/nvidia
COPY --from=build /opt/venv/share/terrasense /opt/venv/share/terrasense
COPY --from=build /src/target/release/terrasense /usr/local/bin/terrasense
ENV TERRASENSE_DATA_DIR=/var/lib/terrasense/data \
    TERRASENSE_WEIGHTS=/opt/venv/share/terrasense/efficientnet-lite0.safetensors \
    OMP_NUM_THREADS=1
RUN mkdir -p /var/lib/terrasense/data && chown -R terrasense /var/lib/terrasense
USER terrasense
VOLUME /var/lib/terrasense/data
EXPOSE 8080
ENTRYPOINT ["terrasense"]
CMD ["serve", "--bind", "0.0.0.0:8080"]
