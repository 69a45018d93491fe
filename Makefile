# Space-Time Pose. A fresh machine needs two commands: `make demo` and `make test`.
VENV := .venv
PYTHON := $(VENV)/bin/python
# bpy writes its user configuration here instead of ~/.config/blender.
export BLENDER_USER_RESOURCES ?= $(CURDIR)/.cache/blender-user

.PHONY: setup test test-bpy5 demo extension database bench-database bench bench-quick bench-heldout bench-stability bench-energy-bias bench-prepare bench-framerate bench-speed bench-lab bench-billboards bench-real readme-picture person-segmenter clean

$(VENV)/.ready: requirements.txt packaging/setup.sh
	bash packaging/setup.sh

setup: $(VENV)/.ready

# the person segmenter is optional for users, but its tests run on the real MediaPipe
test: $(VENV)/.ready person-segmenter
	$(PYTHON) -m pytest

# The same tests on bpy 5.0 (Blender 5.0), in a second venv; CI runs both.
.venv-bpy5/.ready: requirements-bpy5.txt $(VENV)/.ready
	[ -x .venv-bpy5/bin/python ] || python3.11 -m venv .venv-bpy5
	.venv-bpy5/bin/python -m pip install -q -r requirements-bpy5.txt
	touch .venv-bpy5/.ready

test-bpy5: .venv-bpy5/.ready
	.venv-bpy5/bin/python -m pytest --ignore=tests/test_chunked.py  # chunked runs never touch bpy: once is enough

demo: $(VENV)/.ready
	$(PYTHON) -m addon.cli demo --out demo

# The default pose database (every shipped clip, 24 views) into .cache/databases/; resumable, and a no-op when up to date.
database: $(VENV)/.ready
	$(PYTHON) -m database_builder.build

# Where a database build's time goes on this machine: per-frame phases, the plan, a projection of the default build.
bench-database: $(VENV)/.ready
	$(PYTHON) database_builder/bench_render.py

# The benchmark (bench/out/report.md): held-out motion, every stage scored and timed.
bench: $(VENV)/.ready
	$(PYTHON) -m bench.run

bench-quick: $(VENV)/.ready
	$(PYTHON) -m bench.run --quick

# Leave-one-subject-out (bench/out/heldout.md): 8 subjects, 24 captures on unlike bodies, each estimated with a copy of
# the default database without its subject (needs `make database`; about 15 minutes on 2 cores, ~400 MB per copy).
bench-heldout: $(VENV)/.ready
	$(PYTHON) -m bench.heldout

# prepare (footage to masks and identities) on the development set beside a checkout: IoU, players, swaps, speed.
bench-prepare: $(VENV)/.ready
	$(PYTHON) -m bench.bench_prepare ../shared/samples/s0*

# One motion at 23.976-120 fps on a 25 fps database, and seconds per player-frame (bench/out/framerate.md).
bench-framerate: $(VENV)/.ready
	$(PYTHON) -m bench.bench_framerate

# Seconds per player-frame of the whole estimate on one core, by stage, with a profile (bench/out/speed.md): a
# 2-camera broadcast capture of held-out motion against a database of the default's size (issue 23, item 4).
bench-speed: $(VENV)/.ready
	$(PYTHON) -m bench.bench_speed

# A lab-like synthetic capture (portrait, distorted, close cameras, 60 fps) beside a broadcast one of the same clip.
bench-lab: $(VENV)/.ready
	$(PYTHON) -m bench.bench_lab

# How far a 1-px erosion or dilation of the masks moves the fit, on the development set (bench/out/stability.md).
bench-stability: $(VENV)/.ready
	[ -f bench/out/dev_heldout.stpdb/header.json ] || $(PYTHON) -m database_builder.build --from .cache/databases/default.stpdb --exclude '02_*' '09_*' --out bench/out/dev_heldout.stpdb
	$(PYTHON) -m bench.bench_stability --database bench/out/dev_heldout.stpdb

# The held-out suite's fits beside the optimisation run from the truth: what eq. 4 itself costs against what the
# search loses (bench/out/energy_bias.md; needs `make database`, reuses bench-heldout's databases and captures).
bench-energy-bias: $(VENV)/.ready
	$(PYTHON) -m bench.energy_bias

# Articulated billboards against one flat card in a held-out camera, 10 seeds of varied bodies (bench/out/billboards.md).
bench-billboards: $(VENV)/.ready
	$(PYTHON) -m bench.bench_billboards

# The real lab recording end to end as a user runs it (needs `make database`): players, unknown share, seconds,
# the fitted joints on the person's silhouette per camera (bench/out/real.md).
bench-real: $(VENV)/.ready person-segmenter
	$(PYTHON) -m bench.bench_real

# docs/retarget.png, the README's picture: the real recording's fit retargeted onto a Rigify character (needs `make database`).
readme-picture: $(VENV)/.ready person-segmenter
	$(PYTHON) -m bench.readme_picture

# The optional person segmenter (prepare --segmenter person): MediaPipe 0.10.14, whose wheel carries BlazePose's models,
# without its declared opencv-contrib-python (it would overwrite the venv's cv2), jax, matplotlib or sounddevice,
# which the pose solution never imports; a no-op once installed.
MEDIAPIPE := mediapipe==0.10.14 absl-py 'attrs>=19.1.0' 'flatbuffers>=2.0' 'protobuf>=4.25.3,<5'
person-segmenter: $(VENV)/.ready
	$(PYTHON) -c "import mediapipe.python.solutions.pose" 2>/dev/null || $(PYTHON) -m pip install -q --no-deps $(MEDIAPIPE)
	$(PYTHON) -c "import cv2, mediapipe.python.solutions.pose as p; p.Pose(enable_segmentation=True).close(); print('person segmenter: mediapipe', __import__('mediapipe').__version__, 'with cv2', cv2.__version__)"

# Installable zips for Blender 4.2-5.0 (cp311) and 5.1+ (cp313), one per platform, in dist/.
extension: $(VENV)/.ready
	$(PYTHON) packaging/build_extension.py --output-dir dist

clean:
	rm -rf build dist demo .pytest_cache bench/out .venv-bpy5
