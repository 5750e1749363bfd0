# Sourced by the verifier recipes (fit_verifier.sh, refit_confidence.sh), not run.
#
#   render_once DIR PAIRS PROTOCOL SPLIT OBJECTS SEED [more `regtool render` options]
#
# renders PAIRS pairs into DIR with `regtool render` unless DIR/pairs.json is there already, so a
# recipe run again resumes where it stopped.
render_once() {
  local out="$1" pairs="$2" protocol="$3" split="$4" objects="$5" seed="$6"
  shift 6
  [ -f "$out/pairs.json" ] || regtool render --out "$out" --pairs "$pairs" --protocol "$protocol" --split "$split" \
    --objects "$objects" --seed "$seed" "$@"
}
