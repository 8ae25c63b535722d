#!/usr/bin/env bash
# Debian packages the test suite needs beyond Python: openssl (deploy/zenoh/secure/make-certs.sh,
# tests/faults/test_security.py) and iproute2 (`ip netns`, tests/faults/test_netns.py, which
# also needs root and skips without it). Installs only what is missing; a no-op otherwise.
set -euo pipefail
need=()
command -v openssl >/dev/null 2>&1 || need+=(openssl)
command -v ip >/dev/null 2>&1 || need+=(iproute2)
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ]; then
  SUDO=sudo
else
  SUDO=
fi
$SUDO apt-get update -q
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends "${need[@]}"
