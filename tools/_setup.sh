# Sourced by the tools/ scripts: make the project's virtual environment ready.
# Creates .venv beside the repo (once) and installs the locked dependencies and the project into
# it, after tools/_system.sh (the Python, Debian packages, test peers; setup_test_peers=no skips
# the peers).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$repo/.venv"
# shellcheck source=tools/_system.sh
source "$repo/tools/_system.sh"

# The venv holds exactly lock/requirements.txt (hash-checked: what any machine installs on any
# day) and the project itself, editable. A changed lock or pyproject.toml makes it anew.
stamp="$venv/.installed"
wanted="$(cat "$repo/lock/requirements.txt" "$repo/pyproject.toml" | sha256sum | cut -d' ' -f1)"
if [ -x "$venv/bin/python" ] && [ "$(cat "$stamp" 2>/dev/null)" != "$wanted" ]; then
  echo "setup: lock/requirements.txt or pyproject.toml changed: making $venv anew" >&2
  rm -rf "$venv"
fi
if [ ! -x "$venv/bin/python" ]; then
  echo "setup: creating $venv" >&2
  "$python" -m venv "$venv"
fi
if [ "$(cat "$stamp" 2>/dev/null)" != "$wanted" ]; then
  echo "setup: installing the locked dependencies (lock/requirements.txt) and ladder into $venv" >&2
  "$venv/bin/python" -m pip install -q --disable-pip-version-check --require-hashes -r "$repo/lock/requirements.txt"
  "$venv/bin/python" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e "$repo"
  # The build leaves ladder.egg-info in the repository; with the repository on sys.path (python -m,
  # pytest) its entry points would shadow the installed ones once pyproject.toml changes.
  rm -rf "$repo/ladder.egg-info"
  echo "$wanted" > "$stamp"
fi
export PATH="$venv/bin:$PATH"
