#!/usr/bin/env bash
# Project-local set-up: installs the libtorch that tch expects into .deps/python
# (and, where missing, FFmpeg's development libraries from Debian's packages)
# from the PyPI PyTorch wheel. Idempotent: a second run checks a stamp and exits.
#
# Two routes (see README "libtorch"):
#   lean (default, CPU): the torch wheel alone plus the two small CUDA wheels
#     libtorch_cpu.so needs at load time (cudart, cupti); the CUDA half of the
#     wheel is deleted and libtorch.so no longer lists libtorch_cuda.so.
#   full (EXPO_FT_CUDA=1): the wheel with all its CUDA dependencies, untouched.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
deps="$root/.deps"
target="$deps/python"
torch_version=2.11.0
cudart_version=13.0.96
cupti_version=13.0.85
route=lean
[ "${EXPO_FT_CUDA:-0}" = "1" ] && route=full
stamp="$deps/setup-$route-torch-$torch_version.ok"

python=${PYTHON:-python3}
command -v "$python" >/dev/null || { echo "setup: python3 with pip is needed to fetch the PyTorch wheel from PyPI" >&2; exit 1; }

# FFmpeg's libraries (LeRobot's MP4 video features, crates/lerobot's `video`
# feature) and libclang (the binding generates its declarations at build
# time), from Debian's packages; the decoders for AV1 (dav1d) and H.264 come
# with libavcodec. Gloo's headers (libgloo-dev): PyTorch's wheel ships
# libtorch's Gloo process group but not the headers its declaration needs
# (crates/dist builds against them; the library itself is libtorch's).
debs="libavcodec-dev libavformat-dev libavutil-dev libswscale-dev libclang-dev pkg-config libgloo-dev"
have_ffmpeg() {
  command -v pkg-config >/dev/null && pkg-config --exists libavcodec libavformat libavutil libswscale &&
    ls /usr/lib/llvm-*/lib/libclang*.so* /usr/lib/*/libclang*.so* >/dev/null 2>&1 &&
    { [ -n "${GLOO_INCLUDE:-}" ] || [ -f /usr/include/gloo/algorithm.h ]; }
}
if ! have_ffmpeg; then
  echo "setup: installing FFmpeg's development libraries, libclang and Gloo's headers ($debs) from Debian's packages" >&2
  sudo=""
  [ "$(id -u)" = 0 ] || sudo=sudo
  if command -v apt-get >/dev/null && { [ -z "$sudo" ] || command -v sudo >/dev/null; }; then
    $sudo apt-get update -qq >&2
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends $debs >&2
  fi
  have_ffmpeg || {
    echo "setup: FFmpeg's libraries (libavcodec, libavformat, libavutil, libswscale, with pkg-config files), libclang and Gloo's headers are needed; on Debian or Ubuntu: apt-get install $debs" >&2
    exit 1
  }
fi

# openpi-client (PyPI), for the test that drives `expo-ft serve` the way an
# openpi robot client does: PYTHONPATH=.deps/openpi-client.
openpi_version=0.1.2
openpi="$deps/openpi-client"
openpi_stamp="$deps/setup-openpi-client-$openpi_version.ok"
if [ ! -f "$openpi_stamp" ]; then
  echo "setup: installing openpi-client $openpi_version into $openpi" >&2
  rm -rf "$openpi"
  "$python" -m pip install --root-user-action=ignore --disable-pip-version-check --no-warn-script-location \
    --quiet --target "$openpi" "openpi-client==$openpi_version"
  touch "$openpi_stamp"
fi

# gymnasium + numpy (PyPI), for the gymnasium bridge's tests (crates/gym): the
# bridge script runs under PYTHONPATH=.deps/gym.
gymnasium_version=1.2.3
numpy_version=2.2.6
gym="$deps/gym"
gym_stamp="$deps/setup-gym-$gymnasium_version-numpy-$numpy_version.ok"
if [ ! -f "$gym_stamp" ]; then
  echo "setup: installing gymnasium $gymnasium_version, numpy $numpy_version into $gym" >&2
  rm -rf "$gym" "$deps"/setup-gym-[0-9]*.ok
  "$python" -m pip install --root-user-action=ignore --disable-pip-version-check --no-warn-script-location \
    --quiet --target "$gym" "gymnasium==$gymnasium_version" "numpy==$numpy_version"
  touch "$gym_stamp"
fi

# TensorBoard's own reader (PyPI: tensorboard, protobuf, absl-py; numpy comes
# from .deps/gym), for the test that reads a run's tb/ events back the way
# TensorBoard does: PYTHONPATH=.deps/tensorboard:.deps/gym. No server parts.
tensorboard_version=2.20.0
protobuf_version=5.29.3
absl_version=2.1.0
tb="$deps/tensorboard"
tb_stamp="$deps/setup-tensorboard-$tensorboard_version.ok"
if [ ! -f "$tb_stamp" ]; then
  echo "setup: installing tensorboard $tensorboard_version (reader only) into $tb" >&2
  rm -rf "$tb" "$deps"/setup-tensorboard-*.ok
  "$python" -m pip install --root-user-action=ignore --disable-pip-version-check --no-warn-script-location \
    --quiet --no-deps --target "$tb" "tensorboard==$tensorboard_version" \
    "protobuf==$protobuf_version" "absl-py==$absl_version"
  touch "$tb_stamp"
fi

if [ -f "$stamp" ] && [ -f "$target/torch/lib/libtorch.so" ]; then
  exit 0
fi
echo "setup: installing libtorch $torch_version ($route route) into $target" >&2
rm -rf "$target" "$deps"/setup-lean-*.ok "$deps"/setup-full-*.ok
mkdir -p "$target"
pip_install() { "$python" -m pip install --root-user-action=ignore --disable-pip-version-check --no-warn-script-location --quiet --target "$target" "$@"; }

if [ "$route" = full ]; then
  pip_install "torch==$torch_version"
else
  pip_install --no-deps "torch==$torch_version" \
    "nvidia-cuda-runtime==$cudart_version.*" "nvidia-cuda-cupti==$cupti_version.*" "patchelf==0.17.2.4"
  lib="$target/torch/lib"
  # The CUDA half of the wheel: not loadable without cuBLAS/cuDNN, and 1 GB of disk.
  rm -f "$lib"/libtorch_cuda.so "$lib"/libtorch_cuda_linalg.so "$lib"/libc10_cuda.so \
        "$lib"/libtorch_nvshmem.so "$lib"/libcaffe2_nvrtc.so "$lib"/libtorch_python.so
  "$target/bin/patchelf" --remove-needed libtorch_cuda.so "$lib/libtorch.so"
  rm -rf "$target/torch/_inductor" "$target/torch/testing" "$target/functorch" "$target/torchgen"
fi
# tch's build script reads the version from here.
echo "$torch_version" > "$target/torch/build-version"
touch "$stamp"
echo "setup: done ($(du -sh "$target" | cut -f1) in .deps/python)" >&2
