# One image for every tagvio service: `docker compose up` runs one container per service
# (compose.yaml), each `tagvio run <service>`; the Zenoh router is the eclipse/zenoh image.
# Build: docker build -t tagvio .     Run one service: docker run --rm tagvio tagvio run detector --help
FROM python:3.11-slim-bookworm

# libgl/libglib: OpenCV's and pupil-apriltags' shared-library needs on a slim base;
# gcc/libc6-dev: pip compiles tagvio's Cython kernels (setup.py) at install
RUN apt-get update \
    && apt-get install -y --no-install-recommends libglib2.0-0 libgl1 gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
# dependencies first (cached layer), then the code
COPY pyproject.toml setup.py README.md ./
COPY tagvio/*.pyx tagvio/
RUN mkdir -p tagvio services apps \
    && touch tagvio/__init__.py services/__init__.py apps/__init__.py \
    && pip install . \
    && pip uninstall -y tagvio
COPY tagvio/ tagvio/
COPY services/ services/
COPY apps/ apps/
COPY configs/ configs/
COPY schemas/ schemas/
# bytecode compiled at build time: /app is root's and the services run as tagvio, so Python
# could not write it and would compile every module again at each (re)start (~0.1-0.2 s)
RUN pip install --no-deps -e . && python -m compileall -q tagvio services apps && tagvio --version

# run as an unprivileged user; /app/runs is where recordings and .rrd files go (a volume)
RUN useradd --create-home --uid 1000 tagvio && mkdir -p /app/runs && chown tagvio /app/runs
USER tagvio
ENTRYPOINT []
CMD ["tagvio", "--help"]
