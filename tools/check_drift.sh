#!/usr/bin/env bash
# Export-drift check: nbdev-export, nbdev-clean and the README generator must leave the tree unchanged.
# Fails (exit 1) and shows what changed when a notebook and bsdual/ disagree, or a notebook is not clean.
# On a clean checkout (CI) this means `git diff` stays empty.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
snap() { { git diff HEAD; git status --porcelain --untracked-files=all -- bsdual nbs README.md; } | sha1sum; }
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
cp -r bsdual nbs "$tmp/"; cp README.md "$tmp/" 2>/dev/null || true
before=$(snap)
"$BIN/nbdev-export"
"$BIN/nbdev-clean"
"$BIN/python" tools/make_readme.py >/dev/null
if [ "$before" != "$(snap)" ]; then
  echo "DRIFT: nbdev-export / nbdev-clean changed these files (notebooks and bsdual/ disagree, or a notebook is not clean):" >&2
  diff -rq --no-dereference "$tmp/bsdual" bsdual | grep -v __pycache__ >&2 || true
  cmp -s "$tmp/README.md" README.md || echo "README.md differs from what nbs/index.ipynb generates" >&2
  diff -rq --no-dereference "$tmp/nbs" nbs | grep -v -e __pycache__ -e .ipynb_checkpoints >&2 || true
  exit 1
fi
echo "drift check: notebooks and bsdual/ agree, notebooks are clean"
