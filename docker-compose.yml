# The teleassist stack: a Zenoh router and the four services, with the same commands as the local launcher
# (services/stack.py; tests/system/test_compose.py holds the two together).
#   teleassist certs --out secrets --mount-dir /config   # once: CA, certificates, logins, the router's ACL
#   TELEASSIST_API_TOKEN=... docker compose up            # planar NDT scenario, REST on http://127.0.0.1:8000/docs
# The router speaks TLS only and admits only the logins in secrets/router/users.txt; every container mounts its own
# folder of secrets/ and nothing else. Ports are published on 127.0.0.1 only: to reach them from another host, see
# docs/security.md. Zenoh clients of your own connect to tls/localhost:7447 with a login and secrets/<name>/ca.pem.
# Two sites (docs/sites.md; services/stack.py SITES): `docker compose --profile robot up` on the robot's host (its
# router, arm-simulation, assistance-fusion, model-training) and `docker compose --profile operator up` on the
# operator's (its router, which connects to the robot's, and the console). Without --profile, .env's
# COMPOSE_PROFILES=all gives the single stack.
name: teleassist

x-service: &service
  build: .
  image: teleassist:0.1.0
  restart: unless-stopped
  profiles: [all, robot]
  depends_on:
    - zenoh
  environment: &environment
    OPENBLAS_NUM_THREADS: "1"
    TELEASSIST_LOG_LEVEL: INFO

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    profiles: [all, robot]
    command: ["-c", "/config/router.json5"]
    ports:
      - "127.0.0.1:7447:7447"
    environment:
      RUST_LOG: info
    volumes:
      - ./secrets/router:/config:ro

  arm-simulation:
    <<: *service
    command: ["python", "-m", "teleassist_services.arm_simulation", "--namespace", "default", "--mode", "client", "--connect",
              "tls/zenoh:7447", "--no-multicast-scouting", "--credentials", "/secrets/arm-simulation/credentials",
              "--tls-root-ca", "/secrets/arm-simulation/ca.pem", "--robot", "planar", "--seed", "0"]
    volumes:
      - ./secrets/arm-simulation:/secrets/arm-simulation:ro

  assistance-fusion:
    <<: *service
    command: ["python", "-m", "teleassist_services.assistance_fusion", "--namespace", "default", "--mode", "client",
              "--connect", "tls/zenoh:7447", "--no-multicast-scouting", "--credentials",
              "/secrets/assistance-fusion/credentials", "--tls-root-ca", "/secrets/assistance-fusion/ca.pem",
              "--api-url", "http://model-training:8000"]
    environment:
      <<: *environment
      TELEASSIST_API_TOKEN: ${TELEASSIST_API_TOKEN:?set TELEASSIST_API_TOKEN to a secret of 16 characters or more}
    volumes:
      - ./secrets/assistance-fusion:/secrets/assistance-fusion:ro

  model-training:
    <<: *service
    command: ["python", "-m", "teleassist_services.model_training", "--namespace", "default", "--mode", "client", "--connect",
              "tls/zenoh:7447", "--no-multicast-scouting", "--credentials", "/secrets/model-training/credentials",
              "--tls-root-ca", "/secrets/model-training/ca.pem", "--host", "0.0.0.0", "--port", "8000",
              "--models-dir", "/data/models", "--data-dir", "/data/demonstrations", "--default-active-model",
              "planar-ndt"]
    environment:
      <<: *environment
      TELEASSIST_API_TOKEN: ${TELEASSIST_API_TOKEN:?set TELEASSIST_API_TOKEN to a secret of 16 characters or more}
    ports:
      - "127.0.0.1:8000:8000"  # the REST API (bearer token); see docs/security.md to serve other hosts
    volumes:
      - teleassist-data:/data
      - ./secrets/model-training:/secrets/model-training:ro

  operator-console:
    <<: *service
    profiles: [all]
    command: ["python", "-m", "teleassist_services.operator_console", "--namespace", "default", "--mode", "client",
              "--connect", "tls/zenoh:7447", "--no-multicast-scouting", "--credentials",
              "/secrets/operator-console/credentials", "--tls-root-ca", "/secrets/operator-console/ca.pem", "--web",
              "--web-host", "0.0.0.0", "--web-port", "8080", "--api-url", "http://model-training:8000"]
    environment:
      <<: *environment
      TELEASSIST_API_TOKEN: ${TELEASSIST_API_TOKEN:?set TELEASSIST_API_TOKEN to a secret of 16 characters or more}
    ports:
      - "127.0.0.1:8080:8080"  # the operator's page
    volumes:
      - ./secrets/operator-console:/secrets/operator-console:ro

  zenoh-operator:  # the operator's router: connects to the robot's (`teleassist certs --peer-router ENDPOINT`)
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    profiles: [operator]
    command: ["-c", "/config/router.json5"]
    ports:
      - "127.0.0.1:7448:7447"
    environment:
      RUST_LOG: info
    volumes:
      - ./secrets/operator-router:/config:ro

  operator-site-console:  # the console at the operator's site: model-training's REST over the link, a twin of the arm
    <<: *service
    profiles: [operator]
    depends_on:
      - zenoh-operator
    command: ["python", "-m", "teleassist_services.operator_console", "--namespace", "default", "--mode", "client",
              "--connect", "tls/zenoh-operator:7447", "--no-multicast-scouting", "--credentials",
              "/secrets/operator-console/credentials", "--tls-root-ca", "/secrets/operator-console/ca.pem", "--web",
              "--web-host", "0.0.0.0", "--web-port", "8080", "--api-url",
              "${TELEASSIST_API_URL:-http://model-training:8000}", "--twin", "--robot", "planar"]
    environment:
      <<: *environment
      TELEASSIST_API_TOKEN: ${TELEASSIST_API_TOKEN:?set TELEASSIST_API_TOKEN to a secret of 16 characters or more}
    ports:
      - "127.0.0.1:8080:8080"  # the operator's page
    volumes:
      - ./secrets/operator-console:/secrets/operator-console:ro

volumes:
  teleassist-data:
