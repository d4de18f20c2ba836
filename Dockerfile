# The fleet's agents (fleet up, fleet agent ...) as an image: docker-compose.yml runs the
# bridges, the controllers and `fleet up` from it.  Nothing of ArduPilot is in here: the
# rovers run in their own (SITL) containers and are reached over MAVLink/TCP.
FROM python:3.11-slim

# Headless figures; log lines as they happen (docker logs).
ENV MPLBACKEND=Agg \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# The agents run as this user, never as root (compose may pick another uid: FLEET_UID, to own ./keys).
ARG FLEET_UID=1000
ARG FLEET_GID=1000
RUN groupadd --gid "$FLEET_GID" fleet && useradd --uid "$FLEET_UID" --gid fleet --create-home --shell /usr/sbin/nologin fleet

WORKDIR /app
# The dependencies first, in their own layer, from pyproject.toml alone: a change to the code rebuilds
# only the layers below.  Every dependency (eclipse-zenoh, cryptography, pymavlink, numpy, matplotlib,
# mcap, foxglove-sdk) ships manylinux wheels for CPython 3.11, so no compiler is needed.
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt
# Then the code, installed without touching the dependencies.
COPY README.md ./
COPY fleet ./fleet
RUN pip install --no-deps . && rm -rf build
COPY configs ./configs
RUN mkdir -p /app/runs && chown fleet:fleet /app/runs

USER fleet
ENTRYPOINT ["fleet"]
CMD ["--help"]
