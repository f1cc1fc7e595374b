# One image for every teleassist service; docker-compose.yml picks the command.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
RUN pip install .
COPY models ./models-shipped
RUN useradd --create-home --uid 1000 teleassist && mkdir -p /data/models /data/demonstrations \
    && cp -r models-shipped/. /data/models/ && chown -R teleassist /data
USER teleassist
COPY scripts/warm_numba_cache.py ./scripts/
RUN python scripts/warm_numba_cache.py
