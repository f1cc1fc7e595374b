# One image for every teleassist service; docker-compose.yml picks the command. The wheel holds the services, the
# library and the shipped models (model-training installs them into its empty store on /data).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /src
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY models ./models
COPY scripts/warm_numba_cache.py ./scripts/
RUN pip install . && useradd --create-home --uid 1000 teleassist && mkdir /data && chown teleassist /data
USER teleassist
RUN python scripts/warm_numba_cache.py
# Run from the home folder, not the sources: `python -m services.<name>` then imports the installed package.
WORKDIR /home/teleassist
