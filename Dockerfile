# exoassist service image: API + page on 8000, viser 3D view on 8080.
# Stage 1 builds the page with Node.js 20; stage 2 runs the Python service.
FROM node:20-bookworm-slim AS frontend
WORKDIR /src/frontend
COPY frontend/package.json frontend/package-lock.json ./
RUN npm ci --no-audit --no-fund --loglevel=error
COPY frontend/ ./
RUN npm run build

FROM python:3.11-slim-bookworm
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends gcc libc6-dev curl \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY requirements.lock pyproject.toml README.md ./
RUN python -m venv /app/.venv && /app/.venv/bin/pip install --no-cache-dir -r requirements.lock
COPY backend/ backend/
COPY models/ models/
RUN /app/.venv/bin/pip install --no-cache-dir --no-deps -e .
COPY --from=frontend /src/frontend/dist frontend/dist
ENV PATH=/app/.venv/bin:$PATH EXOASSIST_DATA=/data
VOLUME /data
EXPOSE 8000 8080
# The same command as `make run`, listening on all interfaces (EXOASSIST_TOKEN is then required).
CMD ["exoassist", "serve", "--host", "0.0.0.0", "--port", "8000", "--viser-port", "8080"]
