#!/usr/bin/env bash
# mypy over the installed package names: cli/, pipeline/ and formats/ install as
# loctool.cli, loctool.pipeline and loctool.formats (setuptools package-dir), which mypy
# cannot map by itself, so a tree of links gives it the package names.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
tree=build/mypy-src
rm -rf "$tree" && mkdir -p "$tree/loctool"
for d in cli pipeline formats configs; do ln -s "$(pwd)/$d" "$tree/loctool/$d"; done
MYPYPATH="$tree" "$BIN/mypy" --config-file pyproject.toml -p loctool.pipeline -p loctool.formats -p loctool.cli "$@"
