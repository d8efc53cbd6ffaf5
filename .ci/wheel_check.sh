#!/usr/bin/env bash
# The installed wheel, not the checkout: build it, install it into a clean virtual environment
# outside the repository, and from there render the quickstart and run its fill. Catches
# templates or data missing from the package (issue #12).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-python3}"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
say() { printf 'wheel_check: %s\n' "$*" >&2; }

say "building the wheel"
(cd "$WORK" && "$ROOT/.venv/bin/python" -m build --wheel --outdir "$WORK/dist" "$ROOT") >"$WORK/build.log" 2>&1 \
    || { tail -30 "$WORK/build.log"; exit 1; }
n_templates=$("$ROOT/.venv/bin/python" -c "import sys, zipfile; print(sum(n.endswith('.j2') for n in zipfile.ZipFile(sys.argv[1]).namelist()))" "$WORK"/dist/*.whl)
say "wheel holds $n_templates templates"
[[ "$n_templates" -ge 10 ]] || { say "templates missing from the wheel"; exit 1; }

say "installing it into a clean virtual environment"
"$PY" -m venv "$WORK/venv"
"$WORK/venv/bin/python" -m pip install -q "$WORK"/dist/*.whl >"$WORK/pip.log" 2>&1 || { tail -30 "$WORK/pip.log"; exit 1; }

cd "$WORK"   # away from the checkout: only the installed package can be imported
where=$("$WORK/venv/bin/python" -c "import regomech, sys; print(regomech.__file__)")
case "$where" in "$WORK/venv/"*) ;; *) say "regomech imported from $where, not the clean venv"; exit 1 ;; esac
cat >"$WORK/fill_only.toml" <<TOML
extends = "$ROOT/studies/quickstart.toml"
name = "wheel_check"
steps = ["fill"]
TOML
export XDG_CACHE_HOME="$WORK/cache"
"$WORK/venv/bin/regomech" render "$ROOT/studies/quickstart.toml" --out "$WORK/render" >/dev/null
test -s "$WORK/render/fill/fill.in" && test -s "$WORK/render/wheel/wheel.in" && test -s "$WORK/render/triaxial/s1_5000/triaxial.in"
"$WORK/venv/bin/regomech" run "$WORK/fill_only.toml" --out "$WORK/run" -q
test -s "$WORK/run/fill/bed.json" && test -s "$WORK/run/fill/timestep.json"
find "$WORK/venv" -name 'wheel_*.stl' | grep -q . && { say "a mesh was cached inside the installed tree"; exit 1; }
say "ok: rendered the quickstart and ran its fill from the installed wheel ($where)"
