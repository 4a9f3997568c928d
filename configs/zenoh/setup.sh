#!/bin/sh
# Makes the secrets of a secured auvtwin deployment and fills the config
# templates next to this script.
#
#   configs/zenoh/setup.sh OUT_DIR ROUTER_HOST[:PORT] [MORE_ROUTER_NAMES…]
#
# OUT_DIR gets: a CA (ca.pem; its key ca-key.pem stays with whoever makes
# certificates), a certificate and key per role (router, twin, controller,
# identifier, visualizer, operator; the common name is the role), random
# passwords, the router's password dictionary (credentials.txt) and one
# Zenoh config per role (router.json5, twin.json5, …). ROUTER_HOST (and any
# further names or IP addresses) go into the router certificate's subject
# alternative names; clients check the router against them.
#
# Copy to each host only what its role needs: the CA certificate, its own
# certificate, key and config. Needs openssl.
set -eu

if [ $# -lt 2 ]; then
    echo "usage: $0 OUT_DIR ROUTER_HOST[:PORT] [MORE_ROUTER_NAMES...]" >&2
    exit 2
fi
here=$(cd "$(dirname "$0")" && pwd)
out=$1
router=$2
shift 2
case $router in
    *:*) host=${router%:*}; port=${router##*:} ;;
    *) host=$router; port=7447 ;;
esac
command -v openssl >/dev/null || { echo "$0: openssl not found" >&2; exit 1; }
mkdir -p "$out"
out=$(cd "$out" && pwd)
umask 077

san=""
for name in "$host" "$@"; do
    if printf '%s' "$name" | grep -Eq '^[0-9.]+$|:'; then
        san="${san:+$san,}IP:$name"
    else
        san="${san:+$san,}DNS:$name"
    fi
done

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

key "$out/ca-key.pem"
openssl req -x509 -new -key "$out/ca-key.pem" -sha256 -days 3650 \
    -subj "/CN=auvtwin deployment CA" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem" 2>/dev/null

# cert ROLE EXTENSIONS
cert() {
    role=$1
    ext=$2
    key "$out/$role-key.pem"
    openssl req -new -key "$out/$role-key.pem" -subj "/CN=$role" -out "$out/$role.csr" 2>/dev/null
    printf '%s\n' "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature,keyEncipherment" "$ext" >"$out/$role.ext"
    openssl x509 -req -in "$out/$role.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
        -CAcreateserial -sha256 -days 825 -extfile "$out/$role.ext" -out "$out/$role.pem" 2>/dev/null
    rm -f "$out/$role.csr" "$out/$role.ext"
}

cert router "extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san"
roles="twin controller identifier visualizer operator"
for role in $roles; do
    cert "$role" "extendedKeyUsage=clientAuth"
done
rm -f "$out/ca.srl"

fill() {
    sed -e '/^ *\/\/!/d' -e "s|@SECRETS@|$out|g" -e "s|@ROUTER@|$host:$port|g" \
        -e "s|@LISTEN@|0.0.0.0:$port|g" "$@"
}
: >"$out/credentials.txt"
router_pw=$(openssl rand -hex 16)
fill -e "s|@PASSWORD_router@|$router_pw|g" "$here/router.json5" >"$out/router.json5"
for role in $roles; do
    pw=$(openssl rand -hex 16)
    printf '%s:%s\n' "$role" "$pw" >>"$out/credentials.txt"
    fill -e "s|@ROLE@|$role|g" -e "s|@PASSWORD@|$pw|g" "$here/client.json5" >"$out/$role.json5"
done
# The identifier's model-signing key (Ed25519): the identifier signs every
# model with it (--sign-model-key), controllers take only models it signed
# (--trust-model-key model-signing.pub).
openssl genpkey -algorithm ed25519 -out "$out/model-signing.key" 2>/dev/null
openssl pkey -in "$out/model-signing.key" -pubout -out "$out/model-signing.pub" 2>/dev/null
chmod 600 "$out/model-signing.key"
echo "$out: CA, certificates, credentials, configs for router $host:$port and the model-signing key"
