#!/usr/bin/env bash
# The gym-hil recipe (docs/gym-bridge.md): installs pinned gym-hil, MuJoCo,
# gymnasium and numpy into .deps/gym-hil, for running gym_hil/PandaPickCube-v0
# through the gymnasium bridge. Not run by CI or by scripts/setup.sh: MuJoCo
# is 20 MB of wheels plus pygame, imageio-ffmpeg and friends, and nothing in
# the test suite needs it. Idempotent: a second run checks a stamp and exits.
#
# Rendering needs an OpenGL off-screen backend: MUJOCO_GL=egl (libegl1 and
# libegl-mesa0 for a CPU-only machine) or MUJOCO_GL=osmesa (libosmesa6).
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
deps="$root/.deps"
python=${PYTHON:-python3}
command -v "$python" >/dev/null || { echo "setup-gym-hil: python3 with pip is needed" >&2; exit 1; }

# gym-hil 0.1.14 asks for mujoco < 3.9 and gymnasium < 2; the gymnasium and
# numpy pins match scripts/setup.sh's .deps/gym.
gym_hil_version=0.1.14
mujoco_version=3.8.1
gymnasium_version=1.2.3
numpy_version=2.2.6
# What gym-hil 0.1.14 pulled in when the figures in docs/gym-bridge.md were
# measured, pinned so the recipe installs the same set.
transitive=(absl-py==2.5.1 cloudpickle==3.1.3 etils==1.15.0 evdev==2.0.0 farama-notifications==0.0.6
  fsspec==2026.9.0 glfw==2.11.0 hidapi==0.15.0 imageio==2.38.2 imageio-ffmpeg==0.8.2 pillow==13.0.0
  psutil==7.2.2 pygame==2.6.1 pynput==1.8.2 pyopengl==3.1.10 python-xlib==0.33 six==1.17.0
  typing-extensions==4.16.0 zipp==4.1.2)
target="$deps/gym-hil"
stamp="$deps/setup-gym-hil-$gym_hil_version-mujoco-$mujoco_version.ok"
if [ -f "$stamp" ]; then
  exit 0
fi
echo "setup-gym-hil: installing gym-hil $gym_hil_version, mujoco $mujoco_version into $target" >&2
rm -rf "$target" "$deps"/setup-gym-hil-*.ok
"$python" -m pip install --root-user-action=ignore --disable-pip-version-check --no-warn-script-location \
  --quiet --target "$target" "gym-hil==$gym_hil_version" "mujoco==$mujoco_version" \
  "gymnasium==$gymnasium_version" "numpy==$numpy_version" "${transitive[@]}"
touch "$stamp"
echo "setup-gym-hil: done ($(du -sh "$target" | cut -f1) in .deps/gym-hil)" >&2
