# pipebed job server: `docker build -f deploy/Dockerfile -t pipebed .` from the repository root,
# then `docker run -p 8000:8000 -e PIPEBED_TOKEN=... -v pipebed-data:/data \
#   -v pipebed-numba:/cache/numba pipebed`.

FROM python:3.11-slim-bookworm AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY engine engine
COPY server server
COPY client client
COPY viewer viewer
COPY pipebed pipebed
RUN pip install --no-cache-dir --prefix=/install "./[all]"

FROM python:3.11-slim-bookworm
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/cache/numba \
    PIPEBED_DATA_DIR=/data
COPY --from=build /install /usr/local
RUN groupadd --system --gid 10001 pipebed \
    && useradd --system --uid 10001 --gid 10001 --create-home pipebed \
    && mkdir -p /data /cache/numba \
    && chown pipebed:pipebed /data /cache/numba
USER 10001:10001
WORKDIR /home/pipebed
# Compile every kernel into the image's cache (minutes, once, at build time), so that the first
# job starts stepping in seconds. This comes before VOLUME: a build step's writes to a volume
# path are discarded. A new named volume starts as a copy of this cache. Numba keys the cache by
# CPU: on a host whose CPU differs from the build machine's, the first job compiles again.
RUN pipebed compile
VOLUME ["/data", "/cache/numba"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4)"]
ENTRYPOINT ["pipebed"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
