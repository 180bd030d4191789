# Mutual TLS on every gRPC link (docker/README.md, "Secured links"), on top of compose.yaml (and compose.host.yaml):
#
#   docker compose -f compose.yaml -f compose.tls.yaml up --wait
#
# The certificates are made with `trisystem certs` into TRISYSTEM_TLS_DIR (default ./secrets/tls, git-ignored) and
# mounted as secrets under /run/secrets; every service reads them through TRISYSTEM_TLS_* (trisystem/tls.py), and
# the health probes (healthcheck.py) dial over TLS with the service's own certificate. The agent presents the
# certificate of its robot id (TRISYSTEM_ROBOT_ID), which the orchestrator checks against the id it announces.
# The CA's key (ca.key) stays where the certificates were made: no service needs it.

x-tls-env: &tls-env
  TRISYSTEM_TLS_CA: /run/secrets/tls_ca
  TRISYSTEM_TLS_MUTUAL: "1"

services:
  brain:
    environment:
      <<: *tls-env
      TRISYSTEM_TLS_CERT: /run/secrets/brain_cert
      TRISYSTEM_TLS_KEY: /run/secrets/brain_key
    secrets: [tls_ca, brain_cert, brain_key]

  cerebellum:
    environment:
      <<: *tls-env
      TRISYSTEM_TLS_CERT: /run/secrets/cerebellum_cert
      TRISYSTEM_TLS_KEY: /run/secrets/cerebellum_key
    secrets: [tls_ca, cerebellum_cert, cerebellum_key]

  critic:
    environment:
      <<: *tls-env
      TRISYSTEM_TLS_CERT: /run/secrets/critic_cert
      TRISYSTEM_TLS_KEY: /run/secrets/critic_key
    secrets: [tls_ca, critic_cert, critic_key]

  orchestrator:
    # One certificate for both of its roles: the agent link's server, and the client of the three model servers.
    environment:
      <<: *tls-env
      TRISYSTEM_TLS_CERT: /run/secrets/orchestrator_cert
      TRISYSTEM_TLS_KEY: /run/secrets/orchestrator_key
    secrets: [tls_ca, orchestrator_cert, orchestrator_key]

  agent:
    environment:
      TRISYSTEM_TLS_CA: /run/secrets/tls_ca
      TRISYSTEM_TLS_CERT: /run/secrets/robot_cert
      TRISYSTEM_TLS_KEY: /run/secrets/robot_key
    secrets: [tls_ca, robot_cert, robot_key]

secrets:
  tls_ca:
    file: ${TRISYSTEM_TLS_DIR:-./secrets/tls}/ca.pem
  brain_cert:
    file: ${TRISYSTEM_TLS_DIR:-./secrets/tls}/brain.pem
  brain_key:
    file: ${TRISYSTEM_TLS_DIR:-./secrets/tls}/brain.key
  cerebellum_cert:
    file: ${TRISYSTEM_TLS_DIR:-./secrets/tls}/cerebellum.pem
  cerebellum_key:
    file: ${TRISYSTEM_TLS_DIR:-./secrets/tls}/cerebellum.key
  critic_cert:
    file: ${TRISYSTEM_TLS_DIR:-./secrets/tls}/critic.pem
  critic_key:
    file: ${TRISYSTEM_TLS_DIR:-./secrets/tls}/critic.key
  orchestrator_cert:
    file: ${TRISYSTEM_TLS_DIR:-./secrets/tls}/orchestrator.pem
  orchestrator_key:
    file: ${TRISYSTEM_TLS_DIR:-./secrets/tls}/orchestrator.key
  robot_cert:
    file: ${TRISYSTEM_TLS_DIR:-./secrets/tls}/${TRISYSTEM_ROBOT_ID:-twin-0}.pem
  robot_key:
    file: ${TRISYSTEM_TLS_DIR:-./secrets/tls}/${TRISYSTEM_ROBOT_ID:-twin-0}.key
