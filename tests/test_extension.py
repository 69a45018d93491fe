"""The extension zip builds with Blender's builder, installs into bpy, runs, and uninstalls."""
import json
import subprocess
import sys
import zipfile
from pathlib import Path

from conftest import ROOT

INSTALL_SCRIPT = r'''
import json, os, sys
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
zip_path, capture = sys.argv[1], sys.argv[2]
report = {}
report["install"] = list(bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True))
report["enabled"] = "bl_ext.user_default.spacetime_pose" in [a.module for a in bpy.context.preferences.addons]
report["import"] = list(bpy.ops.spacetime.import_capture(directory=capture))
report["cameras"] = sorted(o.data.spacetime.capture_name for o in bpy.data.objects if o.type == "CAMERA")
site = os.path.join(os.environ["BLENDER_USER_RESOURCES"], "extensions", ".local", "lib",
                    "python%d.%d" % sys.version_info[:2], "site-packages")
report["wheels_installed"] = sorted(n for n in os.listdir(site) if n in ("scipy", "cv2")) if os.path.isdir(site) else []
import importlib
pkg = "bl_ext.user_default.spacetime_pose"
database = importlib.import_module(pkg + ".addon.core.database.format")
demo = importlib.import_module(pkg + ".addon.demo")  # the demo and its synthesiser ship inside the package
plan = importlib.import_module(pkg + ".addon.core.database.build_plan")
installed = os.path.dirname(importlib.import_module(pkg).__file__)
report["demo_clips"] = [os.path.isfile(os.path.join(installed, c)) for c in ("data/mocap/cmu_mb/02_01.bvh", "data/mocap/cmu_mb/07_04.bvh")]
report["default_clips"] = len(plan.DEFAULT_CLIPS)
db = str(database.DEFAULT_DATABASE)
report["database_outside_extension"] = not db.startswith(installed)
os.makedirs(db, exist_ok=True)
with open(os.path.join(db, "header.json"), "w") as f:
    f.write("{}")  # stands for a database that took minutes to build
repos = [r.module for r in bpy.context.preferences.extensions.repos]
report["uninstall"] = list(bpy.ops.extensions.package_uninstall(repo_index=repos.index("user_default"), pkg_id="spacetime_pose"))
report["still_registered"] = hasattr(bpy.types.Scene, "spacetime")
report["database_kept"] = os.path.isfile(os.path.join(db, "header.json"))
print("REPORT " + json.dumps(report))
'''


def test_extension_builds_installs_runs_and_uninstalls(tmp_path, sample_path):
    out = subprocess.run([sys.executable, str(ROOT / "packaging" / "build_extension.py"), "--platforms", "linux-x64",
                          "--abis", "cp311", "--output-dir", str(tmp_path / "dist"), "--build-dir", str(tmp_path / "build")],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    (zip_path,) = (tmp_path / "dist").glob("spacetime_pose-*-linux_x64-cp311.zip")
    with zipfile.ZipFile(zip_path) as z:
        names = z.namelist()
        manifest = z.read("blender_manifest.toml").decode()
    assert "__init__.py" in names and "addon/core/capture/camera.py" in names
    assert not any(n.startswith(("tests/", "database_builder/", "packaging/")) for n in names)
    assert any(n.startswith("wheels/scipy-") for n in names) and any(n.startswith("wheels/opencv_python_headless-") for n in names)
    assert not any("numpy" in n for n in names)  # Blender has numpy
    assert 'blender_version_max = "5.1.0"' in manifest

    script = tmp_path / "install.py"
    script.write_text(INSTALL_SCRIPT)
    env = {"BLENDER_USER_RESOURCES": str(tmp_path / "user"), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path),
           "XDG_DATA_HOME": str(tmp_path / "data")}
    run = subprocess.run([sys.executable, str(script), str(zip_path), str(sample_path)], capture_output=True, text=True,
                         timeout=300, env=env, cwd=tmp_path)
    line = next((l for l in run.stdout.splitlines() if l.startswith("REPORT ")), None)
    assert line, run.stdout + run.stderr
    report = json.loads(line[len("REPORT "):])
    assert report["install"] == ["FINISHED"] and report["enabled"]
    assert report["import"] == ["FINISHED"] and report["cameras"] == ["cam_centre", "cam_left", "cam_right"]
    assert report["wheels_installed"] == ["cv2", "scipy"]
    assert report["uninstall"] == ["FINISHED"] and not report["still_registered"]
    assert report["demo_clips"] == [True, True] and report["default_clips"] >= 90
    assert report["database_outside_extension"] and report["database_kept"], "uninstalling must keep the database"
