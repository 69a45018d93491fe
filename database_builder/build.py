"""Build a pose database from the command line (the add-on's "Build Pose Database" operator runs the same builder).

    .venv/bin/python -m database_builder.build                       # the default database
    .venv/bin/python -m database_builder.build --clips 'data/mocap/cmu_mb/*.bvh' --exclude '09_*' --out bench.stpdb
    .venv/bin/python -m database_builder.build --add-poses result.json --players 1 --out bench.stpdb
    .venv/bin/python -m database_builder.build --from .cache/databases/default.stpdb --exclude '05_*' --out no05.stpdb
    .venv/bin/python -m database_builder.build --scheduler tcp://HOST:8786     # clips as Dask tasks on a cluster

Resumable: an interrupted build (Ctrl-C) keeps the finished clips and
continues from there; an up-to-date database is left alone. Progress and ETA
go to stderr. See ``addon/core/database/build_plan.py`` (what is rendered) and
``addon/blender/database_build.py`` (the rendering).
"""
from __future__ import annotations

import argparse
import fnmatch
import glob
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before the engine imports bpy

from addon.core.database.build_plan import BUILDS, DEFAULT_CLIPS, BuildConfig  # noqa: E402
from addon.core.database.format import DEFAULT_DATABASE  # noqa: E402
from addon.core.errors import SpacetimeError  # noqa: E402
from addon.core.progress import TextProgress  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clips", nargs="*", default=None, help="BVH files (default: every shipped clip)")
    parser.add_argument("--exclude", nargs="*", default=[], help="clip names to leave out (held-out subjects), e.g. 09_* 02_01")
    parser.add_argument("--fps", type=float, default=25.0, choices=[25.0, 30.0, 50.0])
    parser.add_argument("--azimuths", type=int, default=BuildConfig.azimuths, help="views around the player")
    parser.add_argument("--elevations", default=",".join(f"{e:g}" for e in BuildConfig.elevations),
                        help="view elevations in degrees, comma-separated")
    parser.add_argument("--binding", choices=["skeleton", "template"], default=BuildConfig.binding,
                        help="skeleton: each clip's own proportions (default); template: the template's")
    parser.add_argument("--no-mirror", action="store_true", help="leave out the mirrored motions")
    parser.add_argument("--builds", default=",".join(BuildConfig.builds),
                        help=f"body builds, one per clip in turn (of {', '.join(BUILDS)})")
    parser.add_argument("--prune-mm", type=float, default=BuildConfig.prune_mm,
                        help="leave out poses within this RMS joint distance of a pose kept elsewhere (0: keep all)")
    parser.add_argument("--jobs", type=int, default=None,
                        help="render clips in this many processes on this machine (default: one per core)")
    parser.add_argument("--scheduler", default=None, metavar="local:N|tcp://HOST:PORT",
                        help="instead of --jobs: render clips as Dask tasks, one per clip, on a LocalCluster of N "
                             "worker processes or a Dask scheduler. The chunks come back here (workers need no "
                             "shared file system), but the scheduler and every worker need this checkout importable "
                             "as `addon` (clips relative to it, the same template), the workers one thread each: "
                             "PYTHONPATH=CHECKOUT dask scheduler; PYTHONPATH=CHECKOUT dask worker tcp://HOST:PORT "
                             "--nthreads 1. Needs dask[distributed]")
    parser.add_argument("--out", type=Path, default=None, help="default: .cache/databases/default.stpdb")
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--force", action="store_true", help="rebuild even when up to date")
    parser.add_argument("--add-poses", type=Path, metavar="RESULT_JSON",
                        help="instead of building: add the fitted players of a result.json to the database --out")
    parser.add_argument("--players", default=None, help="with --add-poses: comma-separated player ids (default: all)")
    parser.add_argument("--from", dest="source", type=Path, metavar="DATABASE",
                        help="instead of rendering: a copy of DATABASE without the --exclude clips (and the Daz clips "
                             "on a held-out subject's proportions), in seconds; for held-out evaluations")
    args = parser.parse_args(argv)
    if args.source:
        from addon.core.database.assemble import hold_out

        if not args.exclude or not args.out:
            print("error: --from needs --exclude (the clips to hold out) and --out", file=sys.stderr)
            return 2
        try:
            hold_out(args.source, args.exclude, args.out, log=lambda line: print(line, file=sys.stderr))
        except SpacetimeError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return 0
    if args.scheduler is not None and (args.jobs or 1) > 1:
        print(f"error: --scheduler and --jobs {args.jobs} are exclusive: a cluster's workers are its processes",
              file=sys.stderr)
        return 2
    jobs = 1 if args.scheduler is not None else (args.jobs if args.jobs is not None else os.cpu_count() or 1)
    # bpy is imported here, not with the module: a LocalCluster's worker processes (--scheduler local:N) import the
    # main module again as they start, and must not start Blender there
    from addon.blender.database_build import append_result, build_database

    if args.add_poses:
        out = args.out or DEFAULT_DATABASE
        try:
            append_result(out, args.add_poses, args.players.split(",") if args.players else None,
                          progress=TextProgress(f"adding to {out.name}"), log=lambda line: print(line, file=sys.stderr))
        except SpacetimeError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return 0
    clips = args.clips or DEFAULT_CLIPS
    expanded = []
    for c in clips:
        expanded += sorted(glob.glob(c)) if any(ch in c for ch in "*?[") else [c]
    expanded = [c for c in expanded if not any(fnmatch.fnmatch(Path(c).stem, pat) for pat in args.exclude)]
    if not expanded:
        print("error: no clips to build from", file=sys.stderr)
        return 2
    config = BuildConfig(clips=expanded, fps=args.fps, azimuths=args.azimuths,
                         elevations=tuple(float(e) for e in args.elevations.split(",")), binding=args.binding,
                         mirror=not args.no_mirror, builds=tuple(b for b in args.builds.split(",") if b),
                         prune_mm=args.prune_mm)
    out = args.out or DEFAULT_DATABASE
    try:
        build_database(config, out, args.work, args.force, progress=TextProgress(f"building {out.name}"),
                       log=lambda line: print(line, file=sys.stderr), jobs=jobs, scheduler=args.scheduler)
    except SpacetimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted: finished clips are kept, run again to continue", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
