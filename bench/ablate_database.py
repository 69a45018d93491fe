"""Database ablations on the development set: each choice of the builder on and off, stage by stage.

    .venv/bin/python -m bench.ablate_database [--variants default,template,views24,...] [--out bench/out/ablation]

Every variant is a full database without the held-out clips (``bench.run.HELD_OUT``), built like the default
one but for the one setting named; the development set (``bench.devset``) is fitted with each. Writes
``<out>/database_ablation.md`` and ``.json``; databases are cached under ``<out>`` and rebuilt only when their
settings change. A variant takes about ten minutes to build on two cores.
"""
from __future__ import annotations

import argparse
import fnmatch
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.devset import DEV_CAPTURES, available, coverage_floor, run_dev  # noqa: E402
from bench.run import HELD_OUT  # noqa: E402

# name -> BuildConfig overrides (the default is the shipped configuration)
VARIANTS = {
    "default": {},
    "prune30": {"prune_mm": 30.0},
    "template": {"binding": "template"},  # the motion retargeted onto the template's proportions (builder v3)
    "views24": {"azimuths": 12},  # 12 azimuths x 2 elevations, as before
    "no_mirror": {"mirror": False},
    "one_build": {"builds": ("average",)},
}


def build(name: str, out: Path, jobs: int):
    from addon.blender.database_build import build_database
    from addon.core.database.build_plan import DEFAULT_CLIPS, BuildConfig
    from addon.core.progress import TextProgress

    clips = [c for c in DEFAULT_CLIPS if not any(fnmatch.fnmatch(Path(c).stem, pat) for pat in HELD_OUT)]
    config = BuildConfig(clips=clips, **VARIANTS[name])
    started = time.perf_counter()
    db = build_database(config, out / f"{name}.stpdb", progress=TextProgress(f"database {name}"),
                        log=lambda line: print(line, file=sys.stderr), jobs=jobs)
    return db, time.perf_counter() - started


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "ablation")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    captures = available(DEV_CAPTURES)
    if not captures:
        print("error: the development set (../shared/samples) is missing", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    rows = {}
    json_path = args.out / "database_ablation.json"
    if json_path.is_file():
        rows = json.loads(json_path.read_text())
    for name in args.variants.split(","):
        db, seconds = build(name, args.out, args.jobs)
        results = run_dev(db, captures, floors=False, log=lambda line: print(f"{name}: {line}", file=sys.stderr))
        from addon.core.results.joints import read_joints
        import numpy as np

        floors = {}
        for path in captures:
            truth = np.concatenate([t.positions for t in read_joints(path / "gt.json").players.values()])
            floors[path.name] = coverage_floor(db, truth)
        rows[name] = {"entries": db.n_entries, "poses": db.n_poses, "views": db.n_views,
                      "build_s": round(seconds, 1), "settings": VARIANTS[name],
                      "captures": {k: {s: round(v["scores"][s]["rr_mpjpe_mm"], 1) for s in v["scores"]}
                                   | {"floor_subject_mm": round(floors[k][1], 1)} for k, v in results.items()}}
        json_path.write_text(json.dumps(rows, indent=1))
    lines = ["# Database ablation on the development set", "",
             "Pelvis-relative MPJPE (mm) per capture: single-frame lookup / initial / consistent / final; "
             "coverage floor with the subject's lengths. `.venv/bin/python -m bench.ablate_database`.", "",
             "| variant | entries | build s | " + " | ".join(c.name for c in captures) + " | mean final |",
             "|" + "---|" * (4 + len(captures))]
    for name, row in rows.items():
        cells = []
        finals = []
        for c in captures:
            r = row["captures"].get(c.name, {})
            cells.append(" / ".join(f"{r.get(s, float('nan')):.0f}" for s in ("single_frame", "initial", "consistent", "final"))
                         + f" (floor {r.get('floor_subject_mm', float('nan')):.0f})")
            finals.append(r.get("final", float("nan")))
        lines.append(f"| {name} | {row['entries']} | {row['build_s']:.0f} | " + " | ".join(cells)
                     + f" | {sum(finals) / len(finals):.1f} |")
    (args.out / "database_ablation.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
