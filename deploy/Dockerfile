# The image of deploy/rayjob.yaml: Ray's GPU image of the same Ray version (rayVersion there),
# with the project installed from its own pyproject.toml, so its dependencies are listed once.
#
#   docker build -f deploy/Dockerfile -t YOUR-REGISTRY/motion-distill:0.1.0 .
FROM rayproject/ray:2.61.0-py311-gpu

WORKDIR /home/ray/motion-distill
COPY --chown=ray:users pyproject.toml README.md ./
COPY --chown=ray:users orchestration orchestration
COPY --chown=ray:users models models
COPY --chown=ray:users losses losses
COPY --chown=ray:users metrics metrics
COPY --chown=ray:users scenes scenes
# torch first, within pyproject's range: PyPI's Linux wheel is the CUDA build the GPUs need.
RUN pip install --no-cache-dir "torch>=2.4,<3" \
    && pip install --no-cache-dir . boto3
