#!/usr/bin/env bash
# FQI variants (issue 22), each on the same cached dynamics model, episodes and budget: one
# `fqi --methods fqi` run per variant and exploration-noise seed, into OUT/<variant>-seed<k>.
# Finished runs (results.json present) are kept. Summarise with benches/fqi_variants.py OUT.
#
#   bash benches/fqi_variants.sh OUT CACHE FEATURES "0 1 2" VARIANT...
#
# FQI_FLAGS (environment) adds flags to every run, e.g. FQI_FLAGS="--data-trajectories 1000".
#
# Variants (FQI keys over the main job's defaults; S = sampling_iters, 2 unless set):
#   paper       S = 2, 10 rollouts per iteration, one-step targets (SPEC 5)
#   s10         S = 10 (the authors' configs)
#   baseline    + a state-only baseline psi(s) . w in Q
#   paired      + 2 rollouts per initial state (5 states x 2 noise draws)
#   mc          Monte-Carlo targets (n_step = 100, the horizon)
#   nstep10     10-step targets
#   prox        + 1.0 |theta - theta_s|^2
#   s4, rpi5    S = 4; 5 rollouts per iteration
#   replay      learn from every sampling iteration's samples so far
#   fixed       every iteration rolls out from the same 10 initial states
#   selroll     select on the iterations' own rollout costs (no validation), fixed states
#   noise01/04  exploration noise std 0.1 / 0.4 (default 0.2)
#   and any "+"-joined combination, e.g. baseline+paired or s10+baseline.
set -euo pipefail
cd "$(dirname "$0")/.."
out=$1 cache=$2 features=$3 seeds=$4
shift 4
fqi="${CARGO_TARGET_DIR:-target}/release/fqi"
keys() {
  case "$1" in
    paper) ;;
    s10) echo "sampling_iters = 10" ;;
    s4) echo "sampling_iters = 4" ;;
    baseline) echo "state_baseline = true" ;;
    paired) echo "rollouts_per_state = 2" ;;
    mc) echo "n_step = 100" ;;
    nstep10) echo "n_step = 10" ;;
    prox) echo "prox = 1.0" ;;
    rpi5) echo "rollouts_per_iter = 5" ;;
    replay) echo "replay = true" ;;
    fixed) echo "fixed_states = true" ;;
    selroll) echo "select = \"Rollouts\""; echo "fixed_states = true" ;;
    noise01) echo "noise_std = 0.1" ;;
    noise04) echo "noise_std = 0.4" ;;
    *) echo "unknown variant part: $1" >&2; return 2 ;;
  esac
}
for variant in "$@"; do
  for seed in $seeds; do
    dir="$out/$variant-seed$seed"
    [ -f "$dir/results.json" ] && continue
    cfg="$(mktemp --suffix .toml)"
    {
      echo "[fqi]"
      echo "noise_seed = $((0xF00000 + seed * 0x10000))"
      IFS=+ read -ra parts <<<"$variant"
      for p in "${parts[@]}"; do keys "$p"; done
    } >"$cfg"
    # Every variant states its S: the paper's 2 unless a part sets it (the main job's default
    # run has S = 10, so leaving it out would change what "paper" means).
    grep -q '^sampling_iters' "$cfg" || echo "sampling_iters = 2" >>"$cfg"
    echo "== $variant seed $seed ($(date +%T))"
    # shellcheck disable=SC2086  # FQI_FLAGS: extra `fqi` flags, e.g. --data-trajectories 1000
    "$fqi" --features "$features" --methods fqi --config "$cfg" --out "$dir" --cache "$cache" \
      --quiet ${FQI_FLAGS:-}
    rm -f "$cfg"
  done
done
