# once NAME CMD...: run CMD unless OUT/.done/NAME says it finished before; mark it when it succeeds.
# Sourced by scripts/eval-report (needs OUT; calls keep_save when the caller defines it).
# A lock per piece (OUT/.done/.NAME.lock): two calls over one folder that reach the same piece run it
# once; the second waits for the first and then finds its marker. A failed CMD leaves no marker, so a
# rerun runs it again.
once() {
  local name=$1; shift
  mkdir -p "$OUT/.done"
  local rc=0
  (
    flock 8
    if [[ -f "$OUT/.done/$name" ]]; then echo "scripts/eval-report: $name done before, skipped"; exit 99; fi
    "$@" || exit $?  # explicit: errexit does not hold inside a subshell tested by ||
    date +%FT%T > "$OUT/.done/$name.tmp" && mv "$OUT/.done/$name.tmp" "$OUT/.done/$name"
  ) 8>"$OUT/.done/.$name.lock" || rc=$?
  (( rc == 99 )) && return 0  # skipped: nothing new to keep
  (( rc == 0 )) || return "$rc"
  if declare -F keep_save >/dev/null; then keep_save; fi
}
