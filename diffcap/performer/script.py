"""The capture script generator (paper Sec. 4.2): neutral reference, speech, emotions,
extreme expressions and continuous movements, as keys of a :class:`Performance`.

Expression combinations use ICT names; ARKit names without a side (``browInnerUp``) are
written here as a stem and applied to both ``_L`` and ``_R`` shapes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .expressions import ICT_EXPRESSIONS
from .performance import Performance

#: Exaggerated emotions as ARKit combinations (stem -> weight; stems without _L/_R apply to both sides).
EMOTIONS = {
    "happy": {"mouthSmile": 0.95, "cheekSquint": 0.7, "eyeSquint": 0.45, "mouthUpperUp": 0.2, "jawOpen": 0.15},
    "sad": {"browInnerUp": 0.9, "mouthFrown": 0.8, "mouthShrugLower": 0.4, "eyeLookDown": 0.3, "mouthPress": 0.2},
    "angry": {"browDown": 0.95, "eyeSquint": 0.5, "noseSneer": 0.6, "mouthPress": 0.5, "jawForward": 0.2, "eyeWide": 0.2},
    "surprised": {"browInnerUp": 0.95, "browOuterUp": 0.95, "eyeWide": 0.85, "jawOpen": 0.55, "mouthFunnel": 0.2},
    "disgusted": {"noseSneer": 0.95, "mouthUpperUp": 0.75, "browDown": 0.5, "cheekSquint": 0.5, "mouthFrown": 0.35,
                  "mouthShrugUpper": 0.3},
    "afraid": {"browInnerUp": 0.95, "browOuterUp": 0.45, "eyeWide": 0.95, "mouthStretch": 0.75, "jawOpen": 0.25},
}
#: Extreme expressions.
EXTREMES = {
    "eyes_squeezed": {"eyeBlink": 1.0, "eyeSquint": 1.0, "cheekSquint": 0.9, "browDown": 0.85, "noseSneer": 0.6,
                      "mouthPress": 0.3},
    "mouth_wide_open": {"jawOpen": 1.0, "mouthStretch": 0.45, "mouthLowerDown": 0.5, "mouthUpperUp": 0.3,
                        "eyeWide": 0.3, "browOuterUp": 0.3},
}
#: Viseme-like jaw and mouth shapes for the speech segment.
VISEMES = {
    "AA": {"jawOpen": 0.5, "mouthLowerDown": 0.3},
    "EE": {"mouthStretch": 0.45, "jawOpen": 0.15, "mouthSmile": 0.2},
    "OO": {"mouthPucker": 0.75, "mouthFunnel": 0.55, "jawOpen": 0.15},
    "MBP": {"mouthPress": 0.5, "mouthClose": 0.3, "mouthRollLower": 0.25, "mouthRollUpper": 0.2},
    "FV": {"mouthRollLower": 0.6, "mouthUpperUp": 0.3, "jawOpen": 0.08},
    "OH": {"jawOpen": 0.35, "mouthFunnel": 0.4},
}


@dataclass(frozen=True)
class ScriptConfig:
    """Segment mix and length of a generated capture script (``[script]`` in ``synth/performer_*.toml``)."""

    fps: float = 24.0
    """Frame rate of the sampled frames (the paper's 24 fps)."""
    neutral_s: float = 0.5
    """Length of the neutral reference hold at the start (frame 0 is the neutral frame)."""
    speech_s: float = 3.0
    """Length of the speech-like segment (0 to leave it out)."""
    syllable_hz: float = 4.5
    """Mean syllable rate of the speech segment."""
    emotions: tuple[str, ...] = ("happy", "sad", "angry", "surprised", "disgusted", "afraid")
    """Emotions to act, in order (names from EMOTIONS)."""
    emotion_s: float = 1.2
    """Length of each emotion (onset, hold, release)."""
    extremes: tuple[str, ...] = ("eyes_squeezed", "mouth_wide_open")
    """Extreme expressions to act, in order (names from EXTREMES)."""
    extreme_s: float = 1.0
    """Length of each extreme expression."""
    continuous_s: float = 3.0
    """Length of the continuous cheek/brow/mouth/jaw movement segment."""
    intensity: float = 1.0
    """Scale of every weight (clipped to [0, 1])."""
    head_rotation_deg: float = 6.0
    """Peak head rotation (yaw/pitch/roll) away from rest, degrees (0 keeps the head still)."""
    head_translation_mm: float = 6.0
    """Peak head translation away from rest, millimetres."""
    head_key_s: float = 0.6
    """Spacing of the head-motion keys (smaller = faster motion)."""

    def __post_init__(self):
        for nm in self.emotions:
            if nm not in EMOTIONS:
                raise ValueError(f"unknown emotion {nm!r} (known: {', '.join(EMOTIONS)})")
        for nm in self.extremes:
            if nm not in EXTREMES:
                raise ValueError(f"unknown extreme {nm!r} (known: {', '.join(EXTREMES)})")
        if min(self.neutral_s, self.speech_s, self.emotion_s, self.extreme_s, self.continuous_s) < 0:
            raise ValueError("segment lengths must be >= 0")
        if self.fps <= 0 or self.neutral_s <= 0:
            raise ValueError("fps and neutral_s must be > 0")

    @property
    def total_s(self) -> float:
        return (self.neutral_s + self.speech_s + self.emotion_s * len(self.emotions)
                + self.extreme_s * len(self.extremes) + self.continuous_s)


def combo(names, stems: dict, scale: float = 1.0) -> np.ndarray:
    """float32 (E,) weights of a stem combination (a stem without side sets _L and _R)."""
    w = np.zeros(len(names), np.float32)
    index = {n: i for i, n in enumerate(names)}
    for stem, v in stems.items():
        hits = [stem] if stem in index else [s for s in (stem + "_L", stem + "_R") if s in index]
        for h in hits:
            w[index[h]] = v * scale
    return np.clip(w, 0, 1)


def generate_script(cfg: ScriptConfig, seed: int, names=ICT_EXPRESSIONS, n_frames: int | None = None) -> Performance:
    """A seeded capture script.

    Args:
        cfg: segment mix and lengths.
        seed: the same seed gives the same keys (bit-identical).
        names: the model's expression names (E,), e.g. ``model.expression_names`` (default:
            the ICT's 53, the order every model here uses).
        n_frames: if given, every segment is scaled so the script lasts ``n_frames / fps``.

    Returns:
        A Performance whose frame 0 is the neutral reference (weights 0, identity pose).
    """
    names = tuple(names)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5C41]))
    scale = 1.0 if n_frames is None else (n_frames / cfg.fps) / cfg.total_s
    E = len(names)
    times, keys, segs = [0.0], [np.zeros(E, np.float32)], []
    t = cfg.neutral_s * scale
    times.append(t)
    keys.append(np.zeros(E, np.float32))
    segs.append(("neutral", 0.0, t))

    def add(tk, w):
        if tk > times[-1] + 1e-6:
            times.append(tk)
            keys.append(np.clip(w * cfg.intensity, 0, 1).astype(np.float32))

    if cfg.speech_s > 0:
        d = cfg.speech_s * scale
        t0, tk = t, t
        vis = list(VISEMES)
        while True:
            tk += rng.uniform(0.7, 1.3) / cfg.syllable_hz * scale
            if tk >= t0 + d - 1e-6:
                break
            if rng.random() < 0.12:
                add(tk, np.zeros(E, np.float32))  # a short pause
            else:
                add(tk, combo(names, VISEMES[vis[rng.integers(len(vis))]], rng.uniform(0.6, 1.0)))
        t = t0 + d
        add(t, np.zeros(E, np.float32))
        segs.append(("speech", t0, t))
    for group, table, dur in (("emotion", EMOTIONS, cfg.emotion_s), ("extreme", EXTREMES, cfg.extreme_s)):
        for nm in (cfg.emotions if group == "emotion" else cfg.extremes):
            d = dur * scale
            w = combo(names, table[nm])
            add(t + 0.3 * d, w)
            add(t + 0.7 * d, 0.95 * w)
            add(t + d, np.zeros(E, np.float32))
            segs.append((f"{group}:{nm}", t, t + d))
            t += d
    if cfg.continuous_s > 0:
        d = cfg.continuous_s * scale
        t0 = t
        stems = ["cheekPuff", "cheekSquint", "browInnerUp", "browOuterUp", "browDown", "mouthSmile", "mouthPucker",
                 "jawOpen", "mouthLeft", "mouthRight", "jawLeft", "jawRight", "mouthFrown"]
        freq = rng.uniform(0.3, 1.2, len(stems))
        phase = rng.uniform(0, 2 * np.pi, len(stems))
        amp = rng.uniform(0.4, 0.8, len(stems))
        n = max(3, int(np.ceil(d * 8)))
        for i in range(1, n + 1):
            tk = t0 + d * i / n
            env = np.sin(np.pi * i / n)  # starts and ends at rest
            vals = env * amp * 0.5 * (1 + np.sin(2 * np.pi * freq * (tk - t0) / max(scale, 1e-6) + phase))
            stem_w = dict(zip(stems, vals))
            # opposite pairs move one way at a time
            for a, b in (("mouthLeft", "mouthRight"), ("jawLeft", "jawRight")):
                s = stem_w[a] - stem_w[b]
                stem_w[a], stem_w[b] = max(s, 0.0), max(-s, 0.0)
            add(tk, combo(names, stem_w))
        t = t0 + d
        segs.append(("continuous", t0, t))
    times_a = np.asarray(times)
    # head pose: its own smooth keys, at rest through the neutral hold
    step = max(cfg.head_key_s * scale, 1e-3)
    hk = np.concatenate([[0.0], np.arange(times_a[1], t + 1e-9, step)])
    if hk[-1] < t - 1e-6:
        hk = np.append(hk, t)
    ha = rng.uniform(-1, 1, (len(hk), 3)) * np.deg2rad(cfg.head_rotation_deg) * np.array([1.0, 0.7, 0.5])
    ht = rng.uniform(-1, 1, (len(hk), 3)) * cfg.head_translation_mm * 1e-3
    ha[:2] = 0
    ht[:2] = 0
    dur = t if n_frames is None else n_frames / cfg.fps
    return Performance(names, times_a, np.stack(keys).astype(np.float32), hk, ha, ht, float(dur), cfg.fps, 0,
                       tuple(segs))
