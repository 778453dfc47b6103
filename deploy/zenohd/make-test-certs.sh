#!/bin/sh
# A test CA and certificates for deploy/zenohd/tls-*.json5 (mutual TLS): not for production.
#   deploy/zenohd/make-test-certs.sh DIR [DISPLAY_HOST] [CLIENT_NAME...]
# writes DIR/ca.pem, DIR/display.pem + display-key.pem (for DISPLAY_HOST, default localhost,
# also valid for 127.0.0.1) and DIR/<client>.pem + <client>-key.pem (default client: site).
set -eu
dir=${1:?usage: make-test-certs.sh DIR [DISPLAY_HOST] [CLIENT_NAME...]}
host=${2:-localhost}
shift $(( $# >= 2 ? 2 : 1 ))
[ $# -gt 0 ] || set -- site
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
issue display "$host" "DNS:$host,DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
  issue "$name" "$name" "DNS:$name"
done
chmod 600 ./*-key.pem
echo "make-test-certs: wrote $(ls "$PWD" | tr '\n' ' ')in $PWD"
