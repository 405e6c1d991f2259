#!/usr/bin/env bash
# The RDM repair ablation of one locomotion planner: the stochastic table's setting (ε = 0.03,
# I = {2}, in-use calibration at quantiles 0.5 / 0.9, evaluation seeds 100–104 × 10), with each
# of RDM's release rules switched on alone and then together, beside DD 16 / 4 and Diffuser
# every 8 in the same run. native_batched physics and the scheduler (a few minutes a row on
# two cores). One sweep folder per row, `results/<planner>/sweep/ablation_<row>/`:
#   base      the table's RDM (paper depth, guided check, no repair gap) + DD 16/4, Diffuser/8
#   gap10     + the release's minimum gap between repairs (small_interval 10 = repair_gap 9);
#             any gap<k> sets small_interval k (repair_gap k - 1)
#   release   + the release's depth (noise to N_f // 3, denoise N_f)
#   unguided  + the release's unguided likelihood check (kl_guidance=False)
#   all       the three release rules together
#   fresh     the table's RDM with thresholds from fresh plans instead of plans in use
#   bash scripts/repair_ablation.sh CHECKPOINT WORKDIR ENV [ROW ...] [-- flags...]
# Env: SEEDS (default the evaluation seeds "(100,101,102,103,104)"; the tuning seeds are
# "(200,201,202,203,204)"), EPISODES (per seed, default 10), PREFIX (folder prefix, default
# "ablation"; folders are <PREFIX>_<row>).
set -eu
CK=${1:?usage: repair_ablation.sh CHECKPOINT WORKDIR ENV [ROW ...] [-- flags...]}
WD=${2:?}
ENV=${3:?}
shift 3
ROWS=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do ROWS+=("$1") && shift; done
[ $# -gt 0 ] && shift
[ ${#ROWS[@]} -eq 0 ] && ROWS=(base gap10 release unguided all fresh)
for row in "${ROWS[@]}"; do
  extra=(--config.sweep.dd_intervals="()" --config.sweep.diffuser_intervals="()")
  case "$row" in
    base) extra=(--config.sweep.dd_intervals="((16,4),)" --config.sweep.diffuser_intervals="(8,)") ;;
    gap[0-9]*) extra+=(--config.replan.repair_gap=$((${row#gap} - 1))) ;;
    release) extra+=(--config.replan.repair_depth=release) ;;
    unguided) extra+=(--config.replan.kl_guidance=False) ;;
    all) extra+=(--config.replan.repair_gap=9 --config.replan.repair_depth=release
      --config.replan.kl_guidance=False) ;;
    fresh) extra+=(--config.eval.calibration_source=fresh) ;;
    *) echo "unknown row $row; expected base gap<k> release unguided all fresh" >&2 && exit 2 ;;
  esac
  cal=(--config.eval.calibration_source=in_use --config.eval.calibration_interval=8
    --config.eval.calibration_episodes=2)
  [ "$row" = fresh ] && cal=()
  python -m experiments.sweep --config=experiments/configs/locomotion.py \
    --config.env_name="$ENV" --checkpoint="$CK" --workdir="$WD" --name="${PREFIX:-ablation}_$row" \
    --overwrite --config.replan.kl_steps="(2,)" "${cal[@]}" \
    --config.env_kwargs.backend=native_batched --config.eval.mode=scheduler \
    --config.sweep.seeds="${SEEDS:-(100,101,102,103,104)}" \
    --config.sweep.episodes_per_seed="${EPISODES:-10}" \
    --config.sweep.rdm_quantiles="((0.5,0.9),)" --config.sweep.rpdm_quantiles="()" \
    --config.sweep.sdm_thresholds="()" "${extra[@]}" "$@"
done
