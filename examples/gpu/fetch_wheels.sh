#!/usr/bin/env bash
# Run HERE (a machine that reaches PyPI) before a GPU session: the wheels the GPU machine lacks
# (its image has torch, numpy, opencv, yaml, matplotlib, pandas but no highway-env), for its
# Python 3.12, into wheels/ (ignored by git; carried to the GPU machine with the working tree).
set -euo pipefail
cd "$(dirname "$0")/../.."
pip download --no-deps -q -d wheels --python-version 3.12 --only-binary=:all: \
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 \
  highway-env==1.12.2 gymnasium==1.4.0 pygame-ce==2.5.8 farama-notifications==0.0.6
ls -1 wheels
