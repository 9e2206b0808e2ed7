# aircode-db server: embedded SQLite + FAISS, data on a volume.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app

# CPU-only torch first, so the server extra does not pull a CUDA build.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

COPY pyproject.toml README.md ./
COPY schemas ./schemas
COPY server ./server
COPY client ./client
RUN pip install '.[server]'

ENV AIRCODE_DATA_DIR=/data
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
  CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"

# Binding 0.0.0.0 needs API keys (aircode-db keys create ...) or --insecure for a trusted network.
CMD ["aircode-db", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
