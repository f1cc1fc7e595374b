# The teleassist stack: a Zenoh router and the four services, with the same commands as the local launcher
# (services/stack.py; tests/system/test_compose.py holds the two together).
#   docker compose up                      # planar NDT scenario, REST on http://localhost:8000/docs
#   TELEASSIST_API_TOKEN=... docker compose up
# Zenoh clients of your own connect to tcp/localhost:7447.
name: teleassist

x-service: &service
  build: .
  image: teleassist:0.1.0
  restart: unless-stopped
  depends_on:
    - zenoh
  environment: &environment
    OPENBLAS_NUM_THREADS: "1"
    TELEASSIST_LOG_LEVEL: INFO

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    ports:
      - "7447:7447"
    environment:
      RUST_LOG: info

  arm-simulation:
    <<: *service
    command: ["python", "-m", "services.arm_simulation", "--namespace", "default", "--connect", "tcp/zenoh:7447",
              "--no-multicast-scouting", "--robot", "planar", "--seed", "0"]

  assistance-fusion:
    <<: *service
    command: ["python", "-m", "services.assistance_fusion", "--namespace", "default", "--connect", "tcp/zenoh:7447",
              "--no-multicast-scouting", "--api-url", "http://model-training:8000"]
    environment:
      <<: *environment
      TELEASSIST_API_TOKEN: ${TELEASSIST_API_TOKEN:?set TELEASSIST_API_TOKEN to a secret of 16 characters or more}

  model-training:
    <<: *service
    command: ["python", "-m", "services.model_training", "--namespace", "default", "--connect", "tcp/zenoh:7447",
              "--no-multicast-scouting", "--host", "0.0.0.0", "--port", "8000", "--models-dir", "/data/models",
              "--data-dir", "/data/demonstrations", "--default-active-model", "planar-ndt"]
    environment:
      <<: *environment
      TELEASSIST_API_TOKEN: ${TELEASSIST_API_TOKEN:?set TELEASSIST_API_TOKEN to a secret of 16 characters or more}
    ports:
      - "8000:8000"
    volumes:
      - teleassist-data:/data

  operator-console:
    <<: *service
    command: ["python", "-m", "services.operator_console", "--namespace", "default", "--connect", "tcp/zenoh:7447",
              "--no-multicast-scouting", "--web", "--web-host", "0.0.0.0", "--web-port", "8080",
              "--api-url", "http://model-training:8000"]
    environment:
      <<: *environment
      TELEASSIST_API_TOKEN: ${TELEASSIST_API_TOKEN:?set TELEASSIST_API_TOKEN to a secret of 16 characters or more}
    ports:
      - "127.0.0.1:8080:8080"  # the operator's page

volumes:
  teleassist-data:
