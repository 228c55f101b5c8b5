#!/usr/bin/env bash
# Build the D4RL-style datasets of the scores grid (docs/datasets.md's commands), skipping files that exist.
#   BEHAVIOR=<folder of the behaviour-policy zips> DATA=<output folder> bash scripts/build_scores_datasets.sh [name ...]
# Names (e.g. hopper-medium-v5) build only those; none builds all seven.
set -u
B="${BEHAVIOR:?set BEHAVIOR to the folder of the behaviour-policy zips}"
D="${DATA:-$HOME/.sb3_dcrl/datasets}"
export OMP_NUM_THREADS=1
mkdir -p "$D"
ONLY=" $* "
mk() {
    out="$1"; shift
    [ "$ONLY" != "  " ] && [[ "$ONLY" != *" $(basename "$out" .hdf5) "* ]] && return
    [ -s "$out" ] && { echo "have $out"; return; }
    python -m sb3_dcrl.datasets make "$@" --out "$out" --no-progress || echo "FAILED $out"
}
mk "$D/hopper-medium-v5.hdf5" --env Hopper-v5 --kind medium --policy "$B/sac_hopper.zip" --transitions 100000
mk "$D/halfcheetah-medium-v5.hdf5" --env HalfCheetah-v5 --kind medium --policy "$B/ars_halfcheetah.zip" --obs-norm "$B/ars_halfcheetah_obs_norm.npz" --transitions 100000
mk "$D/walker2d-medium-v5.hdf5" --env Walker2d-v5 --kind medium --policy "$B/ars_walker2d.zip" --obs-norm "$B/ars_walker2d_obs_norm.npz" --transitions 100000
mk "$D/hopper-medium-replay-v5.hdf5" --env Hopper-v5 --kind medium-replay --policy "$B/sac_hopper.zip" --train-steps 15000 --learning-starts 1000
mk "$D/hopper-medium-expert-v5.hdf5" --env Hopper-v5 --kind medium-expert --policy "$B/sac_hopper.zip" --expert-policy "$B/ars_hopper.zip" --expert-obs-norm "$B/ars_hopper_obs_norm.npz" --transitions 200000
mk "$D/halfcheetah-medium-expert-v5.hdf5" --env HalfCheetah-v5 --kind medium-expert --policy "$B/ars_halfcheetah.zip" --obs-norm "$B/ars_halfcheetah_obs_norm.npz" --expert-policy "$B/sac_halfcheetah.zip" --transitions 200000
mk "$D/walker2d-medium-expert-v5.hdf5" --env Walker2d-v5 --kind medium-expert --policy "$B/ars_walker2d.zip" --obs-norm "$B/ars_walker2d_obs_norm.npz" --expert-policy "$B/sac_walker2d.zip" --transitions 200000
