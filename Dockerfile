# The fleet's agents (fleet up, fleet agent ...) as an image: docker-compose.yml runs the
# bridges, the controllers and `fleet up` from it.  Nothing of ArduPilot is in here: the
# rovers run in their own (SITL) containers and are reached over MAVLink/TCP.
FROM python:3.11-slim

# Headless figures; log lines as they happen (docker logs).
ENV MPLBACKEND=Agg \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
# Every dependency (eclipse-zenoh, pymavlink, numpy, matplotlib, mcap, foxglove-sdk) ships
# manylinux wheels for CPython 3.11, so no compiler is needed.
COPY pyproject.toml README.md ./
COPY fleet ./fleet
RUN pip install .
COPY configs ./configs

ENTRYPOINT ["fleet"]
CMD ["--help"]
