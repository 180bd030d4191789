# One image for every Tri-System process: the Brain, Cerebellum and Critic servers, the orchestrator and the robot
# agent (twin by default). docker/compose.yaml gives each service its command; the image's entry point is the
# project's `trisystem` console script.
#
# Build from the repository root (the compose file does this):
#   docker build -f docker/Dockerfile -t trisystem:local .
# BASE is any Debian bookworm image with python3.11 (and python3.11-venv on plain Debian); where no registry can be
# reached, scripts/base-image.sh makes one with mmdebstrap. Wheels placed in docker/wheels/ are installed from
# there (the CPU torch wheel where the index would give a CUDA build); without them pip takes torch from the index.
ARG BASE=python:3.11-slim

# What pip installs: the runtime dependencies of pyproject.toml (its dev tools stay out), pinned by requirements.lock.
# Derived in a stage of its own so that edits elsewhere in pyproject.toml leave the dependency layer cached.
FROM ${BASE} AS spec
COPY pyproject.toml requirements.lock /src/
RUN python3 -c 'import tomllib; print("\n".join(tomllib.load(open("/src/pyproject.toml", "rb"))["project"]["dependencies"]))' \
      > /src/runtime-requirements.txt

FROM ${BASE} AS build
# The system CA bundle, not pip's own: where TLS is intercepted only the system bundle holds the proxy's CA.
ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:$PATH
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
RUN python3 -m venv /opt/venv
# Dependencies first, in their own layer: they change far less often than the code.
COPY --from=spec /src/runtime-requirements.txt /src/requirements.lock /src/
COPY docker/wheels/ /wheels/
RUN shopt -s nullglob \
 && local_wheels=(/wheels/*.whl) \
 && pip install --find-links /wheels -c /src/requirements.lock -r /src/runtime-requirements.txt "${local_wheels[@]}"
# The source tree is the installed code: /app keeps the task vocabulary and committed checkpoints beside the modules.
# Byte code is compiled here (pip did the same for the dependencies): the runtime user cannot write /app.
COPY . /app
WORKDIR /app
RUN rm -rf /app/docker/wheels \
 && python -m trisystem.protogen \
 && site_packages=$(python -c 'import sysconfig; print(sysconfig.get_path("purelib"))') \
 && echo /app > "$site_packages/trisystem-app.pth" \
 && printf '#!/opt/venv/bin/python\nimport sys\n\nfrom trisystem.cli import main\n\nsys.exit(main())\n' \
      > /opt/venv/bin/trisystem \
 && chmod 755 /opt/venv/bin/trisystem \
 && python -m compileall -q /app

FROM ${BASE} AS runtime
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# The twin renders its cameras with EGL (Mesa's software renderer; PyOpenGL also wants libOpenGL): bases without
# those libraries get them here.
# Versions are left to the base's Debian release: pinning them would tie the image to one point release.
# hadolint ignore=DL3008
RUN if ! { ldconfig -p | grep -q libEGL_mesa.so.0 && ldconfig -p | grep -q libOpenGL.so.0; }; then \
      apt-get update \
      && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libopengl0 libgl1 \
      && rm -rf /var/lib/apt/lists/*; \
    fi \
 && useradd --system --uid 10001 --user-group --create-home --home-dir /home/trisystem --shell /usr/sbin/nologin trisystem \
 && install -d -o trisystem -g trisystem /var/lib/trisystem
COPY --from=build /opt/venv /opt/venv
COPY --from=build /app /app
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    TRISYSTEM_HOME=/var/lib/trisystem
USER 10001:10001
WORKDIR /var/lib/trisystem
# Runs, traces and recordings; mount a volume here to keep them.
VOLUME ["/var/lib/trisystem"]
ENTRYPOINT ["trisystem"]
CMD ["--help"]
