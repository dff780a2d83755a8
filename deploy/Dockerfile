# Container image of the egomono4d service: the Ray runtime, the library and the CLI.
# Build:  docker build -f deploy/Dockerfile -t egomono4d:0.1.0 .
# Base: Ray's GPU image of the pinned Ray version (Python 3.11, CUDA); torch comes from the
# PyTorch index matching the image's CUDA.
ARG RAY_IMAGE=rayproject/ray:2.60.1-py311-gpu
FROM ${RAY_IMAGE}

ARG TORCH_SPEC="torch>=2.4"
ARG TORCH_INDEX=https://download.pytorch.org/whl/cu124

WORKDIR /opt/egomono4d
COPY pyproject.toml README.md ./
COPY egomono4d ./egomono4d
COPY service ./service
COPY jobs ./jobs

RUN pip install --no-cache-dir --index-url ${TORCH_INDEX} "${TORCH_SPEC}" \
 && pip install --no-cache-dir ".[metrics,refine,s3,gcs,train]" \
 && egomono4d --help >/dev/null

# Model weights are mounted (or fetched by an init container) at /models; never baked in.
# Token auth is on; the token itself comes from a Kubernetes Secret at run time (RAY_AUTH_TOKEN,
# deploy/kuberay/*.yaml), never from the image. Object-store credentials: the environment /
# fsspec config of the pod (IRSA, workload identity, a Secret as env), never a job spec.
ENV EGOMONO4D_MODELS=/models \
    RAY_AUTH_MODE=token
# The image's entrypoint is the CLI; KubeRay overrides the command for head/worker pods
# and runs `egomono4d run SPEC --address auto` as the RayJob entrypoint.
CMD ["egomono4d", "--help"]
