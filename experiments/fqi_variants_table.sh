#!/usr/bin/env bash
# FQI variants (issue 22), each on the same cached dynamics model, episodes and budget: one
# `fqi --methods fqi` run per variant and exploration-noise seed, into OUT/<variant>-seed<k>.
# Finished runs (results.json present) are kept. Summarise with
# experiments/fqi_variants_table.py OUT.
#
#   bash experiments/fqi_variants_table.sh OUT CACHE FEATURES "0 1 2" VARIANT...
#
# FQI_FLAGS (environment) adds flags to every run, e.g. FQI_FLAGS="--data-trajectories 1000".
#
# Variants (FQI keys over the main job's defaults; S = sampling_iters, 2 unless set; the start
# theta = 1, the paper's, unless set):
#   paper       S = 2, 10 rollouts per iteration, one-step targets (SPEC 5)
#   s10         S = 10 (the authors' configs)
#   baseline    + a state-only baseline psi(s) . w in Q
#   paired      + 2 rollouts per initial state (5 states x 2 noise draws)
#   mc          Monte-Carlo targets (n_step = 100, the horizon)
#   nstep10     10-step targets
#   prox        + 1.0 |theta - theta_s|^2
#   sN          S = N (e.g. s4, s10; s1 is a screen: validation of the start and one
#               refit)
#   replay      learn from every sampling iteration's samples so far
#   fixed       every iteration rolls out from the same 10 initial states
#   selroll     select on the iterations' own rollout costs (no validation), fixed states
#   noise0, noise0N  exploration noise std 0 / 0.N (noise002: 0.02, noise005: 0.05,
#               noise04: 0.4; default 0.2)
#   rpiN, rpsN  N rollouts per sampling iteration (default 10) / per initial state (paired
#               rollouts: rpi10+rps5 is 2 initial states x 5 noise draws)
#   proxN       + N |theta - theta_s|^2 (a trust region toward the theta that flew the samples)
#   valN        FQI's selection validates each candidate on N episodes (fqi.validation_episodes;
#               default 10, the protocol's shared set); val110 is a diagnostic of the selection
#               (experiments/selection_study_table.py), over any budget
#   voN         FQI's validation episodes start N seeds later (fqi.validation_offset):
#               replicates with other selection states
#   lovN        learn on the validation rollouts (fqi.learn_on_validation: noise 0, N
#               validation episodes that are the training rollouts too)
#   stN         the training episodes of iterations N.. (fqi.state_offset; st10, st20): other
#               initial states than the default schedule's, for state replicates
#   gamma0, gamma05, gamma07  discount 0 / 0.5 / 0.7 (default 0.9, the paper's)
#   initia, initia2, initlow, initex, initir, initsnr  FQI's start from the model's
#               per-term fit: fqi.init = InverseAction, InverseActionSquared, LowAction,
#               Explained, InverseResidual, SignalToNoise (default Ones)
#   support     the terms the start weights 0 stay 0 (fqi.fixed_support; with initlow: FQI
#               re-weights the start's half of the terms)
#   low25, low33, low67  LowAction keeps 25% / 33% / 67% of the terms (default 50%)
#   nf3, nf7    the dynamics model's neighbourhood n_f = 3 / 7 (default 5; a model of its own)
#   wd0, wd5e-3, wd5e-2  the dynamics training's weight decay 0 / 5e-3 / 5e-2 (default 5e-4;
#               a model of its own)
#   agg100, agg300  one round of data aggregation: the unweighted servo of the first model flies
#               100 / 300 noisy episodes, its full-length ones join the data, the model is
#               trained again on both (a model of its own)
#   winN        the servo's spatial window, std 0.N of the image width ([servo] window;
#               win125: 16 px of 128, win1875: 24 px), for every servo of the run
#   ffN         the servo's feedforward of its prediction residual at rate 0.N
#               ([servo] feedforward; ff2: 0.2, ff1: 0.1), for every servo of the run
#   and any "+"-joined combination, e.g. baseline+paired or s10+baseline.
set -euo pipefail
cd "$(dirname "$0")/.."
out=$1 cache=$2 features=$3 seeds=$4
shift 4
fqi="${CARGO_TARGET_DIR:-target}/release/fqi"
keys() {
  case "$1" in
    paper) ;;
    baseline) echo "state_baseline = true" ;;
    paired) echo "rollouts_per_state = 2" ;;
    mc) echo "n_step = 100" ;;
    nstep10) echo "n_step = 10" ;;
    prox) echo "prox = 1.0" ;;
    prox[0-9]*) echo "prox = ${1#prox}" ;;
    rpi[0-9]*) echo "rollouts_per_iter = ${1#rpi}" ;;
    rps[0-9]*) echo "rollouts_per_state = ${1#rps}" ;;
    replay) echo "replay = true" ;;
    fixed) echo "fixed_states = true" ;;
    selroll) echo "select = \"Rollouts\""; echo "fixed_states = true" ;;
    noise0) echo "noise_std = 0.0" ;;
    noise0[0-9]*) echo "noise_std = 0.${1#noise0}" ;;
    gamma0) echo "gamma = 0.0" ;;
    gamma05) echo "gamma = 0.5" ;;
    gamma07) echo "gamma = 0.7" ;;
    initia) echo 'init = "InverseAction"' ;;
    initia2) echo 'init = "InverseActionSquared"' ;;
    initlow) echo 'init = "LowAction"' ;;
    initex) echo 'init = "Explained"' ;;
    initir) echo 'init = "InverseResidual"' ;;
    initsnr) echo 'init = "SignalToNoise"' ;;
    support) echo "fixed_support = true" ;;
    low25) echo "low_action_share = 0.25" ;;
    low33) echo "low_action_share = 0.33" ;;
    low67) echo "low_action_share = 0.67" ;;
    # The model's keys live outside [fqi]: "top:" before every table, "train:" in [train],
    # "aggregate:" in [aggregate]; the servo's in [servo] ("servo:").
    nf3) echo "top:n_f = 3" ;;
    nf7) echo "top:n_f = 7" ;;
    wd0) echo "train:weight_decay = 0.0" ;;
    wd5e-3) echo "train:weight_decay = 0.005" ;;
    wd5e-2) echo "train:weight_decay = 0.05" ;;
    agg100) echo "aggregate:trajectories = 100" ;;
    agg300) echo "aggregate:trajectories = 300" ;;
    # Numbered parts: sN, stN, valN, voN, lovN, winN, ffN.
    win[0-9]*) echo "servo:window = 0.${1#win}" ;;
    ff[0-9]*) echo "servo:feedforward = 0.${1#ff}" ;;
    s[0-9]*) echo "sampling_iters = ${1#s}" ;;
    st[0-9]*) echo "state_offset = ${1#st}" ;;
    val[0-9]*) echo "validation_episodes = ${1#val}" ;;
    vo[0-9]*) echo "validation_offset = ${1#vo}" ;;
    lov[0-9]*)
      echo "learn_on_validation = true"; echo "noise_std = 0.0"
      echo "rollouts_per_iter = ${1#lov}"; echo "validation_episodes = ${1#lov}"
      ;;
    *) echo "unknown variant part: $1" >&2; return 2 ;;
  esac
}
for variant in "$@"; do
  for seed in $seeds; do
    dir="$out/$variant-seed$seed"
    [ -f "$dir/results.json" ] && continue
    cfg="$(mktemp --suffix .toml)"
    IFS=+ read -ra parts <<<"$variant"
    lines=()
    for p in "${parts[@]}"; do
      out_keys="$(keys "$p")" || exit 2
      [ -n "$out_keys" ] && while IFS= read -r k; do lines+=("$k"); done <<<"$out_keys"
    done
    {
      for k in "${lines[@]}"; do [[ $k == top:* ]] && echo "${k#top:}"; done
      # The servo: clip, and no window or feedforward unless a part sets one (the main job's
      # base config has both since 2026-12-24; 0 turns each off).
      echo "[servo]"
      echo 'mode = "clip"'
      for k in "${lines[@]}"; do [[ $k == servo:* ]] && echo "${k#servo:}"; done
      printf '%s\n' "${lines[@]}" | grep -q '^servo:window' || echo "window = 0.0"
      printf '%s\n' "${lines[@]}" | grep -q '^servo:feedforward' || echo "feedforward = 0.0"
      if printf '%s\n' "${lines[@]}" | grep -q '^train:'; then
        echo "[train]"
        for k in "${lines[@]}"; do [[ $k == train:* ]] && echo "${k#train:}"; done
      fi
      if printf '%s\n' "${lines[@]}" | grep -q '^aggregate:'; then
        echo "[aggregate]"
        for k in "${lines[@]}"; do [[ $k == aggregate:* ]] && echo "${k#aggregate:}"; done
      fi
      echo "[fqi]"
      echo "noise_seed = $((0xF00000 + seed * 0x10000))"
      for k in "${lines[@]}"; do
        [[ $k != top:* && $k != servo:* && $k != train:* && $k != aggregate:* ]] && echo "$k"
      done
    } >"$cfg"
    # Every variant states its S: the paper's 2 unless a part sets it (the main job's default
    # run has S = 10, so leaving it out would change what "paper" means).
    grep -q '^sampling_iters' "$cfg" || echo "sampling_iters = 2" >>"$cfg"
    # ... and its start: the paper's theta = 1 unless a part sets one (the main job's default
    # start is LowAction held to its support since 2026-12-24).
    grep -q '^init' "$cfg" || echo 'init = "Ones"' >>"$cfg"
    grep -q '^fixed_support' "$cfg" || echo "fixed_support = false" >>"$cfg"
    echo "== $variant seed $seed ($(date +%T))"
    # shellcheck disable=SC2086  # FQI_FLAGS: extra `fqi` flags, e.g. --data-trajectories 1000
    "$fqi" --features "$features" --methods fqi --config "$cfg" --out "$dir" --cache "$cache" \
      --quiet ${FQI_FLAGS:-}
    rm -f "$cfg"
  done
done
