# One image for every service of docker-compose.yml; the entry point is the `hil` tool.
#
#   docker build -t baornn-hil:0.1.0 .                           # packages from the Python package index
#   pip download --only-binary=:all: --require-hashes -r requirements/runtime.txt -d wheels \
#       && docker build -t baornn-hil:0.1.0 .                    # offline, from ./wheels
#
# Either way it installs the lock's exact versions, each file checked against its hash
# (requirements/runtime.txt, made by `./hilw lock`), then the project without resolving anything more.
# With a ./wheels folder in the build context, nothing is fetched for Python: an air-gapped robot network
# builds it the same. The base is an argument: any Debian-based image with Python 3.11 and its venv module.
ARG BASE=python:3.11-slim

FROM ${BASE} AS build
LABEL org.baornn-hil.stage=build
WORKDIR /src
# `wheel[s]` copies the wheelhouse when there is one, and nothing when there is none
COPY pyproject.toml README.md requirements/runtime.txt wheel[s] /src/
COPY hil hil
COPY services services
COPY schemas schemas
RUN if ls /src/*.whl >/dev/null 2>&1; then index="--no-index --find-links /src"; else index=""; fi \
    && python3 -m venv /opt/hil \
    && /opt/hil/bin/pip install --no-cache-dir --disable-pip-version-check $index --require-hashes -r /src/runtime.txt \
    && /opt/hil/bin/pip install --no-cache-dir --disable-pip-version-check --no-deps --no-build-isolation /src \
    && /opt/hil/bin/pip uninstall --yes --quiet pip \
    && prefix=$(echo /opt/hil/lib/python3*/site-packages/cmeel.prefix) \
    && rm -rf "$prefix/include" "$prefix"/lib/*.a \
    && cd "$prefix/lib" \
    && md5sum *.so* | sort | awk '$1 == h { print keep, $2; next } { h = $1; keep = $2 }' \
       | while read -r keep copy; do ln -sf "$keep" "$copy"; done
# (wheels cannot hold symbolic links: libfoo.so, .so.6 and .so.6.0.5 come as three copies; one is kept)

FROM ${BASE}
# pinocchio's wheel links the GNU OpenMP runtime, which slim images do not ship
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && apt-get clean && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin \
    && useradd --create-home --uid 1000 --user-group hil \
    && mkdir /data /certs && chown hil:hil /data /certs
COPY --from=build /opt/hil /opt/hil
ENV PATH=/opt/hil/bin:$PATH

# not root; compose runs it as HIL_UID:HIL_GID (default 1000:1000), who must be able to write ./runs
USER hil
WORKDIR /data
ENTRYPOINT ["hil"]
