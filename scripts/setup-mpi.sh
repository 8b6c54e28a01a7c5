#!/usr/bin/env bash
# Installs what the `mpi` cargo feature (data-parallel training, docs/distributed.md) builds
# and runs with, where it is missing: OpenMPI (its library, headers and `mpirun`) and
# libclang, which the `mpi` crate's bindings are generated with at build time. From Debian's
# packages (libopenmpi-dev, openmpi-bin, libclang-dev), as root or through sudo. Idempotent:
# with both in place it does nothing. Any MPI library with `mpicc` works as well (MPICH, a
# cluster's module): install it yourself and this script has nothing to do.
set -euo pipefail

has_mpi() { command -v mpicc >/dev/null && command -v mpirun >/dev/null; }
has_libclang() {
    [[ -n "${LIBCLANG_PATH:-}" ]] && return 0
    # libclang itself, not libclang-cpp (which other packages bring and bindgen cannot use).
    compgen -G "/usr/lib/llvm-*/lib/libclang.so*" >/dev/null ||
        compgen -G "/usr/lib/*/libclang-[0-9]*.so*" >/dev/null
}
packages=()
has_mpi || packages+=(libopenmpi-dev openmpi-bin)
has_libclang || packages+=(libclang-dev)
((${#packages[@]} == 0)) && exit 0

if [[ $(id -u) == 0 ]]; then
    as_root=()
elif command -v sudo >/dev/null; then
    as_root=(sudo)
else
    echo "setup-mpi.sh: ${packages[*]} missing, and neither root nor sudo to install them" >&2
    exit 1
fi
command -v apt-get >/dev/null || {
    echo "setup-mpi.sh: no apt-get: install an MPI library (with mpicc) and libclang" >&2
    exit 1
}
install() {
    DEBIAN_FRONTEND=noninteractive "${as_root[@]}" apt-get install -y -q \
        "${packages[@]}" >/dev/null
}
echo "setup-mpi.sh: installing ${packages[*]}" >&2
# A machine's package lists may be older than the archive: refresh them once if asked to.
install || { "${as_root[@]}" apt-get update -q >/dev/null && install; }
has_mpi && has_libclang
