"""Fix identities in a capture's masks: give one player's pixels another id (reassign, or merge two tracks).

The masks that change are copied first to ``<capture>/.history/relabel-<n>/<camera>/<frame>.png`` (with the
capture.json before), so every edit can be undone by copying them back. capture.json's player list follows: an id
that no mask holds any more leaves it, a new one joins it.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from .. import atomic
from .format import MAX_PLAYER_ID, UNKNOWN_LABEL, Capture, Player
from ..errors import SpacetimeError


def relabel(capture: Capture, source: int, target: int, frames=None, cameras=None, progress=None) -> dict:
    """Pixels labelled ``source`` become ``target`` in the chosen frames and cameras (default: all).

    Returns {"changed": number of mask files rewritten, "players": the ids whose silhouettes changed,
    "backup": the history folder, "removed": True when ``source`` no longer appears anywhere}.
    """
    # unknown foreground (255 in an 8-bit mask, 65535 in a 16-bit one) as a source: merged silhouettes, or a player
    # the tracker could not name, given to a player by hand
    # (255 stays a player's id in a capture whose 16-bit masks have a player 255)
    known = {p.id for p in capture.players}
    unknown = isinstance(source, (int, np.integer)) and (source == UNKNOWN_LABEL or (source == 255 and 255 not in known))
    if unknown:
        source = UNKNOWN_LABEL
    for name, value in (("--from", source), ("--to", target)):
        if unknown and name == "--from":
            continue
        if not isinstance(value, (int, np.integer)) or not 1 <= value <= MAX_PLAYER_ID:
            raise SpacetimeError(f"{name} must be a player id from 1 to {MAX_PLAYER_ID}"
                                 + (" (or 255, unknown foreground)" if name == "--from" else "") + f", not {value!r}")
    if source == target or (unknown and target == 255):
        raise SpacetimeError(f"--from and --to are both {target}: nothing to change")
    if not unknown and source not in known:
        raise SpacetimeError(f"player {source} is not in {capture.root / 'capture.json'} (players: "
                             f"{', '.join(map(str, sorted(known))) or 'none'})")
    frames = list(capture.frames) if frames is None else list(frames)
    outside = [f for f in frames if f not in capture.frames]
    if outside:
        raise SpacetimeError(f"frame {outside[0]} is outside the capture's {capture.frame_start}-{capture.frame_end}")
    names = capture.camera_names if cameras is None else list(cameras)
    strangers = [c for c in names if c not in capture.camera_names]
    if strangers:
        raise SpacetimeError(f"camera {strangers[0]!r} is not in the capture (it has {', '.join(capture.camera_names)})")
    history = capture.root / ".history"
    n = 1
    while (history / f"relabel-{n}").exists():
        n += 1
    backup = history / f"relabel-{n}"
    changed = 0
    total = len(frames) * len(names)
    for c, cam in enumerate(names):
        for i, frame in enumerate(frames):
            labels = capture.read_mask(cam, frame)
            hit = labels == source
            if hit.any():
                path = capture.mask_path(cam, frame)
                (backup / cam).mkdir(parents=True, exist_ok=True)
                shutil.copy2(path, backup / cam / path.name)
                labels[hit] = target
                capture.write_mask(cam, frame, labels)
                changed += 1
            if progress:
                progress(c * len(frames) + i + 1, total)
    what = "unknown foreground (255)" if unknown else f"player {source}"
    if not changed:
        raise SpacetimeError(f"{what} has no pixels in the chosen frames and cameras: nothing changed")
    if unknown:  # no player leaves: unknown foreground is not one
        players = list(capture.players)
        if target not in {p.id for p in players}:
            players.append(Player(target, f"player_{target}"))
        _write_players(capture, players, backup)
        return {"changed": changed, "players": [target], "backup": backup, "removed": False}
    # every pixel of ``source`` in the chosen frames and cameras changed: only the others can still hold it
    chosen = set(frames)
    remains = any((capture.read_mask(cam, f) == source).any() for cam in capture.camera_names for f in capture.frames
                  if cam not in names or f not in chosen)
    players = [p for p in capture.players if p.id != source or remains]
    if target not in {p.id for p in players}:
        players.append(Player(target, f"player_{target}"))
    _write_players(capture, players, backup)
    return {"changed": changed, "players": sorted({source, target}), "backup": backup, "removed": not remains}


def _write_players(capture: Capture, players: list, backup: Path) -> None:
    shutil.copy2(capture.root / "capture.json", backup / "capture.json")
    capture.players = sorted(players, key=lambda p: p.id)
    data = capture.to_dict()
    Capture.from_dict(capture.root, json.loads(json.dumps(data)))  # must read back
    atomic.write_json(capture.root / "capture.json", data)


def replace_players(result_path: Path, fitted, removed: list[int] = ()):
    """Put the players of ``fitted`` (a JointsFile) into the result at ``result_path``, keeping its other players;
    players in ``removed`` leave it. The result before is kept as <name>.before-relabel-<n>.json."""
    from ..results.joints import JointsFile, read_joints, write_joints

    result_path = Path(result_path)
    if result_path.is_file():
        old = read_joints(result_path)
        n = 1
        while (backup := result_path.with_name(f"{result_path.stem}.before-relabel-{n}.json")).exists():
            n += 1
        shutil.copy2(result_path, backup)
        players = {k: v for k, v in old.players.items() if int(k) not in set(removed)}
        extra = dict(old.extra)
        extra.pop("stages", None)  # per-stage copies of the replaced players would be stale
    else:
        players, extra = {}, dict(fitted.extra)
    players.update(fitted.players)
    write_joints(result_path, JointsFile(dict(sorted(players.items(), key=lambda kv: int(kv[0]))), extra=extra))
    return result_path
