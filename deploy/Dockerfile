# One image for the scheduler and the workers. PoCL's CPU device comes with the
# pocl-binary-distribution wheel, so no OpenCL driver is needed on the host.
FROM python:3.11-slim
RUN useradd --create-home rayfarm
WORKDIR /opt/rayfarm
COPY pyproject.toml README.md ./
COPY rayfarm ./rayfarm
RUN pip install --no-cache-dir .
USER rayfarm
ENTRYPOINT ["rayfarm"]
