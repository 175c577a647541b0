# Sourced by tools/_setup.sh and tools/ranges: what the machine needs besides a venv.
# Checks the Python, installs (as root) the few Debian packages the tests use, and unpacks the
# independent peers they run (promtool, prometheus: tools/peer-tools) onto PATH, unless the
# sourcing script set setup_test_peers=no. Expects $repo.
python="${PYTHON:-python3}"
if ! "$python" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null; then
  echo "setup: ladder runs on Python 3.11 (pyproject.toml's requires-python);" \
    "$python is $("$python" -V 2>&1 || echo missing): set PYTHON to a Python 3.11" >&2
  exit 1
fi

need_apt=()
"$python" -c 'import ensurepip, venv' 2>/dev/null || need_apt+=(python3-venv)
command -v socat >/dev/null 2>&1 || need_apt+=(socat)
command -v ip >/dev/null 2>&1 || need_apt+=(iproute2)
# mbpoll: an independent Modbus client the tests run against (tools/bench and tools/ladder need none)
if [ "${setup_test_peers:-yes}" != no ]; then
  command -v mbpoll >/dev/null 2>&1 || need_apt+=(mbpoll)
fi
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "setup: installing Debian packages: ${need_apt[*]}" >&2
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}" >/dev/null
  else
    echo "setup: missing Debian packages: ${need_apt[*]} (run: sudo apt-get install ${need_apt[*]})" >&2
    exit 1
  fi
fi

# promtool and prometheus check /metrics (tests/dashboard); unpacked, never installed as a service.
if [ "${setup_test_peers:-yes}" != no ] && ! command -v promtool >/dev/null 2>&1; then
  if peers_bin="$("$repo/tools/peer-tools" prometheus)"; then
    export PATH="$peers_bin:$PATH"
  else
    echo "setup: promtool/prometheus unavailable; their tests will skip (or fail under LADDER_REQUIRE_PEERS=1)" >&2
  fi
fi

