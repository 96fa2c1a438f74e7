#!/usr/bin/env bash
# benchmark.sh — seed sweeps of this repo's scripts from the shell: configuration × env × seed, run in
# parallel on this machine, one log per run, resumable. The presets are the paper's experiments
# (Figures 1, 4-9); `plot_results.py <out-dir>` draws their curves and tables. Usage: --help.
set -uo pipefail
set -f  # the env, seed and flag lists are split on spaces, never glob-expanded
# 4.4: empty arrays under set -u (older bash, such as CentOS 7's 4.2, calls them unbound)
((BASH_VERSINFO[0] * 100 + BASH_VERSINFO[1] >= 404)) ||
  { echo "error: benchmark.sh needs bash 4.4 or newer; this is bash $BASH_VERSION" >&2; exit 2; }

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"

usage() {
  cat <<'EOF'
usage: ./benchmark.sh [--preset NAME | --algos "ALGO ..."] [options] [-- FLAGS for every run]

Runs every (configuration, env, seed) of a sweep as
  python <script> --exp-name <config> --env-id <env> --seed <seed> --total-timesteps <budget> --no-progress-bar <flags>
with OMP_NUM_THREADS=1, from inside the output folder, so each run writes its tensorboard events to
<out>/runs/{env}__{config}__{seed}__{time}/ (the scripts' own layout) and its output to
<out>/logs/<config>/<env>__<seed>.log. A run that finished leaves <out>/logs/<config>/<env>__<seed>.done and
is skipped next time, so rerunning the same command resumes a killed or partly failed sweep: a run whose folder
holds a checkpoint.pt goes on from it (the same command plus --resume runs/<its folder>), any other unfinished run
starts again in a fresh folder. Ctrl-C or kill (TERM) stops the sweep: each run writes its checkpoint at its next
update and stops (exit 130 or 143), so the next sweep resumes it.

  --preset NAME         one of the paper's experiments (below); --algos, --envs, --seeds narrow or override it
  --algos "A B ..."     algorithms: ppo_plus ppo trpo sac (with --preset: keep only these algorithms' configs)
  --envs "E1 E2 ..."    env ids (default: the preset's, or Hopper-v5)
  --seeds S             "1-5", "1 2 3" or "1,2,3" (default: the preset's seed count, or 1-5)
  --total-timesteps N   the budget of every run (default: 1M; 5M for Humanoid-v5 and the Dog tasks, as the
                        authors' PPO+ launcher sets them)
  --algo-args "A=FLAGS" extra flags for algorithm A only (repeatable; FLAGS are split on spaces)
  --workers N           runs at once (default: the number of cores); each run uses one thread
  --out DIR             the sweep folder (default: results/benchmark/<preset>, or results/benchmark/custom)
  --dry-run             print the commands that would run, run nothing
  -- FLAGS              everything after -- is passed to every run, after the preset's flags

on a Slurm cluster, instead of running here
  --slurm               write an sbatch job array, one task per run not yet done, and submit it (prints the job id);
                        with --dry-run, write the script and its manifest but submit nothing
  --partition P  --cpus-per-task N (default 1; the run's OMP_NUM_THREADS)  --time T (HH:MM:SS or D-HH:MM:SS)
  --mem M (megabytes, or 4G)  --gpus G (a count, or TYPE:COUNT)              the array tasks' sbatch options
  --sbatch-args "OPTS"  more sbatch options, long ones of one word each (e.g. "--account=rrg-me --qos=normal")
  --workers N           with --slurm: at most N tasks of the array at once (--array=1-K%N); no limit by default
  --signal-lead S       S seconds (default 300) before a task's time limit, Slurm sends it USR1 (--signal=B:USR1@S):
                        its run checkpoints, the task requeues itself and resumes (Slurm may signal up to 60 s
                        early; a requeued task waits ~2.5 min at Slurm's defaults); 0: no signal, no requeue
The script goes to <out>/slurm/<time>/array.sbatch; its task i runs line i of manifest beside it
("config|algo|env|seed|command") through `benchmark.sh --slurm-task`, with the same log and .done marker as a
local run, so `plot_results.py <out>` reads a cluster's sweep as it reads a local one, and rerunning the same
command submits only the runs that are missing. A run still queued in an array of <out> is not started again.

presets (config: flags)                                              envs                 seeds
  mujoco           Fig. 4: ppo_plus, ppo (CleanRL's), ppo-ours (--config ours),
                   trpo (--config paper), sac                             5 MuJoCo-v5 tasks    1-10
  dog              Fig. 5: the same five                                  4 Dog tasks          1-10
  ablations        Fig. 6-7: ppo_plus and ppo_plus-{on-policy-critic, unbounded-actions,
                   no-entropy, no-layernorm, single-critic, no-gae, min-target}  MuJoCo  1-5
  lambda           Fig. 9: ppo_plus-lambdaL and ppo-lambdaL, L in 0.0 0.5 0.7 0.95       MuJoCo  1-5
  buffer           Fig. 8: ppo_plus-bufferB, B in 5000 10000 50000 100000 200000         MuJoCo  1-5
  ppo-sensitivity  Fig. 1: ppo, ppo-no-reward-norm, ppo-no-obs-norm, ppo-lambda0.0, ppo-lambda0.7  MuJoCo  1-5
  bounds           Fig. 2b: ppo, its out-of-bound actions (action_bounds_study.py --runs OUT)  MuJoCo  1-5
MuJoCo = Hopper-v5 Walker2d-v5 HalfCheetah-v5 Ant-v5 Humanoid-v5;
Dog = dm_control/dog-stand-v0 dm_control/dog-walk-v0 dm_control/dog-trot-v0 dm_control/dog-run-v0.

examples
  ./benchmark.sh --algos "ppo_plus ppo sac trpo" --envs "Hopper-v5 Walker2d-v5" --seeds 1-5 --workers 2
  ./benchmark.sh --preset ablations --envs Hopper-v5 --seeds 1-3 --total-timesteps 200000
  ./benchmark.sh --preset lambda --dry-run
  ./benchmark.sh --preset mujoco --algos "ppo_plus ppo trpo" --envs "Ant-v5 Hopper-v5" --seeds 1-3 --workers 2
  ./benchmark.sh --preset mujoco --slurm --partition cpu --time 2-00:00:00 --mem 4G
The python that runs the scripts is $PYTHON if set, else the `python` on PATH.
EOF
}

die() { echo "error: $*" >&2; exit 2; }

declare -A SCRIPT=([ppo_plus]=ppo_plus_continuous.py [ppo]=ppo_continuous.py [trpo]=trpo_continuous.py
                   [sac]=sac_continuous.py)
MUJOCO_ENVS="Hopper-v5 Walker2d-v5 HalfCheetah-v5 Ant-v5 Humanoid-v5"
DOG_ENVS="dm_control/dog-stand-v0 dm_control/dog-walk-v0 dm_control/dog-trot-v0 dm_control/dog-run-v0"

# the budgets of the authors' setup: 1M env steps, 5M for Humanoid and the Dog tasks. The paper's text gives no
# budget; github kallel-mahdi/supersac does: run_ppo_plus.py at 9d7cf193 (train(): max_steps = 5_000_000 for
# Humanoid-v5, HumanoidStandup-v5 and the Dog tasks stand, walk, trot, with run added in later scripts such as
# run_ppo_plus_off.py at 9975585e; --max_steps defaults to 1_000_000) and their Figure 4 plot, plots/benchmark.py at
# 8f3bff1 (MAX_STEPS: 1e6 per MuJoCo task, 5e6 for Humanoid-v5)
default_budget() {
  case "$1" in
    Humanoid-v5 | dm_control/dog-*) echo 5000000 ;;
    *) echo 1000000 ;;
  esac
}

# preset_configs NAME: one line per configuration, "config|algo|flags"
preset_configs() {
  local a l b
  case "$1" in
    # Fig. 4-5's lines (4.4, Table 2): PPO+, CleanRL's PPO, the paper's "PPO (ours)", the paper's TRPO (CleanRL PR 435), SAC
    mujoco | dog) printf '%s\n' "ppo_plus|ppo_plus|" "ppo|ppo|" "ppo-ours|ppo|--config ours" "trpo|trpo|--config paper" \
      "sac|sac|" ;;
    ablations)
      printf '%s\n' "ppo_plus|ppo_plus|" \
        "ppo_plus-on-policy-critic|ppo_plus|--no-off-policy-critic" \
        "ppo_plus-unbounded-actions|ppo_plus|--no-bounded-actions" \
        "ppo_plus-no-entropy|ppo_plus|--no-entropy" \
        "ppo_plus-no-layernorm|ppo_plus|--no-layer-norm" \
        "ppo_plus-single-critic|ppo_plus|--num-critics 1" \
        "ppo_plus-no-gae|ppo_plus|--gae-lambda 0.0" \
        "ppo_plus-min-target|ppo_plus|--min-target" ;;
    lambda) for a in ppo_plus ppo; do for l in 0.0 0.5 0.7 0.95; do echo "$a-lambda$l|$a|--gae-lambda $l"; done; done ;;
    buffer) for b in 5000 10000 50000 100000 200000; do echo "ppo_plus-buffer$b|ppo_plus|--buffer-size $b"; done ;;
    bounds) echo "ppo|ppo|" ;;  # Fig. 2b: how often CleanRL's PPO acts out of the Box (charts/out_of_bounds_*)
    ppo-sensitivity)
      printf '%s\n' "ppo|ppo|" "ppo-no-reward-norm|ppo|--no-norm-reward" "ppo-no-obs-norm|ppo|--no-norm-obs" \
        "ppo-lambda0.0|ppo|--gae-lambda 0.0" "ppo-lambda0.7|ppo|--gae-lambda 0.7" ;;
    *) die "unknown --preset '$1' (mujoco, dog, ablations, lambda, buffer, ppo-sensitivity, bounds)" ;;
  esac
}

parse_seeds() {  # "1-5" | "1 2 3" | "1,2,3" -> "1 2 3 4 5", as decimal integers (08 is 8, as the scripts read it)
  local s out=() part lo hi
  s="${1//,/ }"
  for part in $s; do
    if [[ "$part" =~ ^([0-9]+)-([0-9]+)$ ]]; then
      lo=$((10#${BASH_REMATCH[1]})) hi=$((10#${BASH_REMATCH[2]}))
      ((lo <= hi)) || die "--seeds range '$part' is empty"
      out+=($(seq "$lo" "$hi"))
    elif [[ "$part" =~ ^[0-9]+$ ]]; then
      out+=("$((10#$part))")
    else
      die "--seeds takes '1-5', '1 2 3' or '1,2,3', not '$1'"
    fi
  done
  ((${#out[@]})) || die "--seeds is empty"
  echo "${out[*]}"
}

# ---- one run, as a local sweep and a Slurm array task both run it: its log, its .done, .stopped or .failed marker,
# and its run folder: the one holding a checkpoint.pt is resumed, else a fresh one
base_of() { echo "$OUT/logs/$1/${2//\//_}__$3"; }           # config env seed -> logs/<config>/<env>__<seed>
run_dirs_of() (  # config env seed -> the run folders that run has written, oldest first; fails if none
  set +f
  local d found=1
  for d in "$OUT/runs/${2//\//_}__$1__$3__"*; do [[ -d "$d" ]] && echo "$d" && found=0; done
  return $found
)
checkpoint_of() {  # config env seed -> the latest of its run folders that holds a checkpoint.pt; fails if none
  local d last=""
  while IFS= read -r d; do [[ ! -f "$d/checkpoint.pt" ]] || last="$d"; done < <(run_dirs_of "$@")
  [[ -n "$last" ]] && echo "$last"
}
# the run's command, started in the background so that a signal reaches this shell while it waits: SIGTERM or
# SIGINT here (the local sweep's on_signal, Slurm's scancel, --signal-lead's USR1 in a task) is passed on to the
# run as SIGTERM, and the run checkpoints at its next update and exits 143
RUN_PID="" STOPPING=0 TRAPPED=0
# the commit of the checkout the scripts run from, for each log's header line (plot_results.py's runs table reads
# it): 7 hex digits, +changes where tracked files differ from it, unknown outside a git checkout
code_of() {
  local sha
  sha="$(git -C "$ROOT" rev-parse --short=7 HEAD 2>/dev/null)" || { echo unknown; return; }
  git -C "$ROOT" diff --quiet HEAD -- 2>/dev/null && echo "$sha" || echo "$sha+changes"
}
stop_run() { STOPPING=1 TRAPPED=1; [[ -z "$RUN_PID" ]] || kill -TERM "$RUN_PID" 2>/dev/null; }
# pid -> the run's own exit status. A trapped signal ends `wait` early with 128 + its number, and the run may end
# while the trap runs (a Ctrl-C reaches it too): so wait again until a wait ends untrapped; bash keeps the status
# of a child it has reaped, and the next wait returns it
wait_run() {
  local rc
  while TRAPPED=0; wait "$1"; rc=$?; ((TRAPPED)); do :; done
  return "$rc"
}
run_one() {  # label threads where name env seed cmd -> the run's exit status
  trap stop_run TERM INT  # (Ctrl-C signals the run itself as well; a run keeps the first signal it gets)
  local label="$1" threads="$2" where="$3" name="$4" env="$5" seed="$6" cmd="$7" base rc start=$SECONDS d lock
  local resume run code
  base="$(base_of "$name" "$env" "$seed")"
  mkdir -p "$(dirname "$base")"
  # the log, locked while the run lives: a second copy of the run (the same array submitted twice, a local
  # sweep beside an array) must not delete the first one's folder
  exec {lock}>>"$base.log"
  if command -v flock >/dev/null; then
    flock -n -E 75 "$lock" 2>/dev/null
    (($? != 75)) || { echo "[$label] $name $env seed $seed is running elsewhere: left alone"; return 75; }
  fi
  rm -f "$base.failed" "$base.stopped" "$base.done"
  # one folder per run: the latest one with a checkpoint goes on where it stopped (the scripts run inside $OUT,
  # so it is runs/<folder>); the others (attempts that stopped before their first checkpoint) are removed
  resume="$(checkpoint_of "$name" "$env" "$seed")" run="$cmd" code="$(code_of)"
  while IFS= read -r d; do [[ "$d" == "$resume" ]] || rm -rf "$d"; done < <(run_dirs_of "$name" "$env" "$seed")
  if [[ -n "$resume" ]]; then
    resume="runs/${resume##*/}" run+=" --resume $(printf '%q' "runs/${resume##*/}")"
    echo "[$label] resume $name $env seed $seed from $resume/checkpoint.pt"
    echo "# resuming $resume in $OUT$where with OMP_NUM_THREADS=$threads, code $code: $run" >>"$base.log"
  else
    echo "[$label] start $name $env seed $seed"
    echo "# in $OUT$where with OMP_NUM_THREADS=$threads, code $code: $run" >"$base.log"
  fi
  if ((STOPPING)); then
    rc=143
  else
    (cd "$OUT" && OMP_NUM_THREADS="$threads" exec bash -c "$run") >>"$base.log" 2>&1 </dev/null &
    RUN_PID=$!
    ((!STOPPING)) || kill -TERM "$RUN_PID" 2>/dev/null  # a signal just before it started
    wait_run "$RUN_PID"; rc=$?
    RUN_PID=""
  fi
  if ((rc == 0)); then
    printf '%s\n' "$cmd" >"$base.done.tmp" && mv "$base.done.tmp" "$base.done"
    echo "[$label] done  $name $env seed $seed ($((SECONDS - start)) s)"
  elif ((rc == 130 || rc == 143)); then  # stopped by a signal: not a failure, and its checkpoint is kept
    echo "$rc" >"$base.stopped"
    if checkpoint_of "$name" "$env" "$seed" >/dev/null; then
      echo "[$label] stopped $name $env seed $seed (exit $rc) at its checkpoint: the same command resumes it"
    else
      echo "[$label] stopped $name $env seed $seed (exit $rc) before its first checkpoint: the same command restarts it"
    fi
  else
    echo "$rc" >"$base.failed"
    echo "[$label] FAILED $name $env seed $seed (exit $rc): $base.log"
  fi
  return $rc
}
# a run is done when its marker holds the same script and flags (the python and the checkout's path may differ)
# and its run folder exists; a marker of another command stops everything
is_done() {  # algo name env seed cmd
  local base script done_cmd
  base="$(base_of "$2" "$3" "$4")"
  [[ -f "$base.done" ]] && run_dirs_of "$2" "$3" "$4" >/dev/null || return 1
  script="/${SCRIPT[$1]} " done_cmd="$(cat "$base.done")"
  if [[ "$done_cmd" != *"$script"* || "${done_cmd##*"$script"}" != "${5##*"$script"}" ]]; then
    die "$OUT already holds $2 $3 seed $4, made by another command ($base.done); use another --out, or delete that run"
  fi
}

# an array task of --slurm (its sbatch script calls this): run line I of the manifest. --signal-lead's USR1 (sent
# to this shell alone, ahead of the time limit) stops the run at its checkpoint, and the task requeues itself: Slurm
# does not requeue a job that reached its time limit. A TERM (scancel, the limit itself) stops the run the same
# way, with no requeue
if [[ "${1:-}" == --slurm-task ]]; then
  REQUEUE=0
  trap 'REQUEUE=1; stop_run' USR1
  [[ $# -eq 4 && "$4" =~ ^[1-9][0-9]*$ ]] || die "--slurm-task takes OUT MANIFEST INDEX (the array script of --slurm calls it)"
  OUT="$2" task="$(sed -n "${4}p" "$3" 2>/dev/null)"
  [[ -n "$task" ]] || die "no line $4 in the manifest '$3'"
  IFS='|' read -r name algo env seed cmd <<<"$task"
  # a requeued task, or a script submitted again by hand, leaves a finished run alone
  if is_done "$algo" "$name" "$env" "$seed" "$cmd"; then echo "[$4] $name $env seed $seed is already done"; exit 0; fi
  label="$4/$(wc -l <"$3")" id="${SLURM_ARRAY_JOB_ID:-?}_$4"
  run_one "$label" "${SLURM_CPUS_PER_TASK:-1}" " on ${SLURMD_NODENAME:-$HOSTNAME}, Slurm job $id" \
    "$name" "$env" "$seed" "$cmd"
  rc=$?
  ((REQUEUE && rc == 143)) || exit $rc
  # written first: a requeue ends this task at once
  note="the time limit is near (--signal-lead): requeued as Slurm job $id, which resumes the run from its checkpoint"
  echo "# $note" >>"$(base_of "$name" "$env" "$seed").log"
  echo "[$label] $note"
  if ! said="$(scontrol requeue "$id" 2>&1)"; then
    note="scontrol requeue $id failed (${said%%$'\n'*}): the same benchmark.sh command resumes the run"
    echo "# $note" >>"$(base_of "$name" "$env" "$seed").log"
    echo "[$label] $note" >&2
  fi
  exit $rc
fi

warn() { echo "benchmark.sh: warning: $*" >&2; }
lock_out() {  # one benchmark.sh at a time per sweep folder: two would delete each other's partial runs
  command -v flock >/dev/null || { warn "no flock here, so nothing stops a second sweep in $OUT at the same time"; return; }
  { exec 9>"$OUT/.benchmark.lock"; } 2>/dev/null || die "cannot write $OUT/.benchmark.lock"
  flock -n -E 75 9 2>/dev/null
  case $? in
    0) ;;
    75) die "another benchmark.sh is running in $OUT" ;;
    *) warn "flock does not work in $OUT (a file system without locks?), so nothing stops a second sweep there at the same time" ;;
  esac
}
refuse_queued_runs() {  # a run of the sweep still queued or running in an array of this folder must not start again
  [[ -d "$OUT/slurm" ]] && command -v squeue >/dev/null || return 0
  local listed job script folder here name env seed run
  local -A queued=() seen=()
  here="$(cd "$OUT" && pwd -P)/slurm/"  # squeue names the script by the path it was submitted with
  # every queued or running job of the user's, whatever SQUEUE_* variables would filter out
  if ! listed="$(unset "${!SQUEUE_@}"; squeue -a -h -t PD,R,CG,CF,S -u "$(id -un 2>/dev/null || echo "${USER:-}")" \
      -o '%F|%o' 2>&1)"; then
    warn "squeue failed (${listed%%$'\n'*}), so runs of $OUT still queued in Slurm cannot be left out"
    return 0
  fi
  while IFS='|' read -r job script; do
    [[ "$job" =~ ^[0-9]+$ && "$script" == /* && -z "${seen[$job]:-}" ]] || continue
    seen[$job]=1 folder="$(dirname "$script")"
    [[ "$(cd "$folder" 2>/dev/null && pwd -P)/" == "$here"* && -f "$folder/manifest" ]] || continue
    while IFS='|' read -r name _ env seed _; do
      queued["$name|$env|$seed"]="$job $script"
    done <"$folder/manifest"
  done <<<"$listed"
  for run in "${TODO[@]}"; do
    IFS='|' read -r name _ env seed _ <<<"$run"
    [[ -z "${queued[$name|$env|$seed]:-}" ]] || {
      set -- ${queued[$name|$env|$seed]}
      die "$name $env seed $seed is still in the queue, in Slurm job $1 ($2): wait for it (squeue -j $1) or cancel it (scancel $1)"
    }
  done
  return 0
}

# ---- arguments
PRESET="" ALGOS="" ENVS="" SEEDS="" BUDGET="" WORKERS="" OUT="" DRY_RUN=0 SLURM=0 SBATCH_ARGS="" LEAD=""
ARGV=("$@")
declare -A ALGO_ARGS=() SB=()
# the array tasks' sbatch options: the form each takes
declare -A SB_FORM=([partition]='^[A-Za-z0-9_.,-]+$' [cpus-per-task]='^[1-9][0-9]*$' [mem]='^[0-9]+[KMGTkmgt]?$'
                    [time]='^(([0-9]+-)?[0-9]+(:[0-9]+){0,2}|UNLIMITED|INFINITE)$' [gpus]='^([A-Za-z0-9_.-]+:)?[1-9][0-9]*$')
declare -A SB_HINT=([partition]="a partition name (or several, comma-separated)" [cpus-per-task]="a positive integer"
                    [mem]="megabytes, or a number with K, M, G or T (0: all of a node's)" [time]="MM, HH:MM:SS or D-HH:MM:SS"
                    [gpus]="a count, or TYPE:COUNT")
PASSTHROUGH=()
need() { [[ $# -ge 2 && -n "$2" ]] || die "$1 needs a value"; }
time_seconds() {  # a --time -> seconds (none if UNLIMITED): MM, MM:SS, HH:MM:SS, D-HH, D-HH:MM, D-HH:MM:SS
  local t="$1" d=0 f
  case "$t" in UNLIMITED | INFINITE) return ;; esac
  if [[ "$t" == *-* ]]; then
    d="${t%%-*}" t="${t#*-}"
    IFS=: read -ra f <<<"$t:0:0"
    echo $((10#$d * 86400 + 10#${f[0]} * 3600 + 10#${f[1]} * 60 + 10#${f[2]}))
  else
    IFS=: read -ra f <<<"$t"
    case ${#f[@]} in
      1) echo $((10#${f[0]} * 60)) ;;
      2) echo $((10#${f[0]} * 60 + 10#${f[1]})) ;;
      *) echo $((10#${f[0]} * 3600 + 10#${f[1]} * 60 + 10#${f[2]})) ;;
    esac
  fi
}
while [[ $# -gt 0 ]]; do
  case "$1" in
    -h | --help) usage; exit 0 ;;
    --preset) need "$@"; PRESET="$2"; shift 2 ;;
    --algos) need "$@"; ALGOS="$2"; shift 2 ;;
    --envs) need "$@"; ENVS="$2"; shift 2 ;;
    --seeds) need "$@"; SEEDS="$2"; shift 2 ;;
    --total-timesteps) need "$@"; BUDGET="$2"; shift 2 ;;
    --workers) need "$@"; WORKERS="$2"; shift 2 ;;
    --out) need "$@"; OUT="$2"; shift 2 ;;
    --algo-args)
      need "$@"; [[ "$2" == *=* ]] || die "--algo-args takes ALGO=FLAGS, e.g. --algo-args 'ppo=--config ours'"
      k="${2%%=*}"  # never an empty subscript: bash would drop the rest of the arguments
      [[ -n "$k" && -n "${SCRIPT[$k]:-}" ]] || die "unknown algorithm '$k' in --algo-args (ppo_plus, ppo, trpo, sac)"
      ALGO_ARGS["${2%%=*}"]+=" ${2#*=}"; shift 2 ;;
    --dry-run) DRY_RUN=1; shift ;;
    --slurm) SLURM=1; shift ;;
    --partition | --cpus-per-task | --time | --mem | --gpus) need "$@"; SB["${1#--}"]="$2"; shift 2 ;;
    --sbatch-args) need "$@"; SBATCH_ARGS+=" $2"; shift 2 ;;
    --signal-lead) need "$@"; LEAD="$2"; shift 2 ;;
    --) shift; PASSTHROUGH=("$@"); break ;;
    *) die "unknown option '$1' (script flags go after --; see --help)" ;;
  esac
done

for a in $ALGOS; do
  [[ -n "${SCRIPT[$a]:-}" ]] || die "unknown algorithm '$a' (ppo_plus, ppo, trpo, sac)"
done
# the sweep sets these per run and finds its runs by them: they cannot come from the extra flags
for f in "${PASSTHROUGH[@]}" ${ALGO_ARGS[@]+${ALGO_ARGS[@]}}; do
  case "$f" in
    --exp-name | --exp-name=* | --env-id | --env-id=* | --seed | --seed=*)
      die "${f%%=*} is set by the sweep: use --algos, --envs and --seeds (or a preset's configurations)" ;;
  esac
done
[[ -n "$PRESET$ALGOS" ]] || die "give --preset NAME or --algos \"ALGO ...\" (see --help)"
[[ -z "$BUDGET" || "$BUDGET" =~ ^[1-9][0-9]*$ ]] || die "--total-timesteps must be a positive integer, not '$BUDGET'"
if [[ -z "$WORKERS" ]] && ((!SLURM)); then WORKERS="$(nproc 2>/dev/null || getconf _NPROCESSORS_ONLN 2>/dev/null || echo 1)"; fi
[[ -z "$WORKERS" || "$WORKERS" =~ ^[1-9][0-9]*$ ]] || die "--workers must be a positive integer, not '$WORKERS'"
for k in "${!SB[@]}"; do
  ((SLURM)) || die "--$k is an option of the Slurm jobs: it needs --slurm"
  [[ "${SB[$k]}" =~ ${SB_FORM[$k]} ]] || die "--$k takes ${SB_HINT[$k]}, not '${SB[$k]}'"
done
if [[ -n "$LEAD" ]]; then
  ((SLURM)) || die "--signal-lead is an option of the Slurm jobs: it needs --slurm"
  [[ "$LEAD" =~ ^[0-9]+$ ]] && ((10#$LEAD <= 65535)) ||
    die "--signal-lead takes whole seconds from 0 (no signal) to 65535, not '$LEAD'"
  LEAD=$((10#$LEAD))
  limit="$(time_seconds "${SB[time]:-UNLIMITED}")"
  [[ -z "$limit" ]] || ((LEAD < limit)) ||
    die "--signal-lead $LEAD is not shorter than --time ${SB[time]} ($limit s): each task would be stopped at once"
fi
: "${LEAD:=300}"
# what sbatch's #SBATCH parser reads otherwise than the shell: a comment, an escape, quotes (and % in --output)
sbatch_safe() { [[ "$1" != *[%#\\\'\"]* ]]; }
slurm_out_ok() {  # path
  ((!SLURM)) || { [[ "$1" != *[[:space:]]* ]] && sbatch_safe "$1"; } ||
    die "--slurm needs an --out path without spaces, % # \\ ' or \" (sbatch reads them in its own way), not '$1'"
}
for o in $SBATCH_ARGS; do
  ((SLURM)) || die "--sbatch-args needs --slurm"
  [[ "$o" == --?* ]] || die "--sbatch-args takes long sbatch options of one word each, such as --account=NAME, not '$o'"
  sbatch_safe "$o" || die "--sbatch-args cannot hold % # \\ ' or \" (sbatch reads them in its own way): '$o'"
  k="${o%%=*}"  # sbatch takes an unambiguous prefix of a long option: --arr is --array
  for own in array output error chdir; do
    [[ ${#k} -gt 3 && "--$own" == "$k"* ]] && die "--sbatch-args cannot set $k (--$own): --slurm sets the array, its output and its folder"
  done
  [[ ${#k} -gt 3 && "--signal" == "$k"* ]] && die "--sbatch-args cannot set $k (--signal): --slurm sets it, as --signal-lead says"
done

if [[ -n "$PRESET" ]]; then
  CONFIGS="$(preset_configs "$PRESET")" || exit 2
  case "$PRESET" in
    dog) : "${ENVS:=$DOG_ENVS}"; : "${SEEDS:=1-10}" ;;
    mujoco) : "${ENVS:=$MUJOCO_ENVS}"; : "${SEEDS:=1-10}" ;;
    *) : "${ENVS:=$MUJOCO_ENVS}"; : "${SEEDS:=1-5}" ;;
  esac
  if [[ -n "$ALGOS" ]]; then  # keep the configurations of the named algorithms
    CONFIGS="$(while IFS='|' read -r name algo flags; do
      [[ " $ALGOS " == *" $algo "* ]] && echo "$name|$algo|$flags"; done <<<"$CONFIGS")"
    [[ -n "$CONFIGS" ]] || die "--preset $PRESET has no configuration of --algos '$ALGOS'"
  fi
else
  CONFIGS="$(for a in $ALGOS; do echo "$a|$a|"; done)"
  : "${ENVS:=Hopper-v5}" "${SEEDS:=1-5}"
fi
SEEDS="$(parse_seeds "$SEEDS")" || exit 2
[[ -n "${ENVS// /}" ]] || die "--envs is empty"
: "${OUT:=results/benchmark/${PRESET:-custom}}"
if [[ "$OUT" == /* ]]; then slurm_out_ok "$OUT"; else slurm_out_ok "$PWD/$OUT"; fi
if ((DRY_RUN && !SLURM)) && [[ ! -d "$OUT" ]]; then  # a local dry run creates nothing
  [[ "$OUT" == /* ]] || OUT="$PWD/$OUT"
else
  mkdir -p "$OUT" 2>/dev/null || die "cannot create --out '$OUT'"
  OUT="$(cd "$OUT" && pwd)"
fi
slurm_out_ok "$OUT"  # once more as resolved

# the interpreter, as an absolute path: runs start inside $OUT
PY="${PYTHON:-$(command -v python || command -v python3)}"
[[ -n "$PY" ]] || die "no python on PATH (activate the virtual environment, or set PYTHON)"
if [[ "$PY" == */* ]]; then PY="$(cd "$(dirname "$PY")" 2>/dev/null && pwd)/$(basename "$PY")"; fi
[[ -x "$PY" ]] || PY="$(command -v "$PY")" || die "PYTHON '${PYTHON:-python}' is not an executable"

# ---- the runs of the sweep: one line per run, "config|algo|env|seed|command"
RUNS=()
declare -A SEEN=()
while IFS='|' read -r name algo flags; do
  [[ "$name" != *__* ]] || die "configuration name '$name' must not contain '__'"
  for env in $ENVS; do
    for seed in $SEEDS; do
      [[ -z "${SEEN[$name|$env|$seed]:-}" ]] || die "$name $env seed $seed is given twice (--algos, --envs or --seeds)"
      SEEN[$name|$env|$seed]=1
      cmd=("$PY" "$ROOT/${SCRIPT[$algo]}" --exp-name "$name" --env-id "$env" --seed "$seed"
           --total-timesteps "${BUDGET:-$(default_budget "$env")}" --no-progress-bar
           $flags ${ALGO_ARGS[$algo]:-} "${PASSTHROUGH[@]}")
      line="$(printf '%q ' "${cmd[@]}")"
      RUNS+=("$name|$algo|$env|$seed|${line% }")
    done
  done
done <<<"$CONFIGS"

TODO=() SKIPPED=0
for run in "${RUNS[@]}"; do
  IFS='|' read -r name algo env seed cmd <<<"$run"
  if is_done "$algo" "$name" "$env" "$seed" "$cmd"; then SKIPPED=$((SKIPPED + 1)); else TODO+=("$run"); fi
done

# ---- on Slurm: one job array, a task per run to do
write_array_script() {  # dir -> the sbatch script of the runs in dir/manifest, with SBATCH_OPTS as #SBATCH lines
  local o
  echo "#!/usr/bin/env bash"
  echo "# benchmark.sh $(printf '%q ' "${ARGV[@]}")"
  echo "# the ${#TODO[@]} runs of the sweep in $OUT not done then ($SKIPPED were), one array task each: task i runs line i"
  echo "# of manifest (\"config|algo|env|seed|command\") as a local sweep runs it, logging to logs/<config>/<env>__<seed>.log."
  ((!LEAD)) || echo "# $LEAD s before a task's time limit Slurm sends it USR1: the run checkpoints, the task requeues itself."
  echo "# To rerun the runs that failed or were cut off, run the same benchmark.sh command again: each resumes from its"
  echo "# checkpoint where it has one."
  for o in "${SBATCH_OPTS[@]}"; do echo "#SBATCH $o"; done
  printf 'exec %q --slurm-task %q %q "${SLURM_ARRAY_TASK_ID:?submit this job array with sbatch}"\n' \
    "$ROOT/benchmark.sh" "$OUT" "$1/manifest"
}

if ((SLURM)); then
  if ((${#TODO[@]} == 0)); then
    echo "benchmark.sh: nothing to submit: all $SKIPPED runs in $OUT are done"
    echo "plot them: python plot_results.py $OUT"
    exit 0
  fi
  lock_out
  refuse_queued_runs
  if ((!DRY_RUN)); then
    command -v sbatch >/dev/null ||
      die "sbatch is not on PATH: --slurm submits with Slurm's sbatch (with --dry-run it only writes the job array)"
    # array indices stop below the cluster's MaxArraySize; sbatch's own refusal would not say what to do
    max="$(scontrol show config 2>/dev/null | sed -n 's/^MaxArraySize *= *\([0-9][0-9]*\).*/\1/p')"
    [[ -z "$max" ]] || ((${#TODO[@]} < max)) || die "${#TODO[@]} runs are more tasks than a job array takes here" \
      "(MaxArraySize = $max): submit the sweep in parts into the same --out, e.g. one --envs at a time"
  fi
  mkdir -p "$OUT/slurm" 2>/dev/null || die "cannot create $OUT/slurm"
  stamp="$OUT/slurm/$(date +%Y%m%d-%H%M%S)" n=1 dir=""
  until mkdir "${dir:=$stamp}" 2>/dev/null; do  # one folder per submission: a queued array keeps its manifest
    [[ -e "$dir" ]] || die "cannot create $dir"
    n=$((n + 1)) dir="$stamp-$n"
  done
  for run in "${TODO[@]}"; do echo "$run"; done >"$dir/manifest"
  SBATCH_OPTS=(--job-name="benchmark-${OUT##*/}" --array="1-${#TODO[@]}${WORKERS:+%$WORKERS}"
               --output="$dir/task-%A_%a.out" --chdir="$OUT" --export=ALL --cpus-per-task="${SB[cpus-per-task]:-1}")
  # --signal-lead: USR1 to the batch shell ahead of the limit; requeueable whatever the cluster's JobRequeue, and
  # the task's output appended to, not truncated, by each start
  ((!LEAD)) || SBATCH_OPTS+=(--signal="B:USR1@$LEAD" --requeue --open-mode=append)
  for o in partition time mem gpus; do [[ -z "${SB[$o]:-}" ]] || SBATCH_OPTS+=("--$o=${SB[$o]}"); done
  SBATCH_OPTS+=($SBATCH_ARGS)
  write_array_script "$dir" >"$dir/array.sbatch"
  if ((DRY_RUN)); then
    echo "benchmark.sh: wrote a job array of ${#TODO[@]} runs ($SKIPPED already done) of $OUT: $dir/array.sbatch"
    hand="$(printf '%q ' sbatch "${SBATCH_OPTS[@]}" "$dir/array.sbatch")"
    echo "submit it with: ${hand% }"
    exit 0
  fi
  # the options on the command line too: there they win over the SBATCH_* variables of the user's environment,
  # which would win over the script's #SBATCH lines
  if ! job="$(sbatch --parsable "${SBATCH_OPTS[@]}" "$dir/array.sbatch")"; then
    rm -rf "$dir"
    die "sbatch did not submit the job array (its message is above)"
  fi
  job="${job%%;*}"  # --parsable prints "id" or "id;cluster"
  echo "$job" >"$dir/job_id"
  echo "benchmark.sh: submitted Slurm job array $job: ${#TODO[@]} runs ($SKIPPED already done) of $OUT"
  echo "  script $dir/array.sbatch; task i runs line i of its manifest, Slurm's output in task-${job}_<i>.out beside it"
  echo "  each run logs to $OUT/logs/<config>/<env>__<seed>.log; follow the array with: squeue -j $job"
  echo "when it is done: python plot_results.py $OUT; to rerun what failed or was cut off, run the same command again"
  exit 0
fi

if ((DRY_RUN)); then
  echo "# ${#TODO[@]} runs to do, $SKIPPED already done, in $OUT (each with OMP_NUM_THREADS=1, from that folder; logs in logs/<config>/<env>__<seed>.log)"
  for run in "${TODO[@]}"; do echo "${run#*|*|*|*|}"; done
  exit 0
fi

# ---- running: at most $WORKERS at once; a failure does not stop the others
lock_out
refuse_queued_runs
on_signal() {  # each run writes its checkpoint at its next update and stops; exit status: 128 + the signal's number
  trap - INT TERM
  echo "benchmark.sh: stopping: each run checkpoints at its next update and stops" >&2
  local j; for j in $(jobs -p); do kill -TERM "$j" 2>/dev/null; done  # a worker passes it on to its run
  wait
  echo "benchmark.sh: interrupted; the same command resumes the sweep, each stopped run from its checkpoint" >&2
  exit "$1"
}
trap 'on_signal 130' INT
trap 'on_signal 143' TERM

echo "benchmark.sh: ${#TODO[@]} runs to do ($SKIPPED already done) in $OUT, $WORKERS at a time"
i=0
for run in "${TODO[@]}"; do
  IFS='|' read -r name algo env seed cmd <<<"$run"
  while (($(jobs -rp | wc -l) >= WORKERS)); do wait -n 2>/dev/null || sleep 0.2; done
  i=$((i + 1))
  run_one "$i/${#TODO[@]}" 1 "" "$name" "$env" "$seed" "$cmd" &
done
wait

FAILED=() STOPPED=()
for run in "${TODO[@]}"; do
  IFS='|' read -r name algo env seed cmd <<<"$run"
  base="$(base_of "$name" "$env" "$seed")"
  if [[ -f "$base.stopped" ]]; then  # its run was sent a signal by hand: a rerun resumes it
    STOPPED+=("$name $env seed $seed (exit $(cat "$base.stopped")): $base.log")
  elif [[ ! -f "$base.done" ]]; then
    FAILED+=("$name $env seed $seed (exit $(cat "$base.failed" 2>/dev/null || echo '?')): $base.log")
  fi
done
echo "benchmark.sh: $((${#TODO[@]} - ${#FAILED[@]} - ${#STOPPED[@]})) runs finished, $SKIPPED skipped (already done)," \
  "${#FAILED[@]} failed${STOPPED[*]:+, ${#STOPPED[@]} stopped}"
if ((${#FAILED[@]} + ${#STOPPED[@]})); then
  ((!${#FAILED[@]})) || printf '  failed: %s\n' "${FAILED[@]}"
  ((!${#STOPPED[@]})) || printf '  stopped: %s\n' "${STOPPED[@]}"
  echo "rerun the same command to retry only what is missing (a run with a checkpoint goes on from it)"
  exit 1
fi
echo "plot them: python plot_results.py $OUT"
