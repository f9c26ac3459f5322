#!/usr/bin/env bash
# Make a throwaway certificate authority and certificates for a drho Zenoh fleet, with openssl.
#
#   deploy/tls/make-certs.sh OUTDIR ROUTER_SAN [CLIENT_NAME ...]
#
#   OUTDIR      directory to write into (created; must not be inside a git work tree you commit
#               from: the .key files are private keys)
#   ROUTER_SAN  subjectAltName of the router's certificate, the names robots dial, e.g.
#               "DNS:router.site-a.example,IP:10.0.0.2" (a client verifies it against the host in
#               its connect endpoint when verify_name_on_connect is true)
#   CLIENT_NAME one certificate per robot/process for mutual TLS; its common name (CN) is the
#               name the router's access_control `cert_common_names` subjects match
#
# Writes ca.pem (trust anchor for everyone), ca.key, router.pem, router.key, and NAME.pem +
# NAME.key per client. ECDSA P-256 keys (fast to make, supported by Zenoh's rustls), PKCS#8.
# For a real fleet use your organisation's PKI; this is for local tests and first trials.
set -euo pipefail

if [[ $# -lt 2 ]]; then
    sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
fi
out=$1
router_san=$2
shift 2
days=${DRHO_CERT_DAYS:-30}

command -v openssl >/dev/null || { echo "make-certs.sh: openssl not found" >&2; exit 1; }
for name in "$@"; do
    # A name becomes a file name and a CN: keep it to the robot-name alphabet of protocol/keys.py.
    [[ $name =~ ^[A-Za-z0-9_.-]{1,64}$ && $name != router && $name != ca ]] || {
        echo "make-certs.sh: bad client name '$name' (1-64 of [A-Za-z0-9_.-], not ca/router)" >&2
        exit 2
    }
done

umask 077  # private keys readable by the owner only
mkdir -p "$out"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

newkey() {  # newkey FILE
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

# leaf NAME CN EXTENSIONS: a key, a CSR, and a certificate signed by the CA.
leaf() {
    local name=$1 cn=$2 ext=$3
    newkey "$out/$name.key"
    openssl req -new -key "$out/$name.key" -subj "/O=drho/CN=$cn" -out "$tmp/$name.csr"
    printf '%s\n' "$ext" > "$tmp/$name.ext"
    openssl x509 -req -in "$tmp/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
        -CAcreateserial -CAserial "$tmp/ca.srl" -days "$days" -sha256 \
        -extfile "$tmp/$name.ext" -out "$out/$name.pem" 2>/dev/null
}

newkey "$out/ca.key"
openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days" \
    -subj "/O=drho/CN=drho throwaway CA" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem"

leaf router router "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$router_san"

for name in "$@"; do
    leaf "$name" "$name" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
subjectAltName=DNS:$name"
done

chmod 644 "$out"/*.pem
echo "make-certs.sh: wrote $(cd "$out" && ls | tr '\n' ' ')to $out" >&2
