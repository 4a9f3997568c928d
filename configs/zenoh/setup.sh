#!/bin/sh
# Makes the secrets of a secured auvtwin deployment and fills the config
# templates next to this script.
#
#   configs/zenoh/setup.sh OUT_DIR ROUTER_HOST[:PORT] [--vehicles SPEC]
#       [--identity NAME --vehicles SPEC]... [--signing-pub identifier-NAME=FILE]...
#       [--revoke NAME]... [--ca-pass-file FILE] [--force] [MORE_ROUTER_NAMES...]
#       [--mesh-router NAME=HOST[:PORT]]... [--at ROUTER]
#
# OUT_DIR is a new or empty folder, or one an earlier run made (it holds
# .auvtwin-setup). Run again into the same folder, with vehicles or
# identities added, it keeps what is there: the CA and its key, each
# identifier's model-signing key pair, and each identity's key, certificate and password
# (only new identities are made, so only the router — whose access rules
# list every identity — and the new hosts need their bundles again). Any
# other non-empty folder is refused unless --force. OUT_DIR is always a
# path ('-' is the folder named '-').
#
# --vehicles SPEC (as the services' --vehicles: ids separated by commas, an
# id may carry one brace range, e.g. 'auv{1..100}'; default auv1) makes one
# identity per vehicle for each vehicle-bound role: twin-{v}, controller-{v},
# identifier-{v}. --identity NAME --vehicles SPEC adds one identity for a
# service that serves several vehicles; NAME starts with its role
# (twin-, controller- or identifier-), e.g. --identity controller-west
# --vehicles 'auv{1..50}'. Fleet-wide identities: visualizer (reads
# everything, writes only its status), operator (puts references) and the
# router.
#
# OUT_DIR gets, at its top: the CA (ca.pem, and its key ca-key.pem, which
# stays with whoever makes certificates), per identity a certificate
# (common name = the identity), a key and a Zenoh config NAME.json5 (its
# password inside), the router's password dictionary router-users.txt, each
# identifier's model-signing key pair NAME-signing.key/.pub, and
# hosts/NAME/: what to copy to the host that runs NAME — its certificate,
# key, config and ca.pem (the router's also router-users.txt, an
# identifier's its signing key, a controller's the public keys of the
# identifiers of its vehicles and trust-model-key.args, the
# --trust-model-key VEHICLES=FILE flags that trust each for its vehicles
# only), never the CA key. --signing-pub identifier-NAME=FILE takes the
# public key of a signing key made on that identifier's host (openssl
# genpkey -algorithm ed25519), which then never leaves it.
#
# --mesh-router NAME=HOST[:PORT] adds a router to a secured mesh (one
# router per host, each serving its host's services): its identity is
# router-NAME, with a certificate for HOST (serving its clients, and shown
# to the routers it connects to), a password in router-users.txt and a
# config router-NAME.json5 that listens on PORT (default 7447) and connects
# to the main router and to every mesh router listed before it (each pair
# of routers once). Every router's access control is the same, with one
# more rule: another router of the mesh (by its certificate's name) may
# exchange everything on auv/** with it; each router still enforces its
# own clients' rules. --at ROUTER, after --identity NAME --vehicles SPEC,
# makes that identity a client of router-ROUTER (the mesh router of that
# name) instead of the main router. Each router's bundle,
# hosts/router-NAME/, is copied to its host like the main router's.
#
# --revoke NAME takes an identity out for good: it is in no access rule,
# has no password and no bundle, on this run and every later one (the names
# are kept in revoked.txt; its certificate is still signed by the CA, so
# the name is never given again). Redeploy the router's bundle only.
# --ca-pass-file FILE encrypts a new CA key with the passphrase in FILE
# (AES-256), and is needed by every later run, which signs certificates
# with it. Paths in each config are relative to
# the config's own folder, so a hosts/NAME/ folder works wherever it is
# copied. Every secret is 0600. ROUTER_HOST (and any further names or IP
# addresses) go into the router certificate; clients check the router
# against them. Needs openssl. See docs/SECURITY.md.
set -eu
umask 077

usage() {
    echo "usage: $0 OUT_DIR ROUTER_HOST[:PORT] [--vehicles SPEC] [--identity NAME --vehicles SPEC [--at ROUTER]]... [--signing-pub identifier-NAME=FILE]... [--revoke NAME]... [--ca-pass-file FILE] [--force] [--mesh-router NAME=HOST[:PORT]]... [MORE_ROUTER_NAMES...]" >&2
    exit 2
}
die() {
    echo "$0: $*" >&2
    exit 1
}
[ $# -ge 2 ] || usage
here=$(cd "$(dirname "$0")" && pwd)
out=$1
router=$2
shift 2
# A path, never an option or cd's '-' (the previous folder).
case $out in -*) out=./$out ;; esac
[ -n "$out" ] || usage
marker=.auvtwin-setup
force=0

# A host name or address: letters, digits, '.', '-', or an IPv6 address in
# brackets (nothing a shell, sed or JSON would read differently).
check_host() {
    printf '%s' "$1" | grep -Eq '^([A-Za-z0-9.-]+|\[[0-9A-Fa-f:.]+\])$' ||
        die "router name $(printf '%s' "$1" | od -An -c | tr -s ' ') is not a host name or an IP address"
}
# hostport HOST[:PORT]: sets h and p (default port 7447), or an error naming it.
hostport() {
    case $1 in
        \[*\]:*) h=${1%:*}; p=${1##*:} ;;
        \[*\]) h=$1; p=7447 ;;
        *:*) h=${1%:*}; p=${1##*:} ;;
        *) h=$1; p=7447 ;;
    esac
    check_host "$h"
    printf '%s' "$p" | grep -Eq '^[0-9]{1,5}$' || die "router port '$p' is not a number"
}
hostport "$router"
host=$h
port=$p

# expand SPEC: one vehicle id per line, or an error naming SPEC; the same
# rules as the services' --vehicles (no '*': an identity lists its vehicles).
expand() {
    printf '%s\n' "$1" | awk '
        function fail(why) { printf "vehicle set \"%s\": %s\n", spec, why > "/dev/stderr"; bad = 1; exit 1 }
        function check(id) {
            if (id !~ /^[A-Za-z0-9_-]+$/ || length(id) > 64)
                fail("vehicle id \"" id "\" must be 1 to 64 characters of letters, digits, _ or -")
            if (id in seen) fail("\"" id "\" is listed twice")
            seen[id] = 1; ids[++n] = id
        }
        {
            spec = $0
            if (spec ~ /^[ \t]*$/) fail("no vehicle listed")
            count = split(spec, items, ",")
            for (i = 1; i <= count; i++) {
                item = items[i]; gsub(/^[ \t]+|[ \t]+$/, "", item)
                if (item == "") fail("item " i " is empty")
                if (item == "*") fail("an identity lists its vehicles; * is for the services")
                ob = index(item, "{")
                if (ob == 0) { check(item); continue }
                cb = index(item, "}")
                if (cb < ob) fail("\"" item "\": { is not closed")
                prefix = substr(item, 1, ob - 1); range = substr(item, ob + 1, cb - ob - 1)
                suffix = substr(item, cb + 1)
                if (suffix ~ /[{}]/) fail("\"" item "\": at most one brace range per id")
                dots = index(range, "..")
                if (dots == 0) fail("\"" item "\": the range {" range "} must be {FIRST..LAST}")
                lo = substr(range, 1, dots - 1); hi = substr(range, dots + 2)
                if (lo !~ /^[0-9]+$/ || hi !~ /^[0-9]+$/) fail("\"" item "\": range bounds must be non-negative integers")
                if (lo + 0 > hi + 0) fail("\"" item "\": the range runs backwards")
                if (hi - lo >= 10000) fail("\"" item "\": more than 10000 vehicles")
                width = (length(lo) > 1 && substr(lo, 1, 1) == "0") ? length(lo) : 0
                for (v = lo + 0; v <= hi + 0; v++) check(prefix sprintf("%0" width "d", v) suffix)
            }
        }
        END { if (!bad) for (i = 1; i <= n; i++) print ids[i] }'
}

vehicles=""
revoke=""     # identity names to revoke now (kept in revoked.txt)
capass=""     # the file holding the CA key's passphrase, if it is encrypted
imports=""    # lines "identifier-NAME /absolute/path/of/its/public-key.pem"
meshes=""     # lines "router-NAME HOST PORT", in the order given
placed=""     # lines "IDENTITY router-NAME": an identity at a mesh router
last=""       # the identity --at places
extra=""      # lines "NAME SPEC-expanded-comma-list"
pending=""
names=""
while [ $# -gt 0 ]; do
    case $1 in
        --vehicles)
            [ $# -ge 2 ] || usage
            list=$(expand "$2") || exit 1
            if [ -n "$pending" ]; then
                extra="$extra$pending $(printf '%s\n' "$list" | paste -sd, -)
"
                last=$pending
                pending=""
            else
                vehicles=$list
            fi
            shift 2 ;;
        --identity)
            [ $# -ge 2 ] || usage
            [ -z "$pending" ] || die "--identity $pending needs --vehicles SPEC"
            printf '%s' "$2" | grep -Eq '^(twin|controller|identifier)-[A-Za-z0-9_-]{1,64}$' ||
                die "identity '$2' must be twin-NAME, controller-NAME or identifier-NAME (letters, digits, _ or -)"
            pending=$2
            shift 2 ;;
        --signing-pub)
            [ $# -ge 2 ] || usage
            printf '%s' "$2" | grep -Eq '^identifier-[A-Za-z0-9_-]{1,64}=.' ||
                die "--signing-pub $2: must be identifier-NAME=FILE"
            pubfile=${2#*=}
            [ -f "$pubfile" ] || die "--signing-pub $2: there is no file $pubfile"
            openssl pkey -pubin -in "$pubfile" -noout -text 2>/dev/null | grep -q ED25519 ||
                die "--signing-pub $2: $pubfile is not an Ed25519 public key in PEM (openssl pkey -in KEY -pubout)"
            case $pubfile in /*) ;; *) pubfile=$(pwd)/$pubfile ;; esac
            imports="$imports${2%%=*} $pubfile
"
            shift 2 ;;
        --revoke)
            [ $# -ge 2 ] || usage
            printf '%s' "$2" | grep -Eq '^[A-Za-z0-9_-]{1,80}$' || die "--revoke $2: not an identity name"
            revoke="$revoke $2"
            shift 2 ;;
        --ca-pass-file)
            [ $# -ge 2 ] || usage
            [ -f "$2" ] || die "--ca-pass-file $2: there is no such file"
            capass=$2
            case $capass in /*) ;; *) capass=$(pwd)/$capass ;; esac
            shift 2 ;;
        --mesh-router)
            [ $# -ge 2 ] || usage
            printf '%s' "$2" | grep -Eq '^[A-Za-z0-9_-]{1,32}=.' ||
                die "--mesh-router $2: must be NAME=HOST[:PORT], NAME 1 to 32 letters, digits, _ or -"
            mname=router-${2%%=*}
            hostport "${2#*=}"
            printf '%s' "$meshes" | awk -v n="$mname" '$1 == n { f = 1 } END { exit f }' ||
                die "--mesh-router $2: router ${2%%=*} is listed twice"
            meshes="$meshes$mname $h $p
"
            shift 2 ;;
        --at)
            [ $# -ge 2 ] || usage
            [ -n "$last" ] && [ -z "$pending" ] || die "--at $2 must follow --identity NAME --vehicles SPEC"
            placed="$placed$last router-$2
"
            last=""
            shift 2 ;;
        --force) force=1; shift ;;
        -*) die "unknown option $1" ;;
        *) check_host "$1"; names="$names $1"; shift ;;
    esac
done
[ -z "$pending" ] || die "--identity $pending needs --vehicles SPEC"
printf '%s' "$placed" | while read -r name at; do
    [ -z "$name" ] || printf '%s' "$meshes" | awk -v n="$at" '$1 == n { f = 1 } END { exit !f }' ||
        die "--at ${at#router-} (for $name): there is no --mesh-router ${at#router-}=HOST[:PORT]"
done || exit 1
[ -n "$vehicles" ] || vehicles=auv1
command -v openssl >/dev/null || die "openssl not found"

# Never write into a folder this script did not make (a hosts/ in it is
# replaced, its files' modes changed) unless told to.
if [ -e "$out" ] || [ -L "$out" ]; then
    [ -d "$out" ] || die "OUT_DIR $out exists and is not a folder"
    if [ ! -f "$out/$marker" ] && [ -n "$(ls -A "$out")" ] && [ "$force" != 1 ]; then
        die "OUT_DIR $out is not empty and no earlier run of setup.sh made it (no $marker in it): nothing written; pass --force to write into it anyway"
    fi
fi
mkdir -p "$out"
chmod 700 "$out"
cd "$out"
again=0
[ -f "$marker" ] && again=1

# Every identity, one per line: NAME ROLE VEHICLES (comma-separated, or *).
identities=$(
    for v in $vehicles; do
        for role in twin controller identifier; do echo "$role-$v $role $v"; done
    done
    printf '%s' "$extra" | while read -r name list; do
        [ -n "$name" ] && echo "$name ${name%%-*} $list"
    done
    every=$( (printf '%s\n' "$vehicles"; printf '%s' "$extra" | awk '{print $2}' | tr ',' '\n') |
        awk 'NF && !seen[$0]++' | paste -sd, -)
    echo "visualizer visualizer $every"
    echo "operator operator $every"
)
dup=$(printf '%s\n' "$identities" | awk '{print $1}' | sort | uniq -d | head -1)
[ -z "$dup" ] || die "identity $dup is made twice (an --identity name clashes with a per-vehicle one)"
# Revoked identities: in no rule, no password, no bundle, on this run and
# every later one (their certificates stay signed by the CA, so a revoked
# name is never used again).
for name in $revoke; do
    [ -f "$name.pem" ] || die "--revoke $name: no identity $name was made in $out"
done
[ -f revoked.txt ] || : >revoked.txt
for name in $revoke; do
    grep -qx "$name" revoked.txt || echo "$name" >>revoked.txt
done
for name in $(printf '%s' "$extra" | awk '{print $1}'); do
    ! grep -qx "$name" revoked.txt ||
        die "--identity $name: $name was revoked (its certificate is still signed by this CA): give the service another name"
done
for name in $(printf '%s' "$meshes" | awk '{print $1}'); do
    ! grep -qx "$name" revoked.txt ||
        die "--mesh-router ${name#router-}: $name was revoked (its certificate is still signed by this CA): give the router another name"
done
revoked() {
    awk -v list="$(cat revoked.txt)" -v keep="$1" '
        BEGIN { n = split(list, a, "\n"); for (i = 1; i <= n; i++) r[a[i]] = 1 }
        (($1 in r) ? !keep : keep) { print keep ? $0 : $1 }'
}
gone=$(printf '%s\n' "$identities" | revoked 0)
identities=$(printf '%s\n' "$identities" | revoked 1)
for name in $gone; do
    echo "$0: $name is revoked: it is in no rule and no bundle (a vehicle of it needs an identity of another name: --identity ROLE-NAME --vehicles ...)" >&2
done
[ -n "$identities" ] || die "every identity is revoked"
printf '%s' "$imports" | while read -r name file; do
    [ -z "$name" ] || printf '%s\n' "$identities" | awk -v n="$name" '$1 == n && $2 == "identifier" { f = 1 } END { exit !f }' ||
        die "--signing-pub $name=$file: there is no identity $name"
    [ ! -f "$name-signing.key" ] ||
        die "--signing-pub $name=$file: $out/$name-signing.key exists (a key made here earlier): remove it to use the key made on the host"
done
echo "made by configs/zenoh/setup.sh; a new run into this folder keeps its CA, signing keys and identities" >"$marker"

san=""
for name in "$host" $names; do
    name=$(printf '%s' "$name" | tr -d '[]')
    if printf '%s' "$name" | grep -Eq '^[0-9.]+$|:'; then
        san="${san:+$san,}IP:$name"
    else
        san="${san:+$san,}DNS:$name"
    fi
done

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }
# The CA key's passphrase arguments (none: the key is not encrypted).
capass_in() { [ -z "$capass" ] || printf '%s\n' -passin "file:$capass"; }
if [ -f ca-key.pem ] && grep -q ENCRYPTED ca-key.pem && [ -z "$capass" ]; then
    die "ca-key.pem is encrypted: pass --ca-pass-file FILE (the file holding its passphrase)"
fi

# The CA: an earlier run's is kept (its certificates stay valid).
if [ -f ca-key.pem ] && [ -f ca.pem ]; then
    kept_ca=1
else
    kept_ca=0
    if [ -n "$capass" ]; then
        openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -aes-256-cbc \
            -pass "file:$capass" -out ca-key.pem 2>/dev/null || die "could not make the encrypted CA key"
    else
        key ca-key.pem
    fi
    # shellcheck disable=SC2046
    openssl req -x509 -new -key ca-key.pem $(capass_in) -sha256 -days 3650 \
        -subj "/CN=auvtwin deployment CA" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out ca.pem 2>/dev/null
fi

# kept NAME: whether NAME's key and certificate are an earlier run's, the
# certificate issued by this CA to that name (then both are kept).
kept() {
    [ "$again" = 1 ] && [ -f "$1-key.pem" ] && [ -f "$1.pem" ] &&
        openssl verify -CAfile ca.pem "$1.pem" >/dev/null 2>&1 &&
        openssl x509 -in "$1.pem" -noout -subject 2>/dev/null | grep -q "CN *= *$1\$"
}

# cert NAME EXTENSIONS
cert() {
    key "$1-key.pem"
    openssl req -new -key "$1-key.pem" -subj "/CN=$1" -out "$1.csr" 2>/dev/null
    printf '%s\n' "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature,keyEncipherment" "$2" >"$1.ext"
    # shellcheck disable=SC2046
    openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem $(capass_in) \
        -CAcreateserial -sha256 -days 825 -extfile "$1.ext" -out "$1.pem" 2>/dev/null
    rm -f "$1.csr" "$1.ext"
}

# The resource limits of every config (router and clients): the largest
# message Zenoh reassembles, and per key the largest payload — a model 8 MiB,
# every other kind 64 KiB (the protocol's own limits, docs/PROTOCOL.md).
limits() {
    cat <<'EOF'
  low_pass_filter: [
    {
      id: "model-payloads",
      messages: ["put", "reply"],
      flows: ["ingress", "egress"],
      key_exprs: ["auv/*/model", "auv/*/model/held"],
      size_limit: 8388608,
    },
    {
      id: "small-payloads",
      messages: ["put", "delete", "reply"],
      flows: ["ingress", "egress"],
      key_exprs: ["auv/*/state", "auv/*/rpm", "auv/*/reference", "auv/*/status/*"],
      size_limit: 65536,
    },
    {
      id: "queries",
      messages: ["query"],
      flows: ["ingress", "egress"],
      key_exprs: ["auv/**"],
      size_limit: 65536,
    },
  ],
EOF
}

# keys PATTERN VEHICLES: PATTERN with {v} replaced by each vehicle, as a
# JSON5 list.
keys() {
    printf '%s\n' "$2" | tr ',' '\n' | awk -v p="$1" '
        { k = p; gsub(/\{v\}/, $0, k); printf "%s\"%s\"", (NR > 1 ? ", " : ""), k }
        END { printf "\n" }'
}

# The router's access control (default deny) and query rate limits.
# Reading is per identity: a vehicle-bound identity (twin-, controller-,
# identifier-) subscribes, queries and receives data only on its own
# vehicles' keys; the visualizer and the operator read the whole fleet.
# What the router tells every client about the others (their
# subscriptions, queryables and tokens, and the queries it forwards to a
# queryable) is metadata, not data, and is not limited.
acl() {
    cat <<'EOF'
  access_control: {
    enabled: true,
    default_permission: "deny",
    rules: [
      {
        // What the router tells a client of the others' declarations, and
        // the queries it forwards to the client's queryables.
        id: "declarations",
        messages: ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber", "liveliness_token", "query", "liveliness_query"],
        flows: ["egress"],
        permission: "allow",
        key_exprs: ["auv/**"],
      },
      {
        // Fleet identities subscribe, query and watch liveliness anywhere,
        id: "fleet-read",
        messages: ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
        flows: ["ingress"],
        permission: "allow",
        key_exprs: ["auv/**"],
      },
      {
        // and receive every vehicle's data.
        id: "fleet-receive",
        messages: ["put", "reply"],
        flows: ["egress"],
        permission: "allow",
        key_exprs: ["auv/**"],
      },
      {
        // The routers of a mesh carry everything on auv/** between them
        // (each enforces its own clients' rules).
        id: "mesh",
        messages: ["put", "delete", "declare_subscriber", "declare_queryable", "query", "reply", "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
        flows: ["ingress", "egress"],
        permission: "allow",
        key_exprs: ["auv/**"],
      },
EOF
    printf '%s\n' "$identities" | while read -r name role list; do
        case $role in
            twin) put="auv/{v}/state auv/{v}/status/twin"; reply="" ;;
            controller) put="auv/{v}/rpm auv/{v}/status/controller"; reply="auv/{v}/model/held" ;;
            identifier) put="auv/{v}/model auv/{v}/drift auv/{v}/health auv/{v}/status/identifier"; reply="auv/{v}/model" ;;
            visualizer) put="auv/{v}/status/visualizer"; reply="" ;;
            operator) put="auv/{v}/reference"; reply="" ;;
        esac
        all=""
        for p in $put; do all="$all${all:+, }$(keys "$p" "$list")"; done
        printf '      { id: "%s-put", messages: ["put"], flows: ["ingress"], permission: "allow", key_exprs: [%s] },\n' "$name" "$all"
        case $role in
            twin | controller | identifier)
                own=$(keys "auv/{v}/**" "$list")
                printf '      { id: "%s-read", messages: ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"], flows: ["ingress"], permission: "allow", key_exprs: [%s] },\n' \
                    "$name" "$own"
                printf '      { id: "%s-receive", messages: ["put", "reply"], flows: ["egress"], permission: "allow", key_exprs: [%s] },\n' \
                    "$name" "$own"
                ;;
        esac
        if [ "$role" != operator ]; then
            # Its own token, and below it a standby's and an announced
            # active instance's (auv/{v}/alive/{role}/standby/{zid},
            # …/pending/{zid}): without them a secured standby is unseen.
            printf '      { id: "%s-token", messages: ["liveliness_token"], flows: ["ingress"], permission: "allow", key_exprs: [%s, %s] },\n' \
                "$name" "$(keys "auv/{v}/alive/$role" "$list")" "$(keys "auv/{v}/alive/$role/**" "$list")"
        fi
        if [ -n "$reply" ]; then
            # Replies and queryables on its own vehicles' keys only (one
            # queryable per vehicle served, never auv/*/model).
            printf '      { id: "%s-reply", messages: ["reply", "declare_queryable"], flows: ["ingress"], permission: "allow", key_exprs: [%s] },\n' \
                "$name" "$(keys "$reply" "$list")"
        fi
    done
    echo "    ],"
    echo "    subjects: ["
    printf '%s\n' "$identities" | while read -r name role list; do
        printf '      { id: "%s", cert_common_names: ["%s"], usernames: ["%s"] },\n' "$name" "$name" "$name"
    done
    # A router is known by its certificate alone: the router a mesh router
    # connects to sends no password back.
    for name in $routers; do
        printf '      { id: "%s", cert_common_names: ["%s"] },\n' "$name" "$name"
    done
    echo "    ],"
    echo "    policies: ["
    all=$(printf '%s\n' "$identities" | awk '{printf "%s\"%s\"", (NR > 1 ? ", " : ""), $1}')
    fleet=$(printf '%s\n' "$identities" | awk '$2 == "visualizer" || $2 == "operator" {printf "%s\"%s\"", (n++ ? ", " : ""), $1}')
    printf '      { id: "everyone", rules: ["declarations"], subjects: [%s] },\n' "$all"
    printf '      { id: "fleet", rules: ["fleet-read", "fleet-receive"], subjects: [%s] },\n' "$fleet"
    printf '      { id: "mesh", rules: ["mesh"], subjects: [%s] },\n' \
        "$(printf '%s\n' $routers | awk '{printf "%s\"%s\"", (NR > 1 ? ", " : ""), $1}')"
    printf '%s\n' "$identities" | while read -r name role list; do
        rules="\"$name-put\""
        case $role in twin | controller | identifier) rules="$rules, \"$name-read\", \"$name-receive\"" ;; esac
        [ "$role" = operator ] || rules="$rules, \"$name-token\""
        case $role in controller | identifier) rules="$rules, \"$name-reply\"" ;; esac
        printf '      { id: "%s", rules: [%s], subjects: ["%s"] },\n' "$name" "$rules" "$name"
    done
    echo "    ],"
    echo "  },"
    # At most 20 queries a second per vehicle from one client link
    # (Zenoh's downsampling keeps the first query of each 50 ms per rule).
    echo "  downsampling: ["
    echo "    {"
    echo '      id: "query-rate",'
    echo '      messages: ["query"],'
    echo '      flows: ["ingress"],'
    printf '      rules: [%s],\n' "$(
        printf '%s\n' "$identities" | awk '$3 != "*" {print $3}' | tr ',' '\n' | sort -u |
            awk '{printf "%s{ key_expr: \"auv/%s/**\", freq: 20.0 }", (NR > 1 ? ", " : ""), $0}')"
    echo "    },"
    # And per key at most 20 statuses of each service, 20 references and
    # 50 models a second from one client link (a flood of puts is dropped at the
    # router; the loop's states and commands are not limited: lockstep
    # runs them as fast as the machines go).
    echo "    {"
    echo '      id: "put-rate",'
    echo '      messages: ["put"],'
    echo '      flows: ["ingress"],'
    printf '      rules: [%s],\n' "$(
        printf '%s\n' "$identities" | awk '{print $3}' | tr ',' '\n' | sort -u |
            awk '{
                printf "%s", (NR > 1 ? ", " : "")
                n = split("status/twin status/controller status/identifier status/visualizer reference", k, " ")
                for (i = 1; i <= n; i++) printf "{ key_expr: \"auv/%s/%s\", freq: 20.0 }, ", $0, k[i]
                printf "{ key_expr: \"auv/%s/model\", freq: 50.0 }", $0
            }')"
    echo "    },"
    echo "  ],"
}

# fill TEMPLATE NAME PASSWORD [ROUTER]: the template with the comment lines
# for setup.sh dropped, placeholders filled (a client's router, by default
# the main one; a router's listening port and the routers it connects to),
# and the lines @LIMITS@ and @ACL@ replaced by the blocks made once below.
fill() {
    at=$(printf '%s\n' "$all_routers" | awk -v n="${4:-router}" '$1 == n')
    # shellcheck disable=SC2086
    set -- "$1" "$2" "$3" $at
    connects=$(printf '%s\n' "$all_routers" | awk -v n="$2" '
        $1 == n { exit } NF { printf "%s\"tls/%s:%s\"", (k++ ? ", " : ""), $2, $3 }')
    sed -e '/^ *\/\/!/d' -e "s|@ROLE@|$2|g" -e "s|@PASSWORD@|$3|g" \
        -e "s|@ROUTER@|$5:$6|g" -e "s|@LISTEN@|0.0.0.0:$6|g" -e "s|@CONNECT@|$connects|g" "$1" |
        awk '/@LIMITS@/ { while ((getline l < ".limits.tmp") > 0) print l; close(".limits.tmp"); next }
             /@ACL@/ { while ((getline l < ".acl.tmp") > 0) print l; close(".acl.tmp"); next }
             { print }'
}
# Every router: NAME HOST PORT, the main one first, then the mesh's in the
# order given (each connects to those before it).
all_routers=$(printf 'router %s %s\n%s' "$host" "$port" "$meshes")
routers=$(printf '%s\n' "$all_routers" | awk 'NF {print $1}')
limits >.limits.tmp
acl >.acl.tmp
rm -f .made.tmp
trap 'rm -f .limits.tmp .acl.tmp .made.tmp' EXIT

# The router's certificate is made again (its names may have changed, and
# its bundle is redeployed anyway: its access rules list every identity).
cert router "extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san"
# An identity kept keeps its password.
[ -f router-users.txt ] && mv router-users.txt .router-users.old
[ -f .router-users.old ] || : >.router-users.old
: >router-users.txt
fill "$here/router.json5" router "$(openssl rand -hex 16)" >router.json5
# A mesh router: its certificate (for its host, and as a client of the
# routers it connects to), its password in the dictionary, its config.
printf '%s' "$meshes" | while read -r name mhost mport; do
    [ -n "$name" ] || continue
    msan=$(printf '%s' "$mhost" | tr -d '[]')
    if printf '%s' "$msan" | grep -Eq '^[0-9.]+$|:'; then msan="IP:$msan"; else msan="DNS:$msan"; fi
    cert "$name" "extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$msan"
    pw=$(openssl rand -hex 16)
    printf '%s:%s\n' "$name" "$pw" >>router-users.txt
    fill "$here/router.json5" "$name" "$pw" "$name" >"$name.json5"
done
printf '%s\n' "$identities" | while read -r name role list; do
    pw=""
    if kept "$name"; then
        pw=$(awk -F: -v n="$name" '$1 == n { print $2 }' .router-users.old)
    fi
    if [ -z "$pw" ]; then
        cert "$name" "extendedKeyUsage=clientAuth"
        pw=$(openssl rand -hex 16)
        echo "$name" >>.made.tmp
    fi
    printf '%s:%s\n' "$name" "$pw" >>router-users.txt
    at=$(printf '%s' "$placed" | awk -v n="$name" '$1 == n { print $2 }')
    fill "$here/client.json5" "$name" "$pw" "${at:-router}" >"$name.json5"
done
rm -f ca.srl .router-users.old

# Each identifier's own model-signing key (Ed25519): it signs every model
# with it (--sign-model-key NAME-signing.key), and a controller trusts it
# for that identifier's vehicles only (hosts/CONTROLLER/trust-model-key.args:
# --trust-model-key VEHICLES=NAME-signing.pub), so a key taken from one
# identifier host signs for no other host's vehicles. A key made on the
# identifier's own host (--signing-pub NAME=FILE) never comes here: only its
# public key does. An earlier run's keys are kept: controllers trust them.
printf '%s\n' "$identities" | while read -r name role list; do
    [ "$role" = identifier ] || continue
    imported=$(printf '%s' "$imports" | awk -v n="$name" '$1 == n { print $2 }')
    if [ -n "$imported" ]; then
        openssl pkey -pubin -in "$imported" -out "$name-signing.pub" 2>/dev/null
    elif [ -f "$name-signing.key" ]; then
        openssl pkey -in "$name-signing.key" -pubout -out "$name-signing.pub" 2>/dev/null
    elif [ ! -f "$name-signing.pub" ]; then
        openssl genpkey -algorithm ed25519 -out "$name-signing.key" 2>/dev/null
        openssl pkey -in "$name-signing.key" -pubout -out "$name-signing.pub" 2>/dev/null
    fi
    # (else: the public key of one made on its host, kept.)
done

# trust CONTROLLER-VEHICLES: one --trust-model-key line per identifier that
# serves any of them, for those vehicles.
trust() {
    printf '%s\n' "$identities" | while read -r name role list; do
        [ "$role" = identifier ] || continue
        both=$(printf '%s\n' "$1" | tr ',' '\n' | awk -v l="$list" '
            BEGIN { n = split(l, a, ","); for (i = 1; i <= n; i++) in_l[a[i]] = 1 }
            in_l[$0] { printf "%s%s", (k++ ? "," : ""), $0 }')
        [ -z "$both" ] || printf -- '--trust-model-key %s=%s-signing.pub\n' "$both" "$name"
    done
}

# One folder per host: only what that identity needs.
rm -rf hosts
bundle() {
    name=$1
    shift
    mkdir -p "hosts/$name"
    cp ca.pem "$name.pem" "$name-key.pem" "$name.json5" "$@" "hosts/$name/"
}
bundle router router-users.txt
for name in $routers; do
    [ "$name" = router ] || bundle "$name" router-users.txt
done
printf '%s\n' "$identities" | while read -r name role list; do
    case $role in
        identifier)
            if [ -f "$name-signing.key" ]; then bundle "$name" "$name-signing.key"; else bundle "$name"; fi ;;
        controller)
            trusted=$(trust "$list")
            bundle "$name" $(printf '%s\n' "$trusted" | sed -n 's/.*=//p')
            printf '%s\n' "$trusted" >"hosts/$name/trust-model-key.args" ;;
        *) bundle "$name" ;;
    esac
done

# Secrets 0600 even where a file was there before; certificates readable.
find . -type d -exec chmod 700 {} +
find . -type f \( -name '*-key.pem' -o -name '*.json5' -o -name 'router-users.txt' \
    -o -name '*signing.key' \) -exec chmod 600 {} +
find . -type f \( -name '*.pem' ! -name '*-key.pem' -o -name '*.pub' -o -name '*.args' \) -exec chmod 644 {} +
count=$(printf '%s\n' "$identities" | wc -l | tr -d ' ')
made=$( [ -f .made.tmp ] && wc -l <.made.tmp | tr -d ' ' || echo 0)
if [ -f model-signing.key ]; then
    echo "$out: model-signing.key (one key for every identifier, an earlier version's) is no longer bundled: each identifier has its own key now; redeploy the identifiers' and controllers' bundles" >&2
fi
meshed=$(printf '%s' "$meshes" | awk 'NF {printf "%s%s", (n++ ? ", " : ""), $1}')
if [ -n "$meshed" ]; then
    echo "$out: the mesh routers $meshed (hosts/ bundles; each connects to the main router and to those listed before it): redeploy every router's bundle"
fi
if [ "$kept_ca" = 1 ]; then
    echo "$out: the CA and the model-signing keys kept; $count client identities ($made made now, the others kept with their keys and passwords) and the router (configs for router $host:$port), hosts/ bundles: redeploy the router's and the new identities' bundles"
else
    echo "$out: CA, $count client identities and the router (configs for router $host:$port), hosts/ bundles, each identifier's model-signing key"
fi
