#!/bin/sh
# Make the secrets of a deployment (never committed): one random password per Zenoh user, the
# router's user dictionary, and a CA plus a router certificate for TLS between machines.
#   deploy/make-secrets.sh [ROUTER_HOSTNAME_OR_IP ...]     (default: router localhost)
# GS_SECRETS_DIR and GS_ENV_FILE choose where they go (default deploy/secrets and .env).
# Writes deploy/secrets/{users.txt,ca.crt,ca.key,router.crt,router.key} and .env (the passwords,
# read by docker compose). Run it again to rotate everything.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out="${GS_SECRETS_DIR:-$here/secrets}"
env_file="${GS_ENV_FILE:-$here/../.env}"
mkdir -p "$out"
umask 077
: > "$out/users.txt"
printf "COMPOSE_PROJECT_NAME=grasp-stabilizer\nCOMPOSE_PROFILES=cpu\n" > "$env_file"  # cpu by default; COMPOSE_PROFILES=gpu in the shell wins
# secrets elsewhere than deploy/secrets: docker-compose.yml mounts them from GS_SECRETS_DIR
[ -z "${GS_SECRETS_DIR:-}" ] || echo "GS_SECRETS_DIR=$(cd "$out" && pwd)" >> "$env_file"
for user in hand_io sim_hand bridge search_collector trainer optimizer operator monitor_relay; do
  pw=$(openssl rand -hex 16)
  echo "$user:$pw" >> "$out/users.txt"
  echo "GS_PW_$(echo "$user" | tr a-z A-Z)=$pw" >> "$env_file"
done
[ $# -gt 0 ] || set -- router localhost
san=""
for h in "$@"; do
  case "$h" in
    *[!0-9.]*) san="${san:+$san,}DNS:$h" ;;  # a host name
    *) san="${san:+$san,}IP:$h" ;;           # an IPv4 address
  esac
done
openssl req -x509 -newkey rsa:2048 -nodes -days 825 -subj "/CN=grasp-stabilizer CA" \
  -keyout "$out/ca.key" -out "$out/ca.crt" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=$1" -keyout "$out/router.key" -out "$out/router.csr" 2>/dev/null
printf "subjectAltName=%s,IP:127.0.0.1\n" "$san" > "$out/router.ext"
openssl x509 -req -in "$out/router.csr" -CA "$out/ca.crt" -CAkey "$out/ca.key" -CAcreateserial -days 825 \
  -extfile "$out/router.ext" -out "$out/router.crt" 2>/dev/null
rm -f "$out/router.csr" "$out/router.ext" "$out/ca.srl"
chmod 644 "$out/ca.crt" "$out/router.crt" "$out/users.txt" "$out/router.key"  # read by the containers' users
echo "secrets in $out, passwords in $env_file (router certificate for: $*)"
