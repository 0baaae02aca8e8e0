#!/usr/bin/env bash
# Build (once; cached) the separate RoboCasa GR1 virtual environment with stand-in assets.
#
#   scripts/build_robocasa_env.sh [DIR]     (default: $NOWWAM_ROBOCASA_VENV or ~/.cache/nowwam/robocasa-venv)
#
# RoboCasa (praxis-robocasa-gr1==0.2.0: numpy 2.2.5, mujoco 3.3.1, robosuite 1.5) cannot share the LIBERO
# environment (numpy < 2, robosuite 1.4); nowwam drives it in a worker process through
# nowwam/envs/bridge. Then: export NOWWAM_ROBOCASA_PYTHON=<the printed path>.
# Runs nowwam/envs/robocasa/venv.py by path (standard library only): no nowwam install needed.
set -euo pipefail
HERE=$(cd "$(dirname "$0")/.." && pwd)
exec python3 "$HERE/nowwam/envs/robocasa/venv.py" ${1:+--dir "$1"}
