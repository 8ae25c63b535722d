#!/usr/bin/env bash
# Make a private CA and one mutual-TLS certificate per lcnav process, for deploy/zenoh/secure/.
#
#   deploy/zenoh/secure/make-certs.sh [OUTDIR] [SERVICE...]
#
# OUTDIR (default deploy/zenoh/secure/certs, which the configs here point to) receives
#   ca.pem, ca.key                  the certificate authority (keep ca.key offline)
#   router.pem, router.key          the router's server certificate, CN "router"
#   <service>.pem, <service>.key    one client certificate per service, CN = the service name
# SERVICE defaults to the processes of the stack: world navigator estimator logger renderer
# mavlink. The CN is the identity the router's access control matches (cert_common_names), so
# a certificate's name decides what its holder may publish: issue only the certificates a
# deployment needs (a vehicle deployment issues no "world" certificate).
#
# The router certificate's subjectAltName must name the address clients dial (rustls checks
# it): 127.0.0.1 and localhost by default; add more with ROUTER_SAN, e.g.
#   ROUTER_SAN="IP:10.0.0.5,DNS:router.lan" deploy/zenoh/secure/make-certs.sh
# Keys are ECDSA P-256, certificates valid DAYS days (default 825). Existing files are
# overwritten; each run makes a new, independent CA.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
out=${1:-$here/certs}
[ $# -gt 0 ] && shift
services=("$@")
[ ${#services[@]} -gt 0 ] || services=(world navigator estimator logger renderer mavlink)
days=${DAYS:-825}
san="IP:127.0.0.1,DNS:localhost${ROUTER_SAN:+,$ROUTER_SAN}"

for name in "${services[@]}"; do
  # The CN becomes an ACL subject: keep it to the characters of an lcnav service name.
  if ! [[ $name =~ ^[A-Za-z0-9_][A-Za-z0-9_.-]*$ ]] || [ "$name" = router ] || [ "$name" = ca ]
  then
    echo "make-certs.sh: bad service name '$name' (letters, digits, _ . -; not router/ca)" >&2
    exit 2
  fi
done

mkdir -p "$out"
umask 077  # private keys readable by the owner only
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# sign NAME CN EXTENSIONS: a certificate for $out/NAME.key signed by the CA.
sign() {
  key "$out/$1.key"
  openssl req -new -key "$out/$1.key" -subj "/O=lcnav/CN=$2" -out "$tmp/$1.csr"
  printf '%s\n' "$3" >"$tmp/$1.ext"
  openssl x509 -req -in "$tmp/$1.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
    -CAcreateserial -CAserial "$tmp/ca.srl" -days "$days" -sha256 \
    -extfile "$tmp/$1.ext" -out "$out/$1.pem" 2>/dev/null
}

key "$out/ca.key"
openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days" -subj "/O=lcnav/CN=lcnav CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -out "$out/ca.pem"

sign router router "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth
subjectAltName=$san"

for name in "${services[@]}"; do
  sign "$name" "$name" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
done

chmod 644 "$out"/*.pem
echo "make-certs.sh: CA, router and ${services[*]} certificates in $out"
