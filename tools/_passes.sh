# Sourced by tools/test and tools/ranges: `run_passes PYTHON [PYTEST ARGS]` runs one pytest
# selection in two passes. First every test not marked `timing`, on several workers at once
# (pytest-xdist; LADDER_TEST_WORKERS, default 3: most tests wait on buses, peers and subprocesses
# far more than they compute); then the `timing` tests (they judge real-time figures: tick rates,
# lateness, ticks that never wait, stop times) one at a time, with nothing else of the suite
# beside them. `-m EXPR` narrows both passes; `--junitxml=FILE` writes FILE-parallel.xml and
# FILE-timing.xml. Returns pytest's status: 0 only when both passes passed (a pass that selects
# nothing counts as passed, unless neither selected anything: then 5).
run_passes() {
  local python="$1"
  shift
  local workers="${LADDER_TEST_WORKERS:-3}" marker="" junit="" args=()
  while [ $# -gt 0 ]; do
    case "$1" in
      -m) marker="$2"; shift 2 ;;
      -m?*) marker="${1#-m}"; shift ;;
      --junitxml=*|--junit-xml=*) junit="${1#*=}"; shift ;;
      --junitxml|--junit-xml) junit="$2"; shift 2 ;;
      *) args+=("$1"); shift ;;
    esac
  done
  local parallel_only="not timing" timing_only="timing"
  if [ -n "$marker" ]; then
    parallel_only="($marker) and not timing"
    timing_only="($marker) and timing"
  fi
  local parallel_junit=() timing_junit=()
  if [ -n "$junit" ]; then
    parallel_junit=("--junitxml=${junit%.xml}-parallel.xml")
    timing_junit=("--junitxml=${junit%.xml}-timing.xml")
  fi
  local parallel=0 timing=0
  "$python" -m pytest -n "$workers" "${args[@]}" -m "$parallel_only" "${parallel_junit[@]}" || parallel=$?
  "$python" -m pytest "${args[@]}" -n 0 -m "$timing_only" "${timing_junit[@]}" || timing=$?
  case "$parallel:$timing" in
    0:0|0:5|5:0) return 0 ;;
    5:5) echo "test: no test was selected in either pass" >&2; return 5 ;;
  esac
  echo "test: the parallel pass exited $parallel, the timing pass $timing" >&2
  if [ "$parallel" -ne 0 ] && [ "$parallel" -ne 5 ]; then return "$parallel"; fi
  return "$timing"
}
