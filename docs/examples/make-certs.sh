#!/usr/bin/env bash
# Make a private CA and the certificates docs/examples/secure.yaml names, with openssl:
#   docs/examples/make-certs.sh docs/examples/certs                  # router "localhost", hosts robot-1 and cloud
#   docs/examples/make-certs.sh DIR ROUTER_NAME HOST [HOST ...]       # your own names
# DIR/ca.pem          the CA every session trusts (root_ca_certificate); DIR/ca.key signs, keep it off the hosts
# DIR/router.pem/.key the router's certificate, made out to ROUTER_NAME (the name stages connect to) and 127.0.0.1
# DIR/HOST.pem/.key   one client certificate per host, CN = the host's name: the router's access control
#                     matches it (cert_common_names), so the CN says which keys a host may write
# Keys are readable by their owner only. Certificates are good for DAYS days (default 365).
set -euo pipefail
dir=${1:?usage: make-certs.sh DIR [ROUTER_NAME HOST ...]}
router=${2:-localhost}
shift $(( $# >= 2 ? 2 : 1 ))
hosts=("$@")
[ ${#hosts[@]} -gt 0 ] || hosts=(robot-1 cloud)
days=${DAYS:-365}
mkdir -p "$dir"
umask 077
cd "$dir"

# EC P-256 keys in PKCS#8: what Zenoh's TLS (rustls) reads.
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days "$days" \
  -keyout ca.key -out ca.pem -subj "/CN=harvestnet-ca" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null

leaf() {  # file-stem common-name extended-key-usage subject-alt-names
  local ext
  ext=$(mktemp)
  printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=%s\nsubjectAltName=%s\n' \
    "$3" "$4" >"$ext"
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -keyout "$1.key" -out "$1.csr" \
    -subj "/CN=$2" 2>/dev/null
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$days" -extfile "$ext" \
    -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$ext"
}

# The router's name must be the one in the stages' endpoints (tls/localhost:7447): Zenoh checks it
# (transport/link/tls/verify_name_on_connect, on by default).
leaf router "$router" serverAuth "DNS:$router,IP:127.0.0.1"
for host in "${hosts[@]}"; do
  # serverAuth too: a host whose peers listen on tls/ presents the same certificate
  leaf "$host" "$host" clientAuth,serverAuth "DNS:$host"
done
chmod 644 ./*.pem
echo "made in $PWD: ca.pem, router.pem (for $router), ${hosts[*]/%/.pem} and their keys"
