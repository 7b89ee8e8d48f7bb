# One image for every kinopush service; the command picks the service (ENTRYPOINT kinopush).
# BASE_IMAGE: a Debian-based image with python3 (>= 3.11) and its venv module: the official
# python:3.11-slim by default, or a Debian bootstrap imported as an image where no image registry
# is reachable (tests/compose/run.sh builds one; README, "Docker").
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
# gcc + libc6-dev compile the friction FMU below; EGL/GL let MuJoCo render offscreen (videos).
# Installed only if the base image lacks them.
RUN missing=""; for p in gcc libc6-dev libegl1 libgl1; do \
        dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done; \
    if [ -n "$missing" ]; then apt-get update && apt-get install -y --no-install-recommends $missing \
        && rm -rf /var/lib/apt/lists/*; fi
# a venv: works on both bases (Debian's own python3 refuses system-wide pip installs, PEP 668)
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /opt/kinopush
COPY pyproject.toml README.md ./
COPY services services
COPY protocol protocol
COPY models models
COPY fmu fmu
COPY scenarios scenarios
# a regular (not editable) install: the package carries its share/ data; the FMU is built into
# the user cache (~/.cache/kinopush), outside the package
RUN pip install --no-cache-dir . && kinopush fmu build
ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1 OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1
ENTRYPOINT ["kinopush"]
