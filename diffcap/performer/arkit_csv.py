"""ARKit blendshape CSV in the Live Link Face layout: import to and export from a Performance.

Columns: ``Timecode, BlendShapeCount``, the 52 ARKit blendshapes (``EyeBlinkLeft`` ...
``TongueOut``), then ``HeadYaw, HeadPitch, HeadRoll`` and the eyes' ``LeftEyeYaw`` ...
``RightEyeRoll`` (radians). Timecode is ``HH:MM:SS:FF[.fff]`` at the CSV's frame rate (a plain
number of seconds is accepted too). Header names are matched case-insensitively.

ARKit -> ICT: ``XxxLeft``/``XxxRight`` go to ``xxx`` + the suffix that moves the performer's
left (+x) / right side, measured on the model's geometry (``FaceModel.left_suffix``; ARKit's
"Left" is the face's own left). ARKit shapes without a side in ARKit but with two in ICT
(``BrowInnerUp``, ``CheekPuff``) drive both; ``TongueOut`` has no ICT shape and is ignored.
On export a two-sided ICT pair that is one ARKit column is written as the mean of the pair.
Head yaw, pitch and roll become the pose angles (about +y, +x, +z); the head translation is 0.
"""
from __future__ import annotations

import csv
import io
import os
import re

import numpy as np

from ..core.atomic import write_text
from ..core.errors import InputError
from .performance import Performance

ARKIT_SHAPES = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft", "EyeSquintLeft",
    "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
    "EyeSquintRight", "EyeWideRight", "JawForward", "JawRight", "JawLeft", "JawOpen", "MouthClose",
    "MouthFunnel", "MouthPucker", "MouthRight", "MouthLeft", "MouthSmileLeft", "MouthSmileRight",
    "MouthFrownLeft", "MouthFrownRight", "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft",
    "MouthStretchRight", "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper",
    "MouthPressLeft", "MouthPressRight", "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft",
    "MouthUpperUpRight", "BrowDownLeft", "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight",
    "CheekPuff", "CheekSquintLeft", "CheekSquintRight", "NoseSneerLeft", "NoseSneerRight", "TongueOut",
)
HEAD_COLUMNS = ("HeadYaw", "HeadPitch", "HeadRoll")
EYE_COLUMNS = ("LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll", "RightEyeYaw", "RightEyePitch", "RightEyeRoll")
HEADER = ("Timecode", "BlendShapeCount") + ARKIT_SHAPES + HEAD_COLUMNS + EYE_COLUMNS
_TC = re.compile(r"^(\d+):(\d+):(\d+):(\d+)(?:\.(\d+))?$")


def arkit_to_ict(arkit: str, names, left_suffix: str = "_L", swap_single: bool = False) -> list[str]:
    """ICT shape names an ARKit column drives (empty for TongueOut).

    ``swap_single``: the model's one-sided ``jawLeft``/``mouthLeft`` move -x (the performer's
    right), so ARKit's Left/Right columns for them are swapped.
    """
    right_suffix = "_R" if left_suffix == "_L" else "_L"
    stem = arkit[0].lower() + arkit[1:]
    index = set(names)
    if stem in index:
        if swap_single and stem.endswith("Left") and stem[:-4] + "Right" in index:
            stem = stem[:-4] + "Right"
        elif swap_single and stem.endswith("Right") and stem[:-5] + "Left" in index:
            stem = stem[:-5] + "Left"
        cand = [stem]
    elif stem.endswith("Left"):
        cand = [stem[:-4] + left_suffix]
    elif stem.endswith("Right"):
        cand = [stem[:-5] + right_suffix]
    else:
        cand = [stem + "_L", stem + "_R"]
    return [c for c in cand if c in index]


def model_sides(model) -> tuple[str, bool]:
    """(left_suffix, swap_single) of a FaceModel, measured on its geometry: the suffix whose shapes
    move +x, and whether ``jawLeft`` moves -x (mean x displacement of the moving vertices)."""
    swap = False
    if "jawLeft" in model.expression_names:
        d = model.expression_basis[model.expression_index("jawLeft")]
        mag = np.linalg.norm(d, axis=1)
        if mag.max() > 0:
            swap = float((d[:, 0] * mag).sum()) < 0
    return model.left_suffix, swap


def mapping_matrix(names, left_suffix: str = "_L", swap_single: bool = False) -> np.ndarray:
    """float32 (E, 52): ICT weights = M @ ARKit weights."""
    M = np.zeros((len(names), len(ARKIT_SHAPES)), np.float32)
    idx = {n: i for i, n in enumerate(names)}
    for j, a in enumerate(ARKIT_SHAPES):
        for n in arkit_to_ict(a, names, left_suffix, swap_single):
            M[idx[n], j] = 1.0
    return M


def parse_timecode(text: str, fps: float) -> float:
    """``HH:MM:SS:FF[.fff]`` at ``fps`` (or plain seconds) -> seconds."""
    m = _TC.match(text.strip())
    if m:
        h, mi, s, f = (int(x) for x in m.groups()[:4])
        frac = float("0." + m.group(5)) if m.group(5) else 0.0
        return h * 3600 + mi * 60 + s + (f + frac) / fps
    return float(text)


def format_timecode(t: float, fps: float) -> str:
    """Seconds -> ``HH:MM:SS:FF.fff`` at ``fps``."""
    frames_total = t * fps
    whole = int(np.floor(frames_total + 1e-9))
    frac = frames_total - whole
    sec, ff = divmod(whole, int(round(fps)))
    h, rem = divmod(sec, 3600)
    mi, s = divmod(rem, 60)
    return f"{h:02d}:{mi:02d}:{s:02d}:{ff:02d}.{int(round(frac * 1000)) % 1000:03d}"


def decode_text(data: bytes, path: str | os.PathLike = "CSV") -> str:
    """CSV bytes -> text: UTF-8 (a leading byte-order mark is dropped, as Excel writes one) or
    UTF-16 with its byte-order mark; anything else raises InputError naming the first bad byte."""
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        try:
            return data.decode("utf-16")
        except UnicodeDecodeError:
            raise InputError(f"{path}: starts with a UTF-16 byte-order mark but is not UTF-16 text") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise InputError(f"{path}: line {line}: byte 0x{data[exc.start]:02x} is not UTF-8 text "
                         "(save the CSV as UTF-8)") from None


def read_csv(path: str | os.PathLike, names, left_suffix: str = "_L", swap_single: bool = False, fps: float = 60.0,
             out_fps: float = 24.0, lead_in_s: float = 0.5) -> Performance:
    """Read a Live Link Face CSV into a Performance over the model's expression ``names``.

    Args:
        names, left_suffix, swap_single: the model's expression names and sides (:func:`model_sides`).
        fps: the CSV's timecode frame rate (Live Link Face records at 60).
        out_fps: frame rate of the Performance's sampled frames.
        lead_in_s: a neutral hold prepended so frame 0 is the neutral reference (0: none; the
            CSV's first row is then frame 0).

    Raises:
        InputError: missing file or columns, a non-numeric cell, a weight outside [0, 1], a
            head angle beyond pi, or timecodes that do not increase. The message names row/column.
    """
    try:
        data = open(path, "rb").read()
    except OSError as exc:
        raise InputError(f"{path}: cannot read CSV ({exc.strerror})") from None
    try:
        rows = list(csv.reader(io.StringIO(decode_text(data, path), newline="")))
    except csv.Error as exc:
        raise InputError(f"{path}: not a CSV file ({exc})") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if len(rows) < 2:
        raise InputError(f"{path}: CSV has no data rows")
    header = [h.strip() for h in rows[0]]
    low = {h.lower(): i for i, h in enumerate(header)}
    need = ("Timecode",) + ARKIT_SHAPES + HEAD_COLUMNS
    missing = [c for c in need if c.lower() not in low]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing[:6])}{'...' if len(missing) > 6 else ''} "
                         f"(expected the Live Link Face layout: Timecode, BlendShapeCount, 52 ARKit shapes, head rotation)")
    times, arkit, head = [], [], []
    for r, row in enumerate(rows[1:], start=2):
        if len(row) < len(header):
            raise InputError(f"{path}: row {r} has {len(row)} cells, header has {len(header)}")
        try:
            times.append(parse_timecode(row[low["timecode"]], fps))
        except ValueError:
            raise InputError(f"{path}: row {r}: bad Timecode {row[low['timecode']]!r}") from None
        vals = []
        for c in ARKIT_SHAPES + HEAD_COLUMNS:
            cell = row[low[c.lower()]]
            try:
                v = float(cell)
            except ValueError:
                raise InputError(f"{path}: row {r}, column {c}: non-numeric value {cell!r}") from None
            if not np.isfinite(v):
                raise InputError(f"{path}: row {r}, column {c}: value {cell!r} is not finite")
            vals.append(v)
        w = np.asarray(vals[:len(ARKIT_SHAPES)])
        bad = np.nonzero((w < -1e-3) | (w > 1 + 1e-3))[0]
        if bad.size:
            raise InputError(f"{path}: row {r}, column {ARKIT_SHAPES[bad[0]]}: weight {w[bad[0]]} outside [0, 1]")
        hd = np.asarray(vals[len(ARKIT_SHAPES):])
        if np.any(np.abs(hd) > np.pi + 1e-6):
            k = int(np.argmax(np.abs(hd) > np.pi + 1e-6))
            raise InputError(f"{path}: row {r}, column {HEAD_COLUMNS[k]}: {hd[k]} rad is beyond +-pi")
        arkit.append(np.clip(w, 0, 1))
        head.append(hd)
    t = np.asarray(times) - times[0]
    if len(t) > 1 and not np.all(np.diff(t) > 0):
        k = int(np.argmax(np.diff(t) <= 0)) + 3
        raise InputError(f"{path}: row {k}: Timecode does not increase")
    if len(t) < 2:
        raise InputError(f"{path}: CSV needs at least 2 data rows")
    M = mapping_matrix(names, left_suffix, swap_single)
    W = np.clip(np.asarray(arkit, np.float32) @ M.T, 0, 1)
    A = np.asarray(head, np.float64)
    if lead_in_s > 0:
        t = np.concatenate([[0.0], t + lead_in_s])
        W = np.concatenate([np.zeros((1, W.shape[1]), np.float32), W])
        A = np.concatenate([np.zeros((1, 3)), A])
    dur = float(t[-1]) + 1.0 / out_fps
    segs = (("neutral", 0.0, float(lead_in_s)),) if lead_in_s > 0 else ()
    return Performance(tuple(names), t, W, t.copy(), A, np.zeros_like(A), dur, float(out_fps), 0,
                       segs + (("csv", float(lead_in_s), float(t[-1])),))


def write_csv(path: str | os.PathLike, perf: Performance, left_suffix: str = "_L", swap_single: bool = False,
              fps: float = 60.0,
              times: np.ndarray | None = None) -> None:
    """Write a Performance as a Live Link Face CSV sampled at ``fps`` (or at ``times``)."""
    names = perf.expression_names
    if times is None:
        times = np.arange(0.0, perf.duration - 1e-9, 1.0 / fps)
    M = mapping_matrix(names, left_suffix, swap_single)
    cnt = M.sum(0)
    out = io.StringIO()
    wr = csv.writer(out, lineterminator="\n")
    wr.writerow(HEADER)
    for t in times:
        w = perf.weights_at(float(t)).astype(np.float64)
        ar = np.where(cnt > 0, (w @ M) / np.maximum(cnt, 1), 0.0)
        ang = perf.angles_at(float(t))
        wr.writerow([format_timecode(float(t), fps), len(ARKIT_SHAPES) + 9]
                    + [f"{v:.9g}" for v in ar] + [f"{v:.9g}" for v in ang] + ["0"] * 6)
    write_text(path, out.getvalue())
