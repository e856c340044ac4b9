# Sourced by the pipeline scripts: run one training stage so that a stopped pipeline resumes.
#   train_stage RUN_DIR STEPS CMD...
# skips CMD when RUN_DIR's checkpoint has reached STEPS, adds `--resume RUN_DIR` when a checkpoint
# (or the halves of an interrupted save, which `--resume` sorts out) exists, else runs CMD as is.

# The step of RUN_DIR's complete checkpoint (0 when there is none).
checkpoint_step() {
  local f="$1/checkpoint/trainer_state.json"
  if [ -f "$f" ]; then
    grep -o '"step": *[0-9]*' "$f" | grep -o '[0-9]*$'
  else
    echo 0
  fi
}

train_stage() {
  local run=$1 steps=$2
  shift 2
  if [ "$(checkpoint_step "$run")" -ge "$steps" ]; then
    echo "$run: finished ($steps steps), skipped"
  elif [ -d "$run/checkpoint" ] || [ -d "$run/.checkpoint.tmp" ] || [ -d "$run/.checkpoint.old" ]; then
    "$@" --resume "$run"
  else
    "$@"
  fi
}
