"""Build the installable extension zips with Blender's own builder (blender_ext.py).

For each Python ABI of Blender (cp311: Blender 4.2-5.0; cp313: Blender 5.1+)
the package is staged with the scipy and opencv-python-headless wheels of
every platform, its manifest gets the wheel list and the Blender version range,
and ``blender_ext.py build --split-platforms`` writes one zip per platform.

    .venv/bin/python packaging/build_extension.py --output-dir dist
    .venv/bin/python packaging/build_extension.py --platforms linux-x64 --abis cp311
"""
from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# Pinned like requirements.txt: the same versions are tested.
WHEELS = {"scipy": "1.15.3", "opencv-python-headless": "4.11.0.86"}
PLATFORM_TAGS = {
    "linux-x64": ["manylinux_2_17_x86_64", "manylinux2014_x86_64", "manylinux_2_28_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_14_0_arm64", "macosx_12_0_arm64", "macosx_11_0_arm64"],
    "macos-x64": ["macosx_14_0_x86_64", "macosx_12_0_x86_64", "macosx_10_13_x86_64", "macosx_10_9_x86_64"],
}
ABIS = {  # python version, Blender version range (max is exclusive)
    "cp311": ("3.11", "4.2.0", "5.1.0"),
    "cp313": ("3.13", "5.1.0", None),
}
PACKAGE_FILES = ["__init__.py", "addon", "blender_manifest.toml", "LICENSE", "README.md", "licenses", "data"]


def blender_ext_script() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("bpy")  # the builder ships inside the bpy wheel; no need to start Blender
    if spec is None or spec.origin is None:
        raise SystemExit("bpy is not installed: run `make setup`")
    base = Path(spec.origin).resolve().parent
    found = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise SystemExit(f"blender_ext.py not found under {base}")
    return found[-1]


def download_wheels(abi: str, platform: str, cache: Path) -> list[Path]:
    python_version = ABIS[abi][0]
    cache.mkdir(parents=True, exist_ok=True)
    wheels = []
    for name, version in WHEELS.items():
        cmd = [sys.executable, "-m", "pip", "download", "-q", "--only-binary=:all:", "--no-deps",
               "--python-version", python_version, "--implementation", "cp", "-d", str(cache)]
        for tag in PLATFORM_TAGS[platform]:
            cmd += ["--platform", tag]
        cmd.append(f"{name}=={version}")
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            raise SystemExit(f"could not download {name}=={version} for {platform} {abi}:\n{out.stderr}")
        wheels.append(_find_wheel(cache, name, version, abi, platform))
    return wheels


def _find_wheel(cache: Path, name: str, version: str, abi: str, platform: str) -> Path:
    stem = name.replace("-", "_")
    arch = {"linux-x64": "x86_64", "windows-x64": "amd64", "macos-arm64": "arm64", "macos-x64": "x86_64"}[platform]
    os_part = {"linux-x64": "manylinux", "windows-x64": "win", "macos-arm64": "macosx", "macos-x64": "macosx"}[platform]
    candidates = []
    for wheel in cache.glob(f"{stem}-{version}-*.whl"):
        tags = wheel.name[:-4].split("-")
        py_tag, _abi_tag, plat_tag = tags[-3], tags[-2], tags[-1]
        if (abi in py_tag or "abi3" in wheel.name) and os_part in plat_tag and plat_tag.endswith(arch):
            candidates.append(wheel)
    if not candidates:
        raise SystemExit(f"no {name} {version} wheel for {platform} {abi} in {cache}")
    return sorted(candidates)[-1]


def stage(abi: str, platforms: list[str], cache: Path, build_dir: Path) -> Path:
    staging = build_dir / f"extension-{abi}"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    for item in PACKAGE_FILES:
        src = ROOT / item
        if src.is_dir():
            shutil.copytree(src, staging / item, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        elif src.is_file():
            shutil.copy2(src, staging / item)
    (staging / "wheels").mkdir()
    wheel_names = set()
    for platform in platforms:
        for wheel in download_wheels(abi, platform, cache):
            shutil.copy2(wheel, staging / "wheels" / wheel.name)
            wheel_names.add(wheel.name)
    manifest = (ROOT / "blender_manifest.toml").read_text(encoding="utf-8")
    _python, vmin, vmax = ABIS[abi]
    manifest = re.sub(r'^blender_version_min = .*$', f'blender_version_min = "{vmin}"', manifest, flags=re.M)
    extra = f'blender_version_max = "{vmax}"\n' if vmax else ""
    platform_list = ", ".join(f'"{p}"' for p in platforms)
    manifest = re.sub(r'^platforms = .*$', f"platforms = [{platform_list}]", manifest, flags=re.M)
    wheel_list = ",\n".join(f'  "./wheels/{w}"' for w in sorted(wheel_names))
    manifest = manifest.replace("\n[permissions]", f"{extra}wheels = [\n{wheel_list},\n]\n\n[permissions]", 1)
    (staging / "blender_manifest.toml").write_text(manifest, encoding="utf-8")
    return staging


def build(abis: list[str], platforms: list[str], output_dir: Path, build_dir: Path) -> list[Path]:
    script = blender_ext_script()
    cache = build_dir / "wheel-cache"
    built = []
    output_dir.mkdir(parents=True, exist_ok=True)
    for abi in abis:
        staging = stage(abi, platforms, cache, build_dir)
        abi_out = build_dir / f"zips-{abi}"
        if abi_out.exists():
            shutil.rmtree(abi_out)
        abi_out.mkdir()
        cmd = [sys.executable, str(script), "build", "--source-dir", str(staging), "--output-dir", str(abi_out),
               "--split-platforms"]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            raise SystemExit(f"blender_ext.py build failed:\n{out.stdout}\n{out.stderr}")
        for zip_path in sorted(abi_out.glob("*.zip")):
            target = output_dir / zip_path.name.replace(".zip", f"-{abi}.zip")
            shutil.move(str(zip_path), target)
            built.append(target)
            print(f"built {target} ({target.stat().st_size / 1e6:.1f} MB)")
    return built


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output-dir", type=Path, default=ROOT / "dist")
    parser.add_argument("--build-dir", type=Path, default=ROOT / "build")
    parser.add_argument("--platforms", default=",".join(PLATFORM_TAGS), help="comma-separated: " + ", ".join(PLATFORM_TAGS))
    parser.add_argument("--abis", default=",".join(ABIS), help="comma-separated: " + ", ".join(ABIS))
    args = parser.parse_args(argv)
    platforms = [p for p in args.platforms.split(",") if p]
    abis = [a for a in args.abis.split(",") if a]
    for p in platforms:
        if p not in PLATFORM_TAGS:
            parser.error(f"unknown platform {p}")
    for a in abis:
        if a not in ABIS:
            parser.error(f"unknown ABI {a}")
    build(abis, platforms, args.output_dir, args.build_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
