#!/usr/bin/env bash
# A PostgreSQL server on 127.0.0.1 for tests/test_sweep_postgres.py (several sweep workers on one study).
# Debian's `postgresql` package, in a cluster of its own ("regnet", port $REGNET_PG_PORT, default 5433) that
# listens on 127.0.0.1 only; role and database "regnet"/"regnet_test". Idempotent, and quick when the server
# already answers. Installing and starting need root. Progress goes to stderr; stdout is one line,
#   export REGNET_TEST_POSTGRES_URL=postgresql://regnet:regnet@127.0.0.1:5433/regnet_test
# so that `eval "$(.ci/postgres.sh)"` sets the variable the test reads.
set -euo pipefail

CLUSTER=regnet
ROLE=regnet
PASSWORD=regnet
DB=regnet_test
PORT="${REGNET_PG_PORT:-5433}"

log() { echo "postgres.sh: $*" >&2; }
url() { echo "postgresql://$ROLE:$PASSWORD@127.0.0.1:$PORT/$DB"; }

if command -v psql >/dev/null && PGCONNECT_TIMEOUT=3 psql "$(url)" -Atqc 'select 1' >/dev/null 2>&1; then
    echo "export REGNET_TEST_POSTGRES_URL=$(url)"
    exit 0
fi
if [ "$(id -u)" != 0 ]; then
    log "no server answers at $(url | sed 's/:[^:@]*@/:***@/'); run this script as root to install and start one"
    exit 1
fi

if ! command -v pg_createcluster >/dev/null; then
    log "installing Debian's postgresql package"
    apt-get update -qq >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends postgresql >&2
fi
VERSION="$(ls /usr/lib/postgresql | sort -V | tail -n 1)"

existing="$(pg_lsclusters -h | awk -v v="$VERSION" -v c="$CLUSTER" '$1 == v && $2 == c {print $3}')"
if [ -z "$existing" ]; then
    log "creating cluster $VERSION/$CLUSTER on port $PORT"
    # --start-conf=manual: only this script starts it, never the boot scripts
    pg_createcluster "$VERSION" "$CLUSTER" --port "$PORT" --start-conf=manual >&2
else
    PORT="$existing"
fi
# localhost only, whatever the cluster was created with (Debian's postgresql.conf includes conf.d/)
echo "listen_addresses = '127.0.0.1'" > "/etc/postgresql/$VERSION/$CLUSTER/conf.d/regnet-localhost.conf"

status="$(pg_lsclusters -h | awk -v v="$VERSION" -v c="$CLUSTER" '$1 == v && $2 == c {print $4}')"
if [ "$status" = online ]; then
    pg_ctlcluster "$VERSION" "$CLUSTER" reload >&2
else
    log "starting cluster $VERSION/$CLUSTER"
    pg_ctlcluster "$VERSION" "$CLUSTER" start >&2
fi

as_postgres() { runuser -u postgres -- psql -p "$PORT" -v ON_ERROR_STOP=1 -Atq "$@"; }
if [ -z "$(as_postgres -c "select 1 from pg_roles where rolname = '$ROLE'")" ]; then
    as_postgres -c "create role $ROLE login password '$PASSWORD'" >&2
fi
if [ -z "$(as_postgres -c "select 1 from pg_database where datname = '$DB'")" ]; then
    as_postgres -c "create database $DB owner $ROLE" >&2
fi

for _ in $(seq 30); do
    if PGCONNECT_TIMEOUT=3 psql "$(url)" -Atqc 'select 1' >/dev/null 2>&1; then
        log "PostgreSQL $VERSION answers on 127.0.0.1:$PORT"
        echo "export REGNET_TEST_POSTGRES_URL=$(url)"
        exit 0
    fi
    sleep 1
done
log "cluster $VERSION/$CLUSTER started but $(url | sed 's/:[^:@]*@/:***@/') does not answer"
exit 1
