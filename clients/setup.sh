#!/usr/bin/env bash
# Makes one venv per simulator client, clients/.venv/<name>, from the pinned
# clients/requirements/<name>.txt (gym-pusht and robosuite need different numpy majors, so they
# cannot share one). Every file is a complete pip freeze, installed with --no-deps so that
# nothing is resolved, and with --no-compile: Python byte-compiles a module when it is first
# imported, and only the imported ones (the install took 35 CPU-seconds compiling all, 19
# without). Idempotent: a venv whose requirements stamp matches is kept.
# `setup.sh pusht` or `setup.sh robosuite` makes only that one. A plain `setup.sh` leaves out the
# two of about 3 GB each: `setup.sh pytorch` makes the PyTorch reference of `msfm bench unet`
# (clients/pytorch_unet_bench.py), `setup.sh lerobot` the LeRobot dataset writer of
# clients/pusht_to_lerobot.py.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venvs="${MSFM_CLIENT_VENVS:-$here/.venv}"
names=("$@")
if [[ ${#names[@]} -eq 0 ]]; then
  names=()
  for file in "$here"/requirements/*.txt; do
    name="$(basename "$file" .txt)"
    [[ "$name" == pytorch || "$name" == lerobot ]] || names+=("$name")
  done
fi
for name in "${names[@]}"; do
  requirements="$here/requirements/$name.txt"
  if [[ ! -f "$requirements" ]]; then
    echo "clients: no $requirements (clients are: $(ls "$here/requirements" | sed 's/\.txt$//' | tr '\n' ' '))" >&2
    exit 2
  fi
  venv="$venvs/$name"
  stamp="$venv/.requirements.sha256"
  want="$(sha256sum "$requirements" | cut -d' ' -f1)"
  if [[ -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
    echo "clients: $venv is up to date"
    continue
  fi
  rm -rf "$venv"
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check --no-deps --no-compile -r "$requirements"
  echo "$want" > "$stamp"
  echo "clients: made $venv"
done
