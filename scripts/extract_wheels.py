"""Copies what ciql needs out of the downloaded wheels into .deps (called by scripts/deps.sh).

Each target folder is built beside its final place and renamed into it, so an interrupted
run never leaves a half-filled folder that the next run would take for a complete one.
"""
import argparse
import fnmatch
import os
import shutil
import sys
import zipfile
from pathlib import Path

# libtorch_cpu loads libgomp and, even in a CPU build, the CUDA runtime and CUPTI.
TORCH_CPU_LIBS = ["libtorch_cpu.so", "libtorch.so", "libc10.so", "libgomp.so.1"]
TORCH_CUDA_LIBS = ["libtorch_cuda.so", "libc10_cuda.so", "libtorch_cuda_linalg.so",
                   "libtorch_nvshmem.so", "libcaffe2_nvrtc.so", "libtorch_global_deps.so"]
ROBOSUITE_ASSETS = ["robots/iiwa/", "grippers/", "arenas/", "bases/", "textures/", "objects/"]


def wheel(wheels: Path, name: str) -> zipfile.ZipFile:
    found = sorted(wheels.glob(f"{name}-*.whl"))
    if not found:
        sys.exit(f"deps: wheel {name} is missing from {wheels}")
    return zipfile.ZipFile(found[0])


def copy_member(z: zipfile.ZipFile, member: str, dest: Path) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    with z.open(member) as src, open(dest, "wb") as out:
        shutil.copyfileobj(src, out, 1 << 20)
    mode = (z.getinfo(member).external_attr >> 16) & 0o777
    os.chmod(dest, mode or 0o644)


def copy_tree(z: zipfile.ZipFile, prefix: str, dest: Path) -> int:
    n = 0
    for member in z.namelist():
        if member.startswith(prefix) and not member.endswith("/"):
            copy_member(z, member, dest / member[len(prefix):])
            n += 1
    return n


def replace(staged: Path, final: Path) -> None:
    if final.exists():
        shutil.rmtree(final)
    staged.rename(final)


def libtorch(wheels: Path, dest: Path, variant: str) -> None:
    staged = dest / ".staging-libtorch"
    shutil.rmtree(staged, ignore_errors=True)
    torch = wheel(wheels, "torch")
    copy_tree(torch, "torch/include/", staged / "include")
    libs = TORCH_CPU_LIBS + (TORCH_CUDA_LIBS if variant == "cuda" else [])
    for lib in libs:
        copy_member(torch, f"torch/lib/{lib}", staged / "lib" / lib)
    cuda_wheels = ["nvidia_cuda_runtime", "nvidia_cuda_cupti"]
    if variant == "cuda":
        cuda_wheels = sorted({p.name.split("-")[0] for p in wheels.glob("nvidia_*.whl")})
    for name in cuda_wheels:
        z = wheel(wheels, name)
        for member in z.namelist():
            if "/lib/" in member and fnmatch.fnmatch(os.path.basename(member), "*.so*"):
                wanted = variant == "cuda" or os.path.basename(member) in (
                    "libcudart.so.13", "libcupti.so.13")
                if wanted:
                    copy_member(z, member, staged / "lib" / os.path.basename(member))
    # torch-sys reads the version from this file when checking LIBTORCH.
    (staged / "build-version").write_text("2.13.0" + ("" if variant == "cuda" else "+cpu") + "\n")
    replace(staged, dest / "libtorch")


def mujoco(wheels: Path, dest: Path) -> None:
    staged = dest / ".staging-mujoco"
    shutil.rmtree(staged, ignore_errors=True)
    z = wheel(wheels, "mujoco")
    copy_member(z, "mujoco/libmujoco.so.3.17.0", staged / "lib" / "libmujoco.so.3.17.0")
    # mujoco-rs links -lmujoco from MUJOCO_DYNAMIC_LINK_DIR, so it needs this name.
    os.symlink("libmujoco.so.3.17.0", staged / "lib" / "libmujoco.so")
    replace(staged, dest / "mujoco")


def robosuite(wheels: Path, dest: Path) -> None:
    staged = dest / ".staging-robosuite"
    shutil.rmtree(staged, ignore_errors=True)
    z = wheel(wheels, "robosuite")
    root = "robosuite/models/assets/"
    for sub in ROBOSUITE_ASSETS:
        if copy_tree(z, root + sub, staged / "assets" / sub) == 0:
            sys.exit(f"deps: robosuite wheel has no {root + sub}")
    copy_member(z, "robosuite-1.5.2.dist-info/licenses/LICENSE", staged / "LICENSE")
    replace(staged, dest / "robosuite")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--wheels", type=Path, required=True)
    p.add_argument("--dest", type=Path, required=True)
    p.add_argument("--variant", choices=["cpu", "cuda"], required=True)
    a = p.parse_args()
    libtorch(a.wheels, a.dest, a.variant)
    mujoco(a.wheels, a.dest)
    robosuite(a.wheels, a.dest)


if __name__ == "__main__":
    main()
