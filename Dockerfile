# One image for every kinopush service; the command picks the service.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev libegl1 libgl1 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/kinopush
COPY pyproject.toml README.md ./
COPY services services
COPY protocol protocol
COPY models models
COPY fmu fmu
COPY scenarios scenarios
RUN pip install --no-cache-dir . && kinopush fmu build
ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1 OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1
ENTRYPOINT ["kinopush"]
