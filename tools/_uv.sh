# Sourced by tools/lock and tools/ranges: sets $uv to the uv pinned in lock/uv.txt, installed
# (once, hash-checked) into a venv in ${LADDER_TOOLS_CACHE:-~/.cache/ladder-tools}.
uv_lock="$repo/lock/uv.txt"
uv_venv="${LADDER_TOOLS_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/ladder-tools}/uv-$(sha256sum "$uv_lock" | cut -c1-12)"
uv="$uv_venv/bin/uv"
if [ ! -x "$uv" ]; then
  echo "setup: installing uv from lock/uv.txt into $uv_venv" >&2
  rm -rf "$uv_venv"
  python3 -m venv "$uv_venv"
  "$uv_venv/bin/python" -m pip install -q --require-hashes -r "$uv_lock"
fi
