"""Nothing lost, no tracebacks: run folders carry their kind and refuse to be clobbered,
``--force`` replaces only after removing, a rerun with fewer frames leaves nothing stale, bad input
is one line with exit code 2, outputs respect the umask, and the CLI's interface is consistent.
Real runs: the built-in head's performer (2-3 frames), real RunFolders, real checkpoints."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest

from diffcap import cli
from diffcap.core.runfolder import RunFolder

PERF = ["synth", "performer", "performer_tiny", "--model", "builtin"]


def _digests(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _run(capsys, *argv) -> tuple[int, str]:
    capsys.readouterr()
    rc = cli.main([str(a) for a in argv])
    return rc, capsys.readouterr().err


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("diffcap: error: ") and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def performer(tmp_path_factory):
    """A 3-frame built-in performer made with umask 022 (the file-mode test reads its modes)."""
    out = tmp_path_factory.mktemp("perf") / "perf"
    old = os.umask(0o022)
    try:
        assert cli.main([*PERF, "--out", str(out), "--frames", ":3"]) == 0
    finally:
        os.umask(old)
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_manifest_has_kind_command_and_config_records_frames(performer):
    man = json.loads((performer / "manifest.json").read_text())
    assert man["kind"] == "performer" and man["stage"] == "synth.performer" and man["status"] == "complete"
    assert man["command"] == f"diffcap {' '.join(PERF)} --out {performer} --frames :3"
    assert "\nframes = 3\n" in (performer / "config.toml").read_text()
    assert sorted(p.name for p in (performer / "frames").iterdir()) == ["f0000", "f0001", "f0002"]


def test_outputs_respect_the_umask(performer, tmp_path):
    modes = {p.relative_to(performer).as_posix(): p.stat().st_mode & 0o777 for p in performer.rglob("*") if p.is_file()}
    assert len(modes) > 20 and set(modes.values()) == {0o644}, {k: oct(v) for k, v in modes.items() if v != 0o644}
    from diffcap.core.atomic import write_text

    old = os.umask(0o027)
    try:
        write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o640


def test_another_kind_is_refused_and_left_as_it_was(performer, tmp_path, capsys):
    cap = RunFolder(tmp_path / "cap", "synth.capture", {"spp": 2, "frames": 2}, seed=0)
    (cap / "calibration.yml").write_text("cameras: x\n")
    cap.finish()
    ds = RunFolder(tmp_path / "ds", "dataset.build", {"spp": 4}, seed=0)
    ds.finish()
    before = {d: _digests(d) for d in (tmp_path / "cap", tmp_path / "ds", performer)}
    rc, err = _run(capsys, *PERF, "--out", tmp_path / "cap", "--frames", ":2")
    assert rc == 2 and _one_line(err) == (f"diffcap: error: --out {tmp_path / 'cap'}: holds a capture run, not a "
                                          "performer run; use a new --out (or --force to replace it)")
    rc, err = _run(capsys, "stage", "show", "fastage_small", "--out", performer)
    assert rc == 2 and "holds a performer run, not a stage run" in _one_line(err)
    rc, err = _run(capsys, "train", "tiny", "--data", tmp_path / "ds", "--out", tmp_path / "ds")
    assert rc == 2 and "holds a dataset run, not a training run" in _one_line(err)
    rc, err = _run(capsys, "recover", "geometry", tmp_path / "cap", "--out", tmp_path / "cap")
    assert rc == 2 and "holds a capture run, not a geometry run" in _one_line(err)
    assert {d: _digests(d) for d in before} == before


def test_another_seed_or_config_is_refused(performer, tmp_path, capsys):
    perf = _copy(performer, tmp_path / "perf")
    before = _digests(perf)
    rc, err = _run(capsys, *PERF, "--out", perf, "--frames", ":3", "--seed", "1")
    assert rc == 2 and _one_line(err) == (f"diffcap: error: --out {perf}: holds a performer run with another seed "
                                          "(0 -> 1); rerun with its settings to resume, or use a new --out (or "
                                          "--force to replace it)")
    rc, err = _run(capsys, *PERF, "--out", perf, "--frames", ":2")
    assert rc == 2 and "holds a performer run with another config (frames: 3 -> 2)" in _one_line(err)
    assert _digests(perf) == before


def test_force_removes_the_old_outputs_then_runs(performer, tmp_path, capsys):
    perf = _copy(performer, tmp_path / "perf")
    (perf / "frames" / "f0002" / "stray.txt").write_text("left by hand")
    rc, err = _run(capsys, *PERF, "--out", perf, "--frames", ":2", "--force")
    assert rc == 0, err
    man = json.loads((perf / "manifest.json").read_text())
    assert sorted(p.name for p in (perf / "frames").iterdir()) == ["f0000", "f0001"]
    assert not any(k.startswith("frames/f0002") for k in man["outputs"]) and "\nframes = 2\n" in (perf / "config.toml").read_text()
    assert set(man["outputs"]) | {"manifest.json"} == set(_digests(perf))


def test_force_never_empties_a_folder_that_is_not_a_run_folder(tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    rc, err = _run(capsys, *PERF, "--out", mine, "--frames", ":2", "--force")
    assert rc == 2 and "a non-empty folder that is not a diffcap run folder" in _one_line(err)
    assert (mine / "thesis.tex").read_text() == "precious"


def test_a_rerun_with_fewer_frames_leaves_nothing_stale(tmp_path):
    """A non-resumable stage (geometry, stabilize, validate, ...) rerun into its folder with the same
    config but fewer frames: the old frames and their manifest entries are gone."""
    def run(frames):
        rf = RunFolder(tmp_path / "geo", "recover.geometry", {"views": ["mv08", "mv09"]}, seed=0,
                       extra={"frames": frames})
        for f in frames:
            (rf / f"f{f:04d}.npz").write_bytes(b"%d" % f)
        return rf.finish()

    assert sorted(run([0, 1, 2, 3])) == ["config.toml", "f0000.npz", "f0001.npz", "f0002.npz", "f0003.npz"]
    assert sorted(run([0, 1])) == ["config.toml", "f0000.npz", "f0001.npz"]
    assert sorted(p.name for p in (tmp_path / "geo").iterdir()) == ["config.toml", "f0000.npz", "f0001.npz",
                                                                     "manifest.json"]
    # a resumable stage (capture, recover photometric, train) keeps what is done
    rf = RunFolder(tmp_path / "cap", "synth.capture", {"spp": 2}, seed=0, resumable=True)
    (rf / "f0000.txt").write_text("done")
    rf.finish()
    RunFolder(tmp_path / "cap", "synth.capture", {"spp": 2}, seed=0, resumable=True).finish()
    assert (tmp_path / "cap" / "f0000.txt").read_text() == "done"


@pytest.mark.parametrize("frames, message", [
    ("0", "--frames '0': expected a range A:B (B exclusive); frame 0 alone is --frames 0:1 (a count of frames is >= 1)"),
    ("7", "--frames '7': expected a range A:B (B exclusive); the first 7 frames are --frames :7, frame 7 alone is --frames 7:8"),
    ("-3", "--frames '-3': expected a range A:B (B exclusive)"),
    (":0", "--frames ':0': empty range (B must be greater than A)"),
    ("2:5", "--frames '2:5': synth performer takes frames from 0; give --frames :5"),
    ("a:b", "--frames 'a:b': expected a range A:B of frame indices (B exclusive), e.g. 0:6"),
])
def test_bad_frames_are_one_line(tmp_path, capsys, frames, message):
    rc, err = _run(capsys, *PERF, "--out", tmp_path / "p", f"--frames={frames}")
    assert rc == 2 and _one_line(err) == f"diffcap: error: {message}"
    assert not (tmp_path / "p").exists()


def test_bad_out_paths_are_one_line(tmp_path, capsys):
    f = tmp_path / "a_file"
    f.write_text("x")
    rc, err = _run(capsys, *PERF, "--out", f, "--frames", ":2")
    assert rc == 2 and _one_line(err) == f"diffcap: error: --out {f}: exists and is not a folder"
    rc, err = _run(capsys, *PERF, "--out", f / "sub", "--frames", ":2")
    assert rc == 2 and _one_line(err) == f"diffcap: error: --out {f / 'sub'}: cannot create the folder ({f} is not a folder)"
    assert f.read_text() == "x"


def test_bad_csv_bytes_and_bom(tmp_path, capsys, performer):
    from diffcap.performer.arkit_csv import write_csv
    from diffcap.performer.performance import Performance

    good = tmp_path / "take.csv"
    write_csv(good, Performance.load(performer / "performance.json"))
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + good.read_bytes())
    rc, err = _run(capsys, *PERF, "--out", tmp_path / "a", "--csv", bom)
    assert rc == 0, err
    bad = tmp_path / "bad.csv"
    bad.write_bytes(b"Timecode," + bytes([0xff]) + good.read_bytes()[9:])
    rc, err = _run(capsys, *PERF, "--out", tmp_path / "b", "--csv", bad)
    assert rc == 2 and _one_line(err) == f"diffcap: error: {bad}: line 1: byte 0xff is not UTF-8 text (save the CSV as UTF-8)"
    assert not (tmp_path / "b").exists()


def test_meaningless_config_values_are_one_line(tmp_path, capsys):
    for size in ("0", "7"):
        rc, err = _run(capsys, "validate", tmp_path / "cap", "--recovered", tmp_path / "rec", "--out", tmp_path / "v",
                       "--set", f"merge.size={size}")
        assert rc == 2 and _one_line(err) == (f"diffcap: error: eval/photometric_head.merge: size must lie in "
                                              f"16..16384 texels, got {size}")
    rc, err = _run(capsys, *PERF, "--out", tmp_path / "p", "--set", "fit=squash")
    assert rc == 2 and _one_line(err) == ("diffcap: error: performer_tiny.toml.fit: 'squash' is not one of "
                                          "'compress', 'truncate'")
    for bad, shown in (("loss.tex_sq=-1", "tex_sq=-1.0"), ("loss.rec=nan", "rec=nan")):
        rc, err = _run(capsys, "train", "tiny", "--data", tmp_path / "nodata", "--out", tmp_path / "t", "--set", bad)
        assert rc == 2 and _one_line(err) == f"diffcap: error: train.loss: loss weights must be finite and >= 0: {shown}"
    assert not (tmp_path / "v").exists() and not (tmp_path / "p").exists() and not (tmp_path / "t").exists()


def test_a_foreign_pickle_is_refused_by_infer(tmp_path, capsys):
    import torch

    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    evil = tmp_path / "best.pt"
    torch.save({"model_args": Payload()}, evil)
    rc, err = _run(capsys, "infer", evil, tmp_path, "--out", tmp_path / "inf")
    assert rc == 2 and _one_line(err).startswith(f"diffcap: error: {evil}: refused to load: it holds Python objects "
                                                 "other than tensors and plain data (")
    assert not marker.exists()


def test_version_help_and_demo_only(tmp_path, capsys):
    from diffcap import __version__

    rc = cli.main(["--version"])
    assert rc == 0 and capsys.readouterr().out == f"diffcap {__version__}\n"
    parser = cli.build_parser()
    assert parser.description.endswith("previews).") and "--frames is always a range A:B" in parser.epilog
    subs = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"][0]
    for name, p in subs.choices.items():
        assert p.description and p.description.endswith("."), name
    rc, err = _run(capsys, "demo", "--only", "nosuchstep", "--out", tmp_path / "demo")
    assert rc == 2 and _one_line(err).startswith("diffcap: error: demo --only nosuchstep: the steps are stage, performer,")
    assert not (tmp_path / "demo").exists()
    rc, err = _run(capsys, "synth", "check", tmp_path / "nothing")
    assert rc == 2


def test_a_runtime_note_is_documentation_not_config(tmp_path):
    """A protocol's measured-runtime note is not written into its run's config.toml, so updating
    the note in eval/ leaves a finished or resumable protocol folder acceptable; a real config
    change is still refused."""
    import dataclasses

    from diffcap.core.runfolder import config_matches
    from diffcap.evaluation.protocol import load_protocol

    cfg = load_protocol("tiny")
    assert cfg.runtime_note  # the shipped preset carries a note
    rf = RunFolder(tmp_path / "p", "evaluation", cfg, cfg.seed, resumable=True)
    assert "runtime_note" not in (rf.path / "config.toml").read_text()
    assert config_matches(rf.path, dataclasses.replace(cfg, runtime_note="measured again: 1 min"))
    RunFolder(tmp_path / "p", "evaluation", dataclasses.replace(cfg, runtime_note="other"), cfg.seed, resumable=True)
    assert not config_matches(rf.path, dataclasses.replace(cfg, seed=cfg.seed + 1, runtime_note=""))
    assert not config_matches(rf.path, dataclasses.replace(cfg, name="other"))


def test_a_folder_written_before_a_field_existed_still_resumes(tmp_path):
    """A stored config that lacks a field which declares what its absence means (``loss.tex_sq``:
    L1 alone) reads as that: it resumes when the new config means the same and is refused when it
    does not. A missing field without that declaration is refused even when the new config keeps
    its default (``schedule.stage3_expression``'s default is not what the code did before it
    existed). A stored documentation field (a protocol's old runtime note) is ignored; a stored key
    no config knows is refused."""
    import dataclasses
    import tomllib

    import tomli_w

    from diffcap.asset.train import TrainConfig
    from diffcap.core.config import from_dict
    from diffcap.core.errors import ConfigError
    from diffcap.core.runfolder import config_matches

    cfg = from_dict(TrainConfig, {"seed": 0})
    assert cfg.loss.tex_sq == 0.0
    rf = RunFolder(tmp_path / "t", "asset.train", cfg, cfg.seed, resumable=True)
    stored = tomllib.loads((rf.path / "config.toml").read_text())
    del stored["loss"]["tex_sq"]
    (rf.path / "config.toml").write_text(tomli_w.dumps(stored))
    assert config_matches(rf.path, cfg)
    RunFolder(tmp_path / "t", "asset.train", cfg, cfg.seed, resumable=True)  # resumes
    (rf.path / "config.toml").write_text(tomli_w.dumps(stored))
    other = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, tex_sq=1.0))
    assert not config_matches(rf.path, other)
    with pytest.raises(ConfigError, match="tex_sq"):
        RunFolder(tmp_path / "t", "asset.train", other, cfg.seed, resumable=True)
    older = tomllib.loads(tomli_w.dumps(stored))
    del older["schedule"]["stage3_expression"]
    (rf.path / "config.toml").write_text(tomli_w.dumps(older))
    assert not config_matches(rf.path, cfg)
    with pytest.raises(ConfigError, match="stage3_expression"):
        RunFolder(tmp_path / "t", "asset.train", cfg, cfg.seed, resumable=True)

    from diffcap.evaluation.protocol import load_protocol

    pcfg = load_protocol("tiny")
    rf = RunFolder(tmp_path / "p", "evaluation", pcfg, pcfg.seed, resumable=True)
    stored = tomllib.loads((rf.path / "config.toml").read_text())
    (rf.path / "config.toml").write_text(tomli_w.dumps({**stored, "runtime_note": "an old note"}))
    assert config_matches(rf.path, pcfg)
    (rf.path / "config.toml").write_text(tomli_w.dumps({**stored, "no_such_key": 1}))
    assert not config_matches(rf.path, pcfg)
    with pytest.raises(ConfigError, match="no_such_key"):
        RunFolder(tmp_path / "p", "evaluation", pcfg, pcfg.seed, resumable=True)


def test_run_difference_names_each_kind_of_difference(tmp_path):
    """The one same-run query (RunFolder's resume check, the protocol's reuse check) names the
    first difference: config, seed, inputs, a damaged or missing config.toml."""
    from diffcap.core.errors import ConfigError
    from diffcap.core.runfolder import RunFolder, config_difference_of, config_mismatch, run_difference, sha256_file

    src = tmp_path / "in.csv"
    src.write_text("a\n")
    r = tmp_path / "r"
    RunFolder(r, "synth.performer", {"frames": 3}, seed=0, inputs={"csv": src}).finish()

    def sums():
        return {"csv": {"sha256": sha256_file(src)}}

    assert run_difference(r, {"frames": 3}, 0, sums()) == ""
    assert run_difference(r, {"frames": 2}, 0) == "another config (frames: 3 -> 2)"
    # the callers' queries: the bare keys, from the same comparison
    assert config_difference_of(r, {"frames": 2}) == "frames: 3 -> 2"
    assert config_mismatch(r, {"frames": 2}) == "another config (frames: 3 -> 2)"
    assert config_difference_of(r, {"frames": 3}) == config_mismatch(r, {"frames": 3}) == ""
    views = [f"hs{k:02d}" for k in range(30)]  # a long value is cut: the error stays one readable line
    assert config_difference_of(r, {"frames": 3, "views": views}) == f"views: '(unset)' -> {repr(views)[:57]}..."
    assert run_difference(r, {"frames": 3}, 1) == "another seed (0 -> 1)"
    assert run_difference(r, {"frames": 3}) == ""  # no seed given: not checked
    src.write_text("b\n")
    assert run_difference(r, {"frames": 3}, 0, sums()) == "other inputs (csv changed)"
    (r / "config.toml").write_text("frames = [\n")
    assert run_difference(r, {"frames": 3}).startswith("an unreadable config.toml (")
    assert config_mismatch(r, {"frames": 3}) == run_difference(r, {"frames": 3})
    with pytest.raises(ConfigError, match=r"holds a performer run with an unreadable config.toml \("):
        RunFolder(r, "synth.performer", {"frames": 3}, seed=0)
    (r / "config.toml").unlink()
    assert run_difference(r, {"frames": 3}) == config_mismatch(r, {"frames": 3}) == "no config.toml"
    with pytest.raises(ConfigError, match=r"holds a performer run with no config.toml; use a new --out"):
        RunFolder(r, "synth.performer", {"frames": 3}, seed=0)
    assert run_difference(tmp_path / "new", {"frames": 3}) == ""
    from diffcap.core.runfolder import prepare_out

    prepare_out(r, "synth.performer", force=True)  # --force: the folder is to be replaced, nothing refuses
    assert config_mismatch(r, {"frames": 2}) == ""
