#!/usr/bin/env bash
# Side by side on one machine: `trackvla bench` against one server (sessions in memory) and
# against N replicas sharing a private redis behind the shipped deploy/nginx.conf.
#
#   tools/fleet_bench.sh [REPLICAS=3] [SESSIONS=4] [FPS=2] [SECONDS=30]
#
# Prints both reports (JSON) and the store round trips of the fleet run. Needs redis-server,
# nginx and openssl; builds nothing (run `cargo build --release` first).
set -euo pipefail
cd "$(dirname "$0")/.."
replicas=${1:-3} sessions=${2:-4} fps=${3:-2} secs=${4:-30}
bin=target/release/trackvla
for p in redis-server nginx openssl; do
  command -v "$p" >/dev/null || PATH=$PATH:/usr/sbin:/sbin command -v "$p" >/dev/null ||
    { echo "$p is missing: apt-get install redis-server nginx openssl" >&2; exit 1; }
done
export PATH=$PATH:/usr/sbin:/sbin
dir=$(mktemp -d)
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; rm -rf "$dir"; }
trap cleanup EXIT
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
wait_http() { for _ in $(seq 1 100); do curl -fs "$1" >/dev/null 2>&1 && return 0; sleep 0.1; done; echo "no answer from $1" >&2; exit 1; }
bench() { "$bin" bench --server "$1" --sessions "$sessions" --fps "$fps" --duration "$secs" --synthetic --json; }

# One server, sessions in memory.
port=$(free_port)
"$bin" serve --addr "127.0.0.1:$port" --session-rate-per-min 0 2>"$dir/single.log" & pids+=($!)
wait_http "http://127.0.0.1:$port/healthz"
echo "== one server"
bench "http://127.0.0.1:$port"
kill "${pids[-1]}"; wait "${pids[-1]}" 2>/dev/null || true

# The fleet: redis, N replicas, nginx with the shipped config.
rport=$(free_port)
redis-server --port "$rport" --bind 127.0.0.1 --save '' --appendonly no --dir "$dir" \
  --logfile "$dir/redis.log" & pids+=($!)
for _ in $(seq 1 100); do [ "$(printf 'PING\r\n' | timeout 1 bash -c "exec 3<>/dev/tcp/127.0.0.1/$rport; cat >&3; head -c7 <&3" 2>/dev/null)" = $'+PONG\r' ] && break; sleep 0.1; done
upstreams=()
for i in $(seq 1 "$replicas"); do
  p=$(free_port)
  "$bin" serve --addr "127.0.0.1:$p" --session-store "redis://127.0.0.1:$rport/" \
    --session-rate-per-min 0 --trusted-proxy 127.0.0.1 2>"$dir/replica$i.log" & pids+=($!)
  upstreams+=("127.0.0.1:$p")
done
for u in "${upstreams[@]}"; do wait_http "http://$u/healthz"; done
openssl req -x509 -newkey rsa:2048 -nodes -subj /CN=localhost -days 1 \
  -keyout "$dir/key.pem" -out "$dir/cert.pem" >/dev/null 2>&1
hport=$(free_port) sport=$(free_port)
python3 - "$dir" "$hport" "$sport" "${upstreams[@]}" <<'EOF'
import sys, re
d, hport, sport, ups = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:]
out, replicas_done = [], False
for line in open("deploy/nginx.conf"):
    m = re.search(r"#\s*@(\w+)\s*$", line)
    tag = m.group(1) if m and not line.lstrip().startswith("#") else None
    ind = line[: len(line) - len(line.lstrip())]
    if tag == "REPLICA":
        if not replicas_done:
            out += [f"{ind}server {u} max_fails=2 fail_timeout=10s;\n" for u in ups]
            replicas_done = True
    elif tag == "HTTP_LISTEN": out.append(f"{ind}listen 127.0.0.1:{hport};\n")
    elif tag == "HTTPS_LISTEN": out.append(f"{ind}listen 127.0.0.1:{sport} ssl;\n")
    elif tag == "CERT": out.append(f"{ind}ssl_certificate {d}/cert.pem;\n")
    elif tag == "CERT_KEY": out.append(f"{ind}ssl_certificate_key {d}/key.pem;\n")
    elif tag == "ACCESS_LOG": out.append(f"{ind}access_log off;\n")
    elif tag == "TEMP": out.append(line.replace("/var/lib/nginx", d))
    else: out.append(line)
open(f"{d}/nginx.conf", "w").writelines(out)
EOF
nginx -p "$dir" -c "$dir/nginx.conf" -e "$dir/nginx.err" -g "daemon off; pid $dir/nginx.pid;" & pids+=($!)
wait_http "http://127.0.0.1:$hport/healthz"
echo "== $replicas replicas + redis + nginx"
bench "http://127.0.0.1:$hport"
echo "== store round trips (all replicas, ms): op count mean"
for u in "${upstreams[@]}"; do curl -fs "http://$u/metrics"; done | awk '
  /^trackvla_store_seconds_sum/ { match($0, /op="[a-z_]+"/); op=substr($0, RSTART+4, RLENGTH-5); s[op]+=$2 }
  /^trackvla_store_seconds_count/ { match($0, /op="[a-z_]+"/); op=substr($0, RSTART+4, RLENGTH-5); n[op]+=$2 }
  END { for (op in n) if (n[op] > 0) printf "%s %d %.3f\n", op, n[op], 1000*s[op]/n[op] }'
