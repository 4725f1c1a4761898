"""Performances: the script generator (neutral frame, segments, determinism), C1 smoothness,
JSON round trip, and the Live Link Face CSV (round trip, side mapping, bad input)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from diffcap.core.errors import InputError
from diffcap.performer import arkit_csv
from diffcap.performer.facemodel import ICT_EXPRESSIONS, load_face_model
from diffcap.performer.performance import Performance, euler_to_matrix, matrix_to_euler
from diffcap.performer.script import EMOTIONS, ScriptConfig, generate_script

NAMES = ICT_EXPRESSIONS


@pytest.fixture(scope="module")
def perf():
    return generate_script(ScriptConfig(), 7)


def test_script_structure(perf):
    assert perf.fps == 24 and perf.n_frames == round(ScriptConfig().total_s * 24)
    assert perf.neutral_frame == 0
    np.testing.assert_array_equal(perf.weights_at(0.0), 0)
    R, t = perf.pose_at(0.0)
    np.testing.assert_array_equal(R, np.eye(3))
    np.testing.assert_array_equal(t, 0)
    labels = [s[0] for s in perf.segments]
    assert labels[:2] == ["neutral", "speech"] and labels[-1] == "continuous"
    assert [l for l in labels if l.startswith("emotion:")] == [f"emotion:{e}" for e in EMOTIONS]
    assert {"extreme:eyes_squeezed", "extreme:mouth_wide_open"} <= set(labels)
    W = perf.frame_weights()
    assert W.min() >= 0 and W.max() <= 1
    seg = {s[0]: s for s in perf.segments}

    def peak(label, name):
        _, t0, t1 = seg[label]
        ts = np.linspace(t0, t1, 50)
        return max(perf.weights_at(t)[NAMES.index(name)] for t in ts)

    assert peak("emotion:happy", "mouthSmile_L") > 0.9
    assert peak("emotion:surprised", "browInnerUp_R") > 0.9
    assert peak("extreme:mouth_wide_open", "jawOpen") > 0.95
    assert peak("extreme:eyes_squeezed", "eyeBlink_L") > 0.95
    assert peak("speech", "jawOpen") > 0.2          # the jaw moves while speaking
    assert peak("emotion:happy", "browDown_L") == 0  # and only the combination's shapes move
    # head moves after the neutral hold, by a few degrees
    ang = np.array([perf.angles_at(t) for t in np.linspace(1, perf.duration, 200)])
    assert 1.0 < np.degrees(np.abs(ang).max()) <= 6.0 + 1e-9


def test_script_determinism_and_length():
    a = generate_script(ScriptConfig(), 3).to_json()
    assert json.dumps(a) == json.dumps(generate_script(ScriptConfig(), 3).to_json())
    assert json.dumps(a) != json.dumps(generate_script(ScriptConfig(), 4).to_json())
    short = generate_script(ScriptConfig(), 3, n_frames=12)
    assert short.n_frames == 12 and short.segments[-1][2] == pytest.approx(0.5)


def test_c1_smooth(perf):
    """Weights and pose are C1: one-sided derivatives agree at every key (PCHIP)."""
    h = 1e-6
    for tk in list(perf.key_times[1:-1]) + list(perf.pose_times[1:-1]):
        for f in (lambda t: perf._interp[0](t), lambda t: perf.angles_at(t), lambda t: perf.pose_at(t)[1]):
            left = (f(tk) - f(tk - h)) / h
            right = (f(tk + h) - f(tk)) / h
            scale = 1 + np.abs(left).max()
            assert np.abs(left - right).max() < 1e-3 * scale
    # and the value itself moves continuously inside one 1/24 s frame (912 Hz subframes)
    t0 = 5.0
    sub = np.array([perf.weights_at(t0 + k / 912) for k in range(38)])
    assert np.abs(np.diff(sub, axis=0)).max() < 0.05 and np.abs(sub[-1] - sub[0]).max() > 0


def test_json_roundtrip(perf, tmp_path):
    perf.save(tmp_path / "p.json")
    q = Performance.load(tmp_path / "p.json")
    for t in np.linspace(0, perf.duration, 37):
        np.testing.assert_array_equal(q.weights_at(t), perf.weights_at(t))
        np.testing.assert_array_equal(q.pose_at(t)[0], perf.pose_at(t)[0])
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="bad.json"):
        Performance.load(tmp_path / "bad.json")


def test_euler_roundtrip():
    for a in ([0.1, -0.2, 0.3], [-1.0, 0.5, 2.0]):
        np.testing.assert_allclose(matrix_to_euler(euler_to_matrix(*a)), a, atol=1e-12)


def test_csv_roundtrip(perf, tmp_path):
    p = tmp_path / "take.csv"
    times = np.arange(0, 4.0, 1 / 60)
    arkit_csv.write_csv(p, perf, times=times)
    header = p.read_text().splitlines()[0].split(",")
    assert header[:3] == ["Timecode", "BlendShapeCount", "EyeBlinkLeft"] and header[-1] == "RightEyeRoll"
    assert len(header) == 2 + 52 + 9
    q = arkit_csv.read_csv(p, NAMES, lead_in_s=0.0)
    for k in (0, 17, 100, 239):
        want = perf.weights_at(times[k])
        got = q.weights_at(times[k])
        np.testing.assert_allclose(got, want, atol=2e-6)  # 9 significant digits in the CSV
        np.testing.assert_allclose(q.angles_at(times[k]), perf.angles_at(times[k]), atol=1e-8)
    # with a lead-in, frame 0 is neutral and the take follows
    r = arkit_csv.read_csv(p, NAMES, lead_in_s=0.5)
    np.testing.assert_array_equal(r.weights_at(0), 0)
    np.testing.assert_allclose(r.weights_at(0.5 + times[100]), perf.weights_at(times[100]), atol=2e-6)


def _row(**vals):
    cells = {c: "0" for c in arkit_csv.HEADER}
    cells["Timecode"] = "00:00:00:00.000"
    cells["BlendShapeCount"] = "61"
    cells.update({k: str(v) for k, v in vals.items()})
    return [cells[c] for c in arkit_csv.HEADER]


def _write(path, rows, header=arkit_csv.HEADER):
    path.write_text("\n".join(",".join(r) for r in [list(header)] + rows) + "\n")


def test_csv_sides_follow_geometry(tmp_path, ict_model):
    model = ict_model
    left, swap = arkit_csv.model_sides(model)
    p = tmp_path / "blink.csv"
    _write(p, [_row(), _row(Timecode="00:00:00:01.000", EyeBlinkLeft=1, BrowInnerUp=0.5, JawLeft=1)])
    q = arkit_csv.read_csv(p, model.expression_names, left, swap, lead_in_s=0)
    w = q.weights_at(1 / 60)
    assert w[NAMES.index("eyeBlink_L")] == pytest.approx(1) and w[NAMES.index("eyeBlink_R")] == 0
    assert w[NAMES.index("browInnerUp_L")] == pytest.approx(0.5) == w[NAMES.index("browInnerUp_R")]
    # ARKit's Left is the performer's left (+x): the blink and the jaw move the +x side
    d = model.positions(None, w) - model.positions(None, w * 0)
    eye = np.linalg.norm(model.expression_basis[NAMES.index("eyeBlink_L")], axis=1) > 1e-3
    assert (model.neutral[eye, 0] > 0).all()
    jaw = model.expression_basis[NAMES.index("jawLeft")]
    assert float((jaw[:, 0] * np.linalg.norm(jaw, axis=1)).sum()) > 0
    assert np.abs(d).max() > 0.005


def test_csv_bad_input(tmp_path):
    p = tmp_path / "x.csv"
    hdr = [h for h in arkit_csv.HEADER if h != "JawOpen"]
    _write(p, [[c for h, c in zip(arkit_csv.HEADER, _row()) if h != "JawOpen"]] * 2, hdr)
    with pytest.raises(InputError, match="missing column.*JawOpen"):
        arkit_csv.read_csv(p, NAMES)
    _write(p, [_row(), _row(Timecode="00:00:00:01.000", MouthSmileLeft="abc")])
    with pytest.raises(InputError, match="row 3, column MouthSmileLeft: non-numeric"):
        arkit_csv.read_csv(p, NAMES)
    _write(p, [_row(), _row(Timecode="00:00:00:01.000", JawOpen=1.7)])
    with pytest.raises(InputError, match="JawOpen: weight 1.7 outside"):
        arkit_csv.read_csv(p, NAMES)
    _write(p, [_row(), _row(Timecode="00:00:00:01.000", HeadYaw=7)])
    with pytest.raises(InputError, match="HeadYaw"):
        arkit_csv.read_csv(p, NAMES)
    _write(p, [_row(Timecode="00:00:00:02.000"), _row(Timecode="00:00:00:01.000")])
    with pytest.raises(InputError, match="does not increase"):
        arkit_csv.read_csv(p, NAMES)
    with pytest.raises(InputError, match="cannot read"):
        arkit_csv.read_csv(tmp_path / "none.csv", NAMES)
