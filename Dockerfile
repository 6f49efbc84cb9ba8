# The dat-mesh image: the supervisor (`dat-mesh`), the agent (`dat-mesh-agent`) and the
# injector (`dat-mesh-injector`), one image for every role of docker-compose.yml.
#
#   docker build -t dat-mesh .
#   docker run --rm dat-mesh simulate fig4 --out /tmp/run     # a shipped scenario, by name
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
# Only what the package needs, so the layer is not rebuilt by unrelated changes. README.m[d]:
# a wildcard, so the build does not fail where there is no README (setuptools only warns then).
# scenarios/: the wheel maps it into the package (dat_mesh/scenarios), so `dat-mesh run fig4`
# works in the image; docker-compose.yml mounts ./scenarios at /scenarios for its own files.
COPY pyproject.toml README.m[d] ./
COPY dat_mesh ./dat_mesh
COPY agents ./agents
COPY injector ./injector
COPY scenarios ./scenarios
RUN pip install . && rm -rf /src/build

# Unprivileged user; /results is created here so a fresh named volume inherits its owner.
RUN useradd --create-home --uid 10001 dat && mkdir -p /results && chown dat:dat /results
USER dat
WORKDIR /home/dat

ENTRYPOINT ["dat-mesh"]
CMD ["--help"]
