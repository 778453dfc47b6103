#!/bin/sh
# A test CA and certificates for deploy/zenohd/tls-*.json5 (mutual TLS): not for production.
#   deploy/zenohd/make-test-certs.sh DIR [ROUTER_HOST] [CLIENT_NAME...]
# writes DIR/ca.pem, DIR/router.pem + router-key.pem (the display's router, for ROUTER_HOST,
# default localhost, also valid for localhost and 127.0.0.1) and DIR/<client>.pem +
# <client>-key.pem whose common name is <client> (default clients: display tokyo). The access
# control of tls-display-router.json5 knows a client by that common name: "display" may set the
# wind, a site's name (chicago, vancouver, tokyo, virginia) may publish under kites/sim/<site>/**.
set -eu
dir=${1:?usage: make-test-certs.sh DIR [ROUTER_HOST] [CLIENT_NAME...]}
host=${2:-localhost}
shift $(( $# >= 2 ? 2 : 1 ))
[ $# -gt 0 ] || set -- display tokyo
mkdir -p "$dir"
cd "$dir"
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 30 \
  -subj "/CN=Kites test CA" -keyout ca-key.pem -out ca.pem 2>/dev/null
issue() { # name, subject CN, subjectAltName
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$2" \
    -keyout "$1-key.pem" -out "$1.csr" 2>/dev/null
  printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth,clientAuth\n' "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days 30 \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
issue router "$host" "DNS:$host,DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
  case $name in router | ca) echo "make-test-certs: '$name' is taken by the CA or the router" >&2; exit 2 ;; esac
  issue "$name" "$name" "DNS:$name"
done
chmod 600 ./*-key.pem
echo "make-test-certs: wrote $(ls "$PWD" | tr '\n' ' ')in $PWD"
