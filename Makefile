# Space-Time Pose. A fresh machine needs two commands: `make demo` and `make test`.
VENV := .venv
PYTHON := $(VENV)/bin/python
# bpy writes its user configuration here instead of ~/.config/blender.
export BLENDER_USER_RESOURCES ?= $(CURDIR)/.cache/blender-user

.PHONY: setup test demo extension database bench-database bench bench-quick clean

$(VENV)/.ready: requirements.txt packaging/setup.sh
	bash packaging/setup.sh

setup: $(VENV)/.ready

test: $(VENV)/.ready
	$(PYTHON) -m pytest

demo: $(VENV)/.ready
	$(PYTHON) -m addon.cli demo --out demo

# The default pose database (every shipped clip, 24 views) into .cache/databases/; resumable, and a no-op when up to date.
database: $(VENV)/.ready
	$(PYTHON) -m database_builder.build

# Silhouettes per second through Blender on this machine.
bench-database: $(VENV)/.ready
	$(PYTHON) database_builder/bench_render.py

# The benchmark (bench/out/report.md): held-out motion, every stage scored and timed.
bench: $(VENV)/.ready
	$(PYTHON) -m bench.run

bench-quick: $(VENV)/.ready
	$(PYTHON) -m bench.run --quick

# Installable zips for Blender 4.2-5.0 (cp311) and 5.1+ (cp313), one per platform, in dist/.
extension: $(VENV)/.ready
	$(PYTHON) packaging/build_extension.py --output-dir dist

clean:
	rm -rf build dist demo .pytest_cache bench/out
