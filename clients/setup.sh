#!/usr/bin/env bash
# Makes clients/.venv with the pinned simulator clients' requirements. Idempotent: a venv whose
# requirements stamp matches is kept.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="${MSFM_CLIENT_VENV:-$here/.venv}"
stamp="$venv/.requirements.sha256"
want="$(sha256sum "$here/requirements.txt" | cut -d' ' -f1)"
if [[ -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
  echo "clients: $venv is up to date"
  exit 0
fi
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check -r "$here/requirements.txt"
echo "$want" > "$stamp"
echo "clients: made $venv"
