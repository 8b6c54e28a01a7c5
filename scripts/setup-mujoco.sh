#!/usr/bin/env bash
# Fetches real MuJoCo for the `mujoco` cargo feature (multi-agent MuJoCo in madt-envs):
# libmujoco.so.3.17.0 from PyPI's `mujoco==3.17.0` wheel (the version mujoco-rs 7.0.0 binds)
# and Gymnasium 1.4.0's robot MJCF files, into vendor/mujoco/ (gitignored). Idempotent: a
# second run with everything in place does nothing. Needs python3 with pip and the PyPI
# registry; nothing else.
#
#   vendor/mujoco/lib/libmujoco.so(.3.17.0)   what cargo links and the binaries load
#   vendor/mujoco/assets/*.xml                 half_cheetah, walker2d_v5, ant, hopper
#
# .cargo/config.toml points MUJOCO_DYNAMIC_LINK_DIR at vendor/mujoco/lib, and the crates'
# build scripts embed it as an rpath, so `cargo test --features mujoco` needs no other set-up.
set -euo pipefail
cd "$(dirname "$0")/.."

dest=vendor/mujoco
stamp="$dest/.complete-mujoco-3.17.0-gymnasium-1.4.0"
complete() {
    [[ -f "$stamp" && -f "$dest/lib/libmujoco.so.3.17.0" && -L "$dest/lib/libmujoco.so" ]] || return 1
    for name in half_cheetah.xml walker2d_v5.xml ant.xml hopper.xml; do
        [[ -f "$dest/assets/$name" ]] || return 1
    done
}
complete && exit 0
rm -f "$stamp"

case "$(uname -m)" in
x86_64) platform=manylinux_2_28_x86_64 ;;
aarch64) platform=manylinux_2_28_aarch64 ;;
*)
    echo "setup-mujoco: no MuJoCo 3.17.0 wheel for $(uname -m)" >&2
    exit 1
    ;;
esac

wheels="$dest/wheels"
mkdir -p "$wheels" "$dest/lib" "$dest/assets"
# Hashes pin the exact files PyPI serves for these versions (pip checks them).
cat >"$wheels/requirements.txt" <<'EOF'
mujoco==3.17.0 \
    --hash=sha256:d66928d86a2d1b601bbaa4dc11db50214d17d5301bb8afd84721313b67ff0874 \
    --hash=sha256:91a70ed9979c383ff1f5c03f25cc2e1280a8254c1a8e558d5dd7f4184f01efc9
gymnasium==1.4.0 \
    --hash=sha256:1cb947c59e7c72d8eabb2c2274c00cd20948e69f8452a9ef4092223be24fdf0e
EOF
python3 -m pip download --quiet --no-deps --only-binary=:all: --require-hashes \
    --python-version 3.11 --platform "$platform" -r "$wheels/requirements.txt" -d "$wheels"

python3 - "$dest" <<'EOF'
import glob, os, sys, zipfile
dest = sys.argv[1]
def extract(pattern, member, target):
    (wheel,) = glob.glob(os.path.join(dest, "wheels", pattern))
    with zipfile.ZipFile(wheel) as z, z.open(member) as src:
        tmp = target + ".tmp"
        with open(tmp, "wb") as out:
            out.write(src.read())
        os.replace(tmp, target)
extract("mujoco-3.17.0-*.whl", "mujoco/libmujoco.so.3.17.0",
        os.path.join(dest, "lib", "libmujoco.so.3.17.0"))
for name in ["half_cheetah.xml", "walker2d_v5.xml", "ant.xml", "hopper.xml"]:
    extract("gymnasium-1.4.0-*.whl", "gymnasium/envs/mujoco/assets/" + name,
            os.path.join(dest, "assets", name))
EOF
ln -sfn libmujoco.so.3.17.0 "$dest/lib/libmujoco.so"
rm -f "$wheels"/*.whl
touch "$stamp"
echo "setup-mujoco: MuJoCo 3.17.0 and Gymnasium 1.4.0 assets in $dest"
