#!/usr/bin/env bash
# Make the certificates for Zenoh TLS / mutual TLS with openssl (EC P-256, PEM, PKCS#8 keys).
#
#   make-certs.sh DIR ca                          a new swarm CA: DIR/ca.pem, DIR/ca.key (keep ca.key offline)
#   make-certs.sh DIR router NAME [SAN ...]       router cert: DIR/NAME.pem/.key; SANs like DNS:router.lan IP:10.0.0.1
#   make-certs.sh DIR client CN                   client cert for a drone (CN=drone3), the coordinator, a viewer
#   make-certs.sh DIR peer CN                     peer cert (server and client: a peer mesh with mutual TLS,
#                                                 config/zenoh/field-radio-wlan0.json5) for a drone or the coordinator
#
# The router's access control matches a client's certificate common name (CN): drone N must
# get CN "droneN" (see gen_router_config.py). Copy DIR/ca.pem and the drone's own pem/key to
# /etc/swarm-agent/tls/{ca.pem,drone.pem,drone.key} on that drone (key mode 0600).
set -euo pipefail
umask 077

usage() { sed -n '2,12p' "$0" >&2; exit 2; }
[ $# -ge 2 ] || usage
dir=$1; kind=$2; shift 2
mkdir -p "$dir"
days_ca=${SWARM_CA_DAYS:-3650}
days_leaf=${SWARM_CERT_DAYS:-825}

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

sign() {  # sign NAME CN EXTFILE
    local name=$1 cn=$2 ext=$3
    [ -f "$dir/ca.pem" ] && [ -f "$dir/ca.key" ] || { echo "make-certs: no CA in $dir (run: $0 $dir ca)" >&2; exit 1; }
    newkey "$dir/$name.key"
    openssl req -new -key "$dir/$name.key" -subj "/CN=$cn" -out "$dir/$name.csr" 2>/dev/null
    openssl x509 -req -in "$dir/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
        -days "$days_leaf" -sha256 -extfile "$ext" -out "$dir/$name.pem" 2>/dev/null
    rm -f "$dir/$name.csr" "$ext"
    chmod 600 "$dir/$name.key"
    chmod 644 "$dir/$name.pem"
    echo "$dir/$name.pem $dir/$name.key (CN=$cn)"
}

case $kind in
ca)
    [ ! -e "$dir/ca.key" ] || { echo "make-certs: $dir/ca.key exists; refusing to replace a CA" >&2; exit 1; }
    newkey "$dir/ca.key"
    openssl req -x509 -new -key "$dir/ca.key" -subj "/CN=${SWARM_CA_NAME:-swarm-agent CA}" -days "$days_ca" -sha256 \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out "$dir/ca.pem" 2>/dev/null
    chmod 644 "$dir/ca.pem"
    echo "$dir/ca.pem $dir/ca.key"
    ;;
router)
    [ $# -ge 1 ] || usage
    name=$1; shift
    sans="DNS:$name"
    for s in "$@"; do sans="$sans,$s"; done
    ext=$(mktemp)
    printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=%s\n' "$sans" >"$ext"
    sign "$name" "$name" "$ext"
    ;;
client|peer)
    [ $# -eq 1 ] || usage
    cn=$1
    eku=clientAuth
    [ "$kind" = peer ] && eku=serverAuth,clientAuth  # a peer both listens and connects
    ext=$(mktemp)
    printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=%s\nsubjectAltName=DNS:%s\n' "$eku" "$cn" >"$ext"
    sign "$cn" "$cn" "$ext"
    ;;
*) usage ;;
esac
