# docker compose up --build   (set EXOASSIST_TOKEN: the service listens beyond loopback and refuses to start without it)
services:
  exoassist:
    build: .
    image: exoassist:latest
    ports:
      - "8000:8000"
      - "8080:8080"
    environment:
      EXOASSIST_TOKEN: ${EXOASSIST_TOKEN:?set EXOASSIST_TOKEN to the token that may change sessions}
      EXOASSIST_DATA: /data
    volumes:
      - exoassist-data:/data
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/api/health"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 20s
    stop_signal: SIGTERM
    stop_grace_period: 15s
    restart: unless-stopped

volumes:
  exoassist-data:
