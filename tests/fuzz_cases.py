"""Generated hostile inputs for the command line: captures, calibrations, masks, databases, results and arguments.

Each case is a sandbox folder holding its own copy of what it damages, and the command to run on it. The contract
every case is held to (tests/test_fuzz.py): exit 0 with a plausible output, or exit 2 with one line that names the
file and the problem; never a traceback, never a hang, and no file touched outside the command's output.
"""
from __future__ import annotations

import copy
import json
import shutil
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Values a JSON field should never be trusted to hold. NaN and Infinity are what Python's json writes for floats.
HOSTILE = [None, True, "1", "abc", "", -1, 0, 0.5, 1e300, -1e300, 10 ** 30, 10 ** 9, [], {}, [1, 2, 3],
           float("nan"), float("inf")]


@dataclass
class Case:
    name: str
    argv: list[str]
    cwd: str
    mentions: list[str] = field(default_factory=list)  # one of these must appear in a one-line error
    outputs: list[str] = field(default_factory=list)  # paths the command may create or change
    expect: str = "any"  # "any": exit 0 or 2; "error": exit 2; "ok": exit 0
    result: str | None = None  # a joints file that must be readable when the command succeeds
    memory_limit: bool = True
    warns: list[str] = field(default_factory=list)  # on exit 0, a "warning:" line must name one of these

    def to_dict(self, root: Path, index: int) -> dict:
        return {"argv": self.argv, "cwd": self.cwd, "memory_limit": self.memory_limit,
                "stdout": str(root / f"{index:04d}.out"), "stderr": str(root / f"{index:04d}.err")}


class Sandbox:
    """Case folders under one root, with copies of the base capture, result and database."""

    def __init__(self, root: Path, capture: Path, result: Path, database: Path, gt: Path):
        self.root, self.capture, self.result, self.database, self.gt = root, capture, result, database, gt
        self.n = 0

    def folder(self) -> Path:
        self.n += 1
        path = self.root / f"case{self.n:04d}"
        path.mkdir(parents=True)
        return path

    def copy_capture(self, folder: Path) -> Path:
        dst = folder / "capture"
        shutil.copytree(self.capture, dst)
        return dst

    def copy_database(self, folder: Path) -> Path:
        dst = folder / "db.stpdb"
        shutil.copytree(self.database, dst)
        return dst


def _write_json(path: Path, data) -> None:
    path.write_text(json.dumps(data))


LITERAL = "@literal@"
TOO_LARGE_FOR_A_FLOAT = "1" + "0" * 400  # valid JSON, an integer no float holds


def _write_json_literal(path: Path, data, literal: str) -> None:
    """``data`` as JSON with the string LITERAL replaced by ``literal`` as it stands: numbers json.dumps never
    writes (an integer of 400 digits, 1e400)."""
    path.write_text(json.dumps(data).replace(json.dumps(LITERAL), literal))


def _turned(camera: dict, degrees: float) -> None:
    """Tilt a capture.json camera about its own x axis (its line of sight moves up), keeping its position."""
    a = np.radians(degrees)
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    R = np.asarray(camera["R"])
    centre = -R.T @ np.asarray(camera["t"])
    camera["R"] = (tilt @ R).tolist()
    camera["t"] = (-(tilt @ R) @ centre).tolist()


def _png(width: int, height: int, bit_depth: int, colour_type: int, rows: bytes) -> bytes:
    """A PNG written by hand, so that bit depths OpenCV would never write (1, 2, 4 bits) can be made."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b"")


def _low_bit_png(width: int, height: int, bits: int) -> bytes:
    row_bytes = (width * bits + 7) // 8
    rows = b"".join(b"\x00" + bytes([0x55] * row_bytes) for _ in range(height))  # every pixel label 1 (or 0b01..)
    return _png(width, height, bits, 0, rows)


def _mask_variants(width: int, height: int) -> dict[str, bytes | None]:
    import cv2

    def enc(img):
        return cv2.imencode(".png", img)[1].tobytes()

    label = np.zeros((height, width), np.uint8)
    label[height // 3: height // 2, width // 2: width // 2 + 20] = 1
    return {
        "empty_file": b"",
        "garbage": bytes(range(256)) * 10,
        "truncated_png": enc(label)[:60],
        "rgb": enc(np.dstack([label] * 3)),
        "rgba": enc(np.dstack([label] * 4)),
        "one_bit": _low_bit_png(width, height, 1),
        "four_bit": _low_bit_png(width, height, 4),
        "two_bit": _low_bit_png(width, height, 2),
        "wrong_size": enc(label[: height // 2]),
        "sixteen_bit_huge_ids": enc(np.full((height, width), 40000, np.uint16)),
        "float_tiff_named_png": cv2.imencode(".tiff", label.astype(np.float32))[1].tobytes(),
        "jpeg_named_png": cv2.imencode(".jpg", label)[1].tobytes(),
        "header_claims_huge": _png(100000, 100000, 8, 0, b"\x00" * 100),  # OpenCV would assert on its pixel limit
        "a_folder": None,
    }


def capture_cases(box: Sandbox) -> list[Case]:
    cases = []
    meta = json.loads((box.capture / "capture.json").read_text())
    first = meta["frame_start"]
    cam0 = meta["cameras"][0]

    def capture_with(mutate, command="check") -> Case:
        folder = box.folder()
        cap = box.copy_capture(folder)
        data = copy.deepcopy(meta)
        mutate(data, cap)
        if data:  # an emptied dict: the mutation wrote capture.json itself
            _write_json(cap / "capture.json", data)
        if command == "check":
            argv = ["check", str(cap), "--deep"]
            outputs = []
        else:
            argv = ["estimate", str(cap), "--out", str(folder / "result.json"), "--database", str(box.database),
                    "--stages", "initial"]
            outputs = [str(folder / "result.json")]
        return Case(f"capture/{command}", argv, str(folder), mentions=[str(cap), "camera", "player", "mask", "frame"],
                    outputs=outputs, result=outputs[0] if outputs else None)

    for key in ("fps", "frame_start", "frame_end", "cameras", "players", "format", "units", "up_axis"):
        for value in HOSTILE:
            def mutate(d, _cap, key=key, value=value):
                d[key] = value
            case = capture_with(mutate)
            case.name = f"capture.{key}={value!r}"
            cases.append(case)
    for key in ("name", "width", "height", "K", "R", "t", "dist"):
        for value in HOSTILE:
            def mutate(d, _cap, key=key, value=value):
                d["cameras"][0][key] = value
            case = capture_with(mutate)
            case.name = f"camera.{key}={value!r}"
            cases.append(case)
    K = cam0["K"]
    specials = {
        "K_strings": lambda d, c: d["cameras"][0].update(K=[[str(v) for v in row] for row in K]),
        "K_huge_focal": lambda d, c: d["cameras"][0].update(K=[[1e300, 0, 960], [0, 1e300, 540], [0, 0, 1]]),
        "K_tiny_focal": lambda d, c: d["cameras"][0].update(K=[[1e-300, 0, 960], [0, 1e-300, 540], [0, 0, 1]]),
        "t_1e10": lambda d, c: d["cameras"][0].update(t=[1e10, 1e10, 1e10]),
        "t_1e300": lambda d, c: d["cameras"][0].update(t=[1e300, 0, 0]),
        "looks_away": lambda d, c: d["cameras"][0].update(R=(-np.asarray(d["cameras"][0]["R"])).tolist()),
        "looks_up": lambda d, c: d["cameras"][0].update(R=[[1, 0, 0], [0, -1, 0], [0, 0, -1]], t=[0, 0, 0]),
        "k1_1e300": lambda d, c: d["cameras"][0].update(dist=[1e300, 0, 0, 0, 0]),
        "k1_minus_5": lambda d, c: d["cameras"][0].update(dist=[-5, 0, 0, 0, 0]),
        "width_1e9": lambda d, c: d["cameras"][0].update(width=10 ** 9),
        "name_traversal": lambda d, c: d["cameras"][0].update(name="../../escaped"),
        "name_unicode": lambda d, c: (d["cameras"][0].update(name="kamera_ü"), shutil.move(c / "masks" / cam0["name"], c / "masks" / "kamera_ü")),
        "name_too_long": lambda d, c: d["cameras"][0].update(name="x" * 300),
        "name_nul": lambda d, c: d["cameras"][0].update(name="a\x00b"),
        "duplicate_camera": lambda d, c: d["cameras"].append(copy.deepcopy(d["cameras"][0])),
        "one_camera": lambda d, c: d.update(cameras=d["cameras"][:1]),
        "frame_end_1e9": lambda d, c: d.update(frame_end=10 ** 9),
        "frame_start_negative": lambda d, c: d.update(frame_start=-10 ** 12),
        "frames_outside_masks": lambda d, c: d.update(frame_start=d["frame_start"] + 1000, frame_end=d["frame_end"] + 1000),
        "fps_1e300": lambda d, c: d.update(fps=1e300),
        "fps_tiny": lambda d, c: d.update(fps=1e-300),
        "player_absent": lambda d, c: d.update(players=[{"id": 7, "name": "ghost"}]),
        "player_id_0": lambda d, c: d.update(players=[{"id": 0}]),
        "player_id_huge": lambda d, c: d.update(players=[{"id": 10 ** 20}]),
        "player_id_string": lambda d, c: d.update(players=[{"id": "1"}]),
        "players_duplicate": lambda d, c: d.update(players=[{"id": 1}, {"id": 1}]),
        "player_name_traversal": lambda d, c: d.update(players=[{"id": 1, "name": "../../escaped"}]),
        "masks_folder_missing": lambda d, c: shutil.rmtree(c / "masks" / cam0["name"]),
        "masks_folder_is_file": lambda d, c: (shutil.rmtree(c / "masks" / cam0["name"]), (c / "masks" / cam0["name"]).write_text("x")),
        "footage_is_folder": lambda d, c: ((c / "footage").mkdir(exist_ok=True), (c / "footage" / f"{cam0['name']}.mp4").mkdir()),
        "footage_garbage_video": lambda d, c: ((c / "footage").mkdir(exist_ok=True), (c / "footage" / f"{cam0['name']}.mp4").write_bytes(b"not a video" * 100)),
        "not_json": lambda d, c: (d.clear(), (c / "capture.json").write_text("{not json")),
        "binary_json": lambda d, c: (d.clear(), (c / "capture.json").write_bytes(b"\xff\xfe\x00garbage")),
        "empty_json": lambda d, c: (d.clear(), (c / "capture.json").write_text("")),
        "json_array": lambda d, c: (d.clear(), (c / "capture.json").write_text("[]")),
        "deep_nesting": lambda d, c: (d.clear(), (c / "capture.json").write_text("[" * 100000 + "]" * 100000)),
        "capture_json_folder": lambda d, c: (d.clear(), (c / "capture.json").unlink(), (c / "capture.json").mkdir()),
    }
    for name, mutate in specials.items():
        for command in ("check", "estimate"):
            def wrapped(d, c, mutate=mutate):
                mutate(d, c)
            case = capture_with(wrapped, command)
            case.name = f"capture.{name}/{command}"
            cases.append(case)
    # a result no real camera could give: a one-line error on reading the capture
    def scale_focal(d, factor):
        for cam in d["cameras"]:
            cam["K"][0][0] *= factor
            cam["K"][1][1] *= factor

    impossible = {
        "fps_too_large_for_a_float": lambda d, c: (d.update(fps=LITERAL), _write_json_literal(c / "capture.json", d, TOO_LARGE_FOR_A_FLOAT), d.clear()),
        "fps_1e400": lambda d, c: (d.update(fps=LITERAL), _write_json_literal(c / "capture.json", d, "1e400"), d.clear()),
        "t_too_large_for_a_float": lambda d, c: (d["cameras"][0].update(t=[LITERAL, 0, 0]), _write_json_literal(c / "capture.json", d, TOO_LARGE_FOR_A_FLOAT), d.clear()),
        "fy_1": lambda d, c: d["cameras"][0]["K"][1].__setitem__(1, 1.0),
        "fx_x10": lambda d, c: d["cameras"][0]["K"][0].__setitem__(0, 10 * K[0][0]),
        "skew_huge": lambda d, c: d["cameras"][0]["K"][0].__setitem__(1, 10 * K[0][0]),
        "every_focal_x100": lambda d, c: scale_focal(d, 100.0),
        "every_focal_div100": lambda d, c: scale_focal(d, 0.01),
        "p1_1e3": lambda d, c: d["cameras"][0].update(dist=[0, 0, 1e3, 0, 0]),
        "k1_1e3": lambda d, c: d["cameras"][0].update(dist=[1e3, 0, 0, 0, 0]),
        "k3_minus_1e3": lambda d, c: d["cameras"][0].update(dist=[0, 0, 0, 0, -1e3]),
        "R_identity": lambda d, c: d["cameras"][0].update(R=np.eye(3).tolist()),  # the camera under the pitch
    }
    for name, mutate in impossible.items():
        for command in ("check", "estimate"):
            case = capture_with(lambda d, c, mutate=mutate: mutate(d, c), command)
            case.name, case.expect = f"capture.{name}/{command}", "error"
            cases.append(case)
    # cameras each plausible alone that disagree with the others: the estimate names the camera in a warning
    disagreeing = {
        "R_transposed": lambda d, c: d["cameras"][0].update(R=np.asarray(d["cameras"][0]["R"]).T.tolist()),
        "tilted_5_degrees": lambda d, c: _turned(d["cameras"][0], 5.0),
        "principal_point_outside": lambda d, c: d["cameras"][0]["K"][0].__setitem__(2, -float(cam0["width"])),
        "t_near_the_origin": lambda d, c: d["cameras"][0].update(t=[1.0, 2.0, 3.0]),
    }
    for name, mutate in disagreeing.items():
        case = capture_with(lambda d, c, mutate=mutate: mutate(d, c), "estimate")
        case.name, case.warns = f"capture.{name}/estimate", [f"camera {cam0['name']!r}"]
        cases.append(case)
    # footage of another size than its camera, read by the flow evidence of the consistency stage
    import cv2

    def footage_images(cap: Path, h: int, w: int):
        (cap / "footage" / cam0["name"]).mkdir(parents=True)
        for frame in range(first, meta["frame_end"] + 1):
            cv2.imwrite(str(cap / "footage" / cam0["name"] / f"{frame:06d}.png"), np.full((h, w, 3), 90, np.uint8))

    def footage_video(cap: Path, h: int, w: int):
        (cap / "footage").mkdir()
        writer = cv2.VideoWriter(str(cap / "footage" / f"{cam0['name']}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 25, (w, h))
        for _ in range(meta["frame_end"] - first + 1):
            writer.write(np.full((h, w, 3), 90, np.uint8))
        writer.release()

    for name, write in (("images", footage_images), ("video", footage_video)):
        for command in ("check", "estimate"):
            folder = box.folder()
            cap = box.copy_capture(folder)
            write(cap, cam0["height"] // 4, cam0["width"] // 4)
            argv = (["check", str(cap), "--deep"] if command == "check" else
                    ["estimate", str(cap), "--out", str(folder / "result.json"), "--database", str(box.database),
                     "--stages", "initial,consistency", "--evidence", "flow"])
            cases.append(Case(f"footage.{name}_of_another_size/{command}", argv, str(folder),
                              mentions=["footage", cam0["name"]], outputs=[str(folder / "result.json")], expect="error"))
    width, height = cam0["width"], cam0["height"]
    for name, data in _mask_variants(width, height).items():
        for command in ("check", "estimate"):
            folder = box.folder()
            cap = box.copy_capture(folder)
            mask = cap / "masks" / cam0["name"] / f"{first + 2:06d}.png"
            mask.unlink()
            if data is None:
                mask.mkdir()
            else:
                mask.write_bytes(data)
            if command == "check":
                argv, outputs = ["check", str(cap), "--deep"], []
            else:
                argv = ["estimate", str(cap), "--out", str(folder / "result.json"), "--database", str(box.database),
                        "--stages", "initial"]
                outputs = [str(folder / "result.json")]
            cases.append(Case(f"mask.{name}/{command}", argv, str(folder), mentions=[mask.name], outputs=outputs,
                              result=outputs[0] if outputs else None))
    # every label 255 (possibly occluded) in one camera: the player is never seen there
    for command in ("check", "estimate"):
        folder = box.folder()
        cap = box.copy_capture(folder)
        for png in (cap / "masks" / cam0["name"]).iterdir():
            png.write_bytes(cv2.imencode(".png", np.full((height, width), 255, np.uint8))[1].tobytes())
        argv = (["check", str(cap), "--deep"] if command == "check" else
                ["estimate", str(cap), "--out", str(folder / "result.json"), "--database", str(box.database), "--stages", "initial"])
        outputs = [] if command == "check" else [str(folder / "result.json")]
        cases.append(Case(f"mask.all_unknown/{command}", argv, str(folder), mentions=[cam0["name"], "player"],
                          outputs=outputs, result=outputs[0] if outputs else None))
    return cases


def _set(path: list, value):
    def mutate(d):
        target = d
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return mutate


def result_cases(box: Sandbox) -> list[Case]:
    base = json.loads(box.result.read_text())
    pid = next(iter(base["players"]))
    frames = base["players"][pid]["frames"]
    mutations = {
        "format": _set(["format"], "spacetime-joints/2"),
        "joints_missing": lambda d: d.pop("joints"),
        "joints_short": _set(["joints"], base["joints"][:-1]),
        "players_list": _set(["players"], []),
        "players_empty": _set(["players"], {}),
        "player_traversal": lambda d: d["players"].update({"/../../escaped": d["players"].pop(pid)}),
        "player_dotdot": lambda d: d["players"].update({"..": d["players"].pop(pid)}),
        "player_slash": lambda d: d["players"].update({"a/b": d["players"].pop(pid)}),
        "player_long": lambda d: d["players"].update({"p" * 300: d["players"].pop(pid)}),
        "player_nul": lambda d: d["players"].update({"a\x00b": d["players"].pop(pid)}),
        "player_empty_id": lambda d: d["players"].update({"": d["players"].pop(pid)}),
        "frames_gap": _set(["players", pid, "frames"], frames[:-1] + [10 ** 7]),
        "frames_huge": _set(["players", pid, "frames"], frames[:-1] + [10 ** 18]),
        "frames_overflow": _set(["players", pid, "frames"], frames[:-1] + [10 ** 30]),
        "frames_negative": _set(["players", pid, "frames"], [f - 10 ** 6 for f in frames]),
        "frames_float": _set(["players", pid, "frames"], [f + 0.5 for f in frames]),
        "frames_strings": _set(["players", pid, "frames"], [str(f) for f in frames]),
        "frames_unsorted": _set(["players", pid, "frames"], frames[::-1]),
        "frames_none": _set(["players", pid, "frames"], None),
        "positions_nan": lambda d: d["players"][pid]["positions"][0][0].__setitem__(0, float("nan")),
        "positions_huge": lambda d: d["players"][pid]["positions"][0][0].__setitem__(0, 1e300),
        "positions_1e6": lambda d: d["players"][pid].update(positions=(np.asarray(d["players"][pid]["positions"]) * 1e6).tolist()),
        "positions_short": lambda d: d["players"][pid].update(positions=d["players"][pid]["positions"][:-1]),
        "positions_strings": lambda d: d["players"][pid]["positions"][0][0].__setitem__(0, "x"),
        "positions_ragged": lambda d: d["players"][pid]["positions"][0].__setitem__(0, [1.0]),
        "positions_collapsed": lambda d: d["players"][pid].update(positions=np.zeros_like(d["players"][pid]["positions"]).tolist()),
        "one_frame": lambda d: d["players"][pid].update(frames=frames[:1], positions=d["players"][pid]["positions"][:1]),
        "no_frames": lambda d: d["players"][pid].update(frames=[], positions=[]),
        "fps_huge": _set(["fps"], 1e300),
        "fps_zero": _set(["fps"], 0),
        "fps_string": _set(["fps"], "abc"),
        "fps_negative": _set(["fps"], -25),
        "fps_nan": _set(["fps"], float("nan")),
        "fps_too_large_for_a_float": _set(["fps"], int(TOO_LARGE_FOR_A_FLOAT)),  # json writes the integer as it is
        "stages_list": _set(["stages"], []),
        "stages_garbage": _set(["stages"], {"initial": "x"}),
        "stage_unknown": _set(["stage"], "nonsense"),
        "initial_info_missing": lambda d: d["players"][pid].pop("initial", None),
        "initial_cameras_list": lambda d: d["players"][pid].get("initial", {}).update(cameras=[]),
        "initial_entries_huge": lambda d: [cam.update(entries=[10 ** 12] * len(cam["entries"]))
                                           for cam in d["players"][pid].get("initial", {}).get("cameras", {}).values()],
        "initial_shifts_nan": lambda d: [cam.update(shifts=[[float("nan"), 0]] * len(cam["shifts"]))
                                         for cam in d["players"][pid].get("initial", {}).get("cameras", {}).values()],
        "final_lengths_garbage": lambda d: d["players"][pid].setdefault("final", {}).update(bone_lengths="x"),
        "not_json": None,
        "empty": None,
        "top_list": None,
    }
    raw = {"not_json": b"{", "empty": b"", "top_list": b"[1]"}
    cases = []
    for name, mutate in mutations.items():
        commands = ["export", "flip", "score", "resume"]
        for command in commands:
            folder = box.folder()
            result = folder / "result.json"
            if mutate is None:
                result.write_bytes(raw[name])
            else:
                data = copy.deepcopy(base)
                try:
                    mutate(data)
                except (KeyError, IndexError, TypeError):
                    pass
                result.write_text(json.dumps(data))
            out = folder / "out"
            if command == "export":
                argv, outputs = ["export", str(result), "--format", "bvh", "--out", str(out)], [str(out)]
            elif command == "flip":
                argv = ["flip", str(result), "--player", pid, "--frame", str(frames[len(frames) // 2]), "--legs"]
                outputs = [str(result), str(folder / "result.before-flip-1.json")]
            elif command == "score":
                argv, outputs = ["score", str(box.gt), str(result)], []
            else:
                argv = ["estimate", str(box.capture), "--resume", str(result), "--out", str(out / "result.json"),
                        "--database", str(box.database), "--stages", "optimise", "--iterations", "1"]
                outputs = [str(out)]
            cases.append(Case(f"result.{name}/{command}", argv, str(folder), mentions=[str(result), "result"],
                              outputs=outputs, result=str(out / "result.json") if command == "resume" else None))
    return cases


def database_cases(box: Sandbox) -> list[Case]:
    header = json.loads((box.database / "header.json").read_text())
    mutations = {
        "version_string": lambda db: _header(db, version="1"),
        "version_2": lambda db: _header(db, version=2),
        "format": lambda db: _header(db, format="other"),
        "grid": lambda db: _header(db, grid=[10, 10]),
        "arrays_list": lambda db: _header(db, arrays=[]),
        "arrays_none": lambda db: _header(db, arrays=None),
        "array_meta_garbage": lambda db: _header(db, arrays={**header["arrays"], "bits": "x"}),
        "array_crc_string": lambda db: _header(db, arrays={**header["arrays"], "bits": {**header["arrays"]["bits"], "crc32": "x"}}),
        "array_shape_garbage": lambda db: _header(db, arrays={**header["arrays"], "bits": {**header["arrays"]["bits"], "shape": "x"}}),
        "fps_zero": lambda db: _header(db, fps=0),
        "fps_string": lambda db: _header(db, fps="abc"),
        "fps_nan": lambda db: _header(db, fps=float("nan")),
        "header_not_json": lambda db: (db / "header.json").write_text("{"),
        "header_list": lambda db: (db / "header.json").write_text("[]"),
        "header_missing": lambda db: (db / "header.json").unlink(),
        "bits_missing": lambda db: (db / "bits.npy").unlink(),
        "bits_truncated": lambda db: _truncate(db / "bits.npy"),
        "bits_garbage_crc_ok": lambda db: _replace_array(db, "bits", b"garbage" * 100),
        "bits_zero_bytes": lambda db: _replace_array(db, "bits", b""),
        "bits_pickle": lambda db: _replace_npy(db, "bits", np.array([{"a": 1}], dtype=object)),
        "joints2d_inf": lambda db: _replace_npy(db, "joints2d", np.full(np.load(db / "joints2d.npy").shape, np.inf, np.float32)),
        "joints2d_wrong_shape": lambda db: _replace_npy(db, "joints2d", np.zeros((3, 15, 2), np.float32)),
        "clip_n_poses_wrong": lambda db: _replace_npy(db, "clip_n_poses", np.load(db / "clip_n_poses.npy") + 5),
        "clip_of_pose_out_of_range": lambda db: _replace_npy(db, "clip_of_pose", np.load(db / "clip_of_pose.npy") + 10 ** 6),
        "frame_of_pose_negative": lambda db: _replace_npy(db, "frame_of_pose", np.load(db / "frame_of_pose.npy") - 10 ** 6),
        "view_azimuth_nan": lambda db: _replace_npy(db, "view_azimuth", np.full(np.load(db / "view_azimuth.npy").shape, np.nan, np.float32)),
        "pose_lengths_nan": lambda db: _replace_npy(db, "pose_lengths", np.full(np.load(db / "pose_lengths.npy").shape, np.nan, np.float32)),
        "fit_positions_huge": lambda db: _replace_npy(db, "fit_positions", np.full(np.load(db / "fit_positions.npy").shape, 1e30, np.float32)),
        "template_missing": lambda db: [p.unlink() for p in db.glob("template_*.npy")] and _drop_arrays(db, "template_"),
        "index_damaged": lambda db: [_replace_npy(db, p.stem, np.zeros(3, np.float32)) for p in list(db.glob("index_*.npy"))[:1]],
        "folder_is_file": None,
    }
    cases = []
    for name, mutate in mutations.items():
        folder = box.folder()
        if mutate is None:
            db = folder / "db.stpdb"
            db.write_text("x")
        else:
            db = box.copy_database(folder)
            mutate(db)
        argv = ["estimate", str(box.capture), "--out", str(folder / "result.json"), "--database", str(db),
                "--stages", "initial"]
        cases.append(Case(f"database.{name}", argv, str(folder), mentions=[str(db), "database"],
                          outputs=[str(folder / "result.json")], result=str(folder / "result.json")))
    return cases


def _header(db: Path, **changes):
    header = json.loads((db / "header.json").read_text())
    header.update(changes)
    (db / "header.json").write_text(json.dumps(header))


def _drop_arrays(db: Path, prefix: str):
    header = json.loads((db / "header.json").read_text())
    header["arrays"] = {k: v for k, v in header["arrays"].items() if not k.startswith(prefix)}
    (db / "header.json").write_text(json.dumps(header))


def _truncate(path: Path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _replace_array(db: Path, name: str, data: bytes):
    """Damage an array file but give it a matching checksum, so that only its content is wrong."""
    (db / f"{name}.npy").write_bytes(data)
    header = json.loads((db / "header.json").read_text())
    header["arrays"][name]["crc32"] = zlib.crc32(data)
    (db / "header.json").write_text(json.dumps(header))


def _replace_npy(db: Path, name: str, array: np.ndarray):
    path = db / f"{name}.npy"
    np.save(path, array, allow_pickle=array.dtype == object)
    header = json.loads((db / "header.json").read_text())
    if name in header["arrays"]:
        header["arrays"][name].update(crc32=zlib.crc32(path.read_bytes()), shape=list(array.shape), dtype=str(array.dtype))
    (db / "header.json").write_text(json.dumps(header))


def argument_cases(box: Sandbox) -> list[Case]:
    cap, db, res = str(box.capture), str(box.database), str(box.result)
    cases = []

    def add(name, make_argv, expect="error", outputs=()):
        folder = box.folder()
        argv = make_argv(folder)
        cases.append(Case(f"args.{name}", argv, str(folder), mentions=["--", "error", "argument"],
                          outputs=[str(folder / o) for o in outputs] or [str(folder)], expect=expect))

    est = ["estimate", cap, "--database", db, "--stages", "initial"]
    add("players_abc", lambda f: est + ["--out", str(f / "r.json"), "--players", "abc"])
    add("players_zero", lambda f: est + ["--out", str(f / "r.json"), "--players", "0"])
    add("players_unknown", lambda f: est + ["--out", str(f / "r.json"), "--players", "99"])
    add("players_huge", lambda f: est + ["--out", str(f / "r.json"), "--players", str(10 ** 30)])
    add("players_empty_item", lambda f: est + ["--out", str(f / "r.json"), "--players", "1,,"])
    add("hypotheses_0", lambda f: est + ["--out", str(f / "r.json"), "--hypotheses", "0"])
    add("window_-3", lambda f: est + ["--out", str(f / "r.json"), "--window", "-3"])
    add("window_even", lambda f: est + ["--out", str(f / "r.json"), "--window", "4"])
    add("window_text", lambda f: est + ["--out", str(f / "r.json"), "--window", "five"])
    add("iterations_-1", lambda f: est + ["--out", str(f / "r.json"), "--iterations", "-1"])
    add("jobs_0", lambda f: est + ["--out", str(f / "r.json"), "--jobs", "0"])
    add("jobs_huge", lambda f: est + ["--out", str(f / "r.json"), "--jobs", "100000"])
    add("stages_unknown", lambda f: est[:-1] + ["nonsense", "--out", str(f / "r.json")])
    add("stages_empty", lambda f: est[:-1] + [",", "--out", str(f / "r.json")])
    add("out_is_folder", lambda f: est + ["--out", str(f)])
    add("out_in_missing_parent_file", lambda f: ((f / "file").write_text("x"), est + ["--out", str(f / "file" / "r.json")])[1])
    add("out_name_too_long", lambda f: est + ["--out", str(f / ("r" * 300 + ".json"))])
    add("out_is_capture_json", lambda f: ["estimate", str(_capture_copy(box, f)), "--database", db, "--stages", "initial",
                                          "--out", str(f / "capture" / "capture.json")])
    add("out_is_mask", lambda f: ["estimate", str(_capture_copy(box, f)), "--database", db, "--stages", "initial",
                                  "--out", str(next((f / "capture" / "masks").iterdir()) / "000001.png")])
    add("out_read_only_folder", lambda f: (_read_only(f / "ro"), est + ["--out", str(f / "ro" / "r.json")])[1],
        expect="any", outputs=["ro"])  # root writes anyway
    add("database_is_file", lambda f: ["estimate", cap, "--database", res, "--out", str(f / "r.json")])
    add("database_missing", lambda f: ["estimate", cap, "--database", str(f / "nope.stpdb"), "--out", str(f / "r.json")])
    add("capture_missing", lambda f: ["estimate", str(f / "nope"), "--database", db, "--out", str(f / "r.json")])
    add("weights_missing", lambda f: est + ["--out", str(f / "r.json"), "--weights", str(f / "nope.json")])
    add("weights_garbage", lambda f: ((f / "w.json").write_text("{\"format\": 3}"), est + ["--out", str(f / "r.json"), "--weights", str(f / "w.json")])[1])
    add("resume_missing", lambda f: est[:-1] + ["optimise", "--resume", str(f / "nope.json"), "--out", str(f / "r.json")])
    add("flip_nothing", lambda f: ["flip", _result_copy(box, f), "--player", "1", "--frame", "3"], outputs=["result.json"])
    add("flip_unknown_player", lambda f: ["flip", _result_copy(box, f), "--player", "9", "--frame", "3", "--arms"], outputs=["result.json"])
    add("flip_frame_huge", lambda f: ["flip", _result_copy(box, f), "--player", "1", "--frame", str(10 ** 30), "--arms"], outputs=["result.json"])
    add("flip_frame_outside", lambda f: ["flip", _result_copy(box, f), "--player", "1", "--frame", "100000", "--arms"], outputs=["result.json"])
    add("export_fps_zero", lambda f: ["export", res, "--out", str(f / "out"), "--fps", "0"], expect="any")
    add("export_fps_nan", lambda f: ["export", res, "--out", str(f / "out"), "--fps", "nan"], expect="any")
    add("export_out_is_file", lambda f: ((f / "file").write_text("x"), ["export", res, "--out", str(f / "file")])[1])
    add("export_out_empty", lambda f: ["export", res, "--out", ""])
    add("calibration_missing", lambda f: ["calibration", str(f / "nope.toml"), str(f / "out.json")])
    add("calibration_unknown_type", lambda f: ((f / "c.txt").write_text("x"), ["calibration", str(f / "c.txt"), str(f / "out.json")])[1])
    add("calibration_not_opencv_xml", lambda f: ((f / "c.xml").write_text("<a><b>1</b></a>"), ["calibration", str(f / "c.xml"), str(f / "out.json")])[1])
    add("calibration_garbage_toml", lambda f: ((f / "c.toml").write_text("[[x"), ["calibration", str(f / "c.toml"), str(f / "out.json")])[1])
    add("calibration_units_zero", lambda f: ["calibration", str(box.capture / "capture.json"), str(f / "out.json"), "--units-to-metres", "0"])
    add("calibration_units_nan", lambda f: ["calibration", str(box.capture / "capture.json"), str(f / "out.json"), "--units-to-metres", "nan"])
    add("score_same_missing", lambda f: ["score", str(f / "a.json"), str(f / "b.json")])
    add("unknown_command", lambda f: ["nonsense"])
    add("no_command", lambda f: [])
    add("billboards_no_result", lambda f: ["billboards", cap, str(f / "nope.json"), "--out", str(f / "bb"), "--database", db])
    add("billboards_players_not_numbers", lambda f: ["billboards", cap, res, "--out", str(f / "bb"), "--database", db,
                                                     "--players", "abc"])
    add("billboards_result_player_not_a_number", lambda f: ["billboards", cap, _result_with_player_named(box, f, "abc"),
                                                            "--out", str(f / "bb"), "--database", db])
    add("tune_budget_zero", lambda f: ["tune", cap, "--out", str(f / "w.json"), "--database", db, "--budget", "0"])
    # prepare: footage and calibration of the shipped sample, arguments hostile
    sample = Path(__file__).resolve().parent / "data" / "s02_walk_3cam"
    videos = [f"--video=cam_left={sample / 'footage' / 'cam_left.mp4'}", f"--video=cam_right={sample / 'footage' / 'cam_right.mp4'}"]
    prep = ["prepare", *videos, "--calibration", str(sample / "capture.json")]
    add("prepare_frames_0", lambda f: prep + ["--out", str(f / "c"), "--frames", "0"])
    add("prepare_frames_huge", lambda f: prep + ["--out", str(f / "c"), "--frames", str(10 ** 30)])
    add("prepare_frames_text", lambda f: prep + ["--out", str(f / "c"), "--frames", "all"])
    add("prepare_frame_start_negative", lambda f: prep + ["--out", str(f / "c"), "--frame-start", "-5"])
    add("prepare_frame_start_huge", lambda f: prep + ["--out", str(f / "c"), "--frame-start", str(10 ** 30)])
    for value in ("0", "nan", "inf", "-25", "1e300"):
        add(f"prepare_fps_{value}", lambda f, v=value: prep + ["--out", str(f / "c"), "--fps", v])
    add("prepare_offset_text", lambda f: prep + ["--out", str(f / "c"), "--offset", "cam_left=abc"])
    add("prepare_offset_unknown_camera", lambda f: prep + ["--out", str(f / "c"), "--offset", "nope=3"])
    add("prepare_offset_past_the_end", lambda f: prep + ["--out", str(f / "c"), "--offset", "cam_left=100000"])
    add("prepare_units_zero", lambda f: prep + ["--out", str(f / "c"), "--units-to-metres", "0"])
    add("prepare_video_no_name", lambda f: ["prepare", "--video", "=x.mp4", *videos[1:], "--calibration",
                                            str(sample / "capture.json"), "--out", str(f / "c")])
    add("prepare_video_garbage", lambda f: ((f / "v.mp4").write_bytes(b"\x00garbage" * 50), ["prepare", videos[0],
                                            f"--video=cam_right={f / 'v.mp4'}", "--calibration", str(sample / "capture.json"),
                                            "--out", str(f / "c")])[1])
    add("prepare_calibration_missing", lambda f: ["prepare", *videos, "--calibration", str(f / "nope.toml"), "--out", str(f / "c")])
    add("prepare_calibration_qca_garbage", lambda f: ((f / "c.qca.txt").write_text("<calibration><cameras>"),
                                                      ["prepare", *videos, "--calibration", str(f / "c.qca.txt"), "--out", str(f / "c")])[1])
    add("prepare_out_is_file", lambda f: ((f / "file").write_text("x"), prep + ["--out", str(f / "file")])[1])
    add("prepare_out_not_empty", lambda f: ((f / "c").mkdir(), (f / "c" / "x").write_text("x"), prep + ["--out", str(f / "c")])[2])
    add("overlay_frames_text", lambda f: ["overlay", cap, res, "--out", str(f / "o"), "--frames", "abc"])
    add("overlay_frames_backwards", lambda f: ["overlay", cap, res, "--out", str(f / "o"), "--frames", "5-1"])
    add("overlay_frames_huge", lambda f: ["overlay", cap, res, "--out", str(f / "o"), "--frames", f"1-{10 ** 30}"])
    add("overlay_result_missing", lambda f: ["overlay", cap, str(f / "nope.json"), "--out", str(f / "o")])
    add("overlay_into_masks", lambda f: ["overlay", str(_capture_copy(box, f)), res, "--out", str(f / "capture" / "masks")],
        outputs=["capture"])
    for name, extra in (("from_zero", ["--from", "0", "--to", "1"]), ("to_huge", ["--from", "1", "--to", "70000"]),
                        ("same", ["--from", "1", "--to", "1"]), ("unknown", ["--from", "9", "--to", "1"]),
                        ("frames_outside", ["--from", "1", "--to", "2", "--frames", "500-600"]),
                        ("camera_unknown", ["--from", "1", "--to", "2", "--camera", "nope"])):
        add(f"relabel_{name}", lambda f, e=extra: ["relabel", str(_capture_copy(box, f)), *e], outputs=["capture"])
    return cases


def _capture_copy(box: Sandbox, folder: Path) -> Path:
    return box.copy_capture(folder)


def _result_copy(box: Sandbox, folder: Path) -> str:
    dst = folder / "result.json"
    shutil.copy(box.result, dst)
    return str(dst)


def _result_with_player_named(box: Sandbox, folder: Path, name: str) -> str:
    data = json.loads(box.result.read_text())
    data["players"] = {name: next(iter(data["players"].values()))}
    dst = folder / "result.json"
    _write_json(dst, data)
    return str(dst)


def _read_only(path: Path):
    path.mkdir()
    path.chmod(0o555)


def all_cases(box: Sandbox) -> list[Case]:
    return capture_cases(box) + result_cases(box) + database_cases(box) + argument_cases(box)
