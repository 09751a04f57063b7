"""Every example of the hostile-input report, as a regression test: refused with one line (exit 2,
inputs unchanged, nothing written), or working where it is legitimate."""

from __future__ import annotations

import json
import os
import signal
import stat
from pathlib import Path

import cv2
import numpy as np
import pytest

from flowverify.cli import main

from hostile import assert_refused, eval_world, image_world, snapshot, verify_args


@pytest.fixture
def ev(tmp_path):
    return eval_world(tmp_path)


@pytest.fixture
def world(tmp_path):
    return image_world(tmp_path)


def _thresholds(ev) -> Path:
    """A thresholds file from calibrate on the eval world."""
    args = ["calibrate", "--gt", ev / "gt.json", "--dets", ev / "dets.json"]
    args += ["--score", f"{ev}/FPrec.json:0.5", "--target-precision", "0.3", "-o", ev / "T.json"]
    assert main([str(a) for a in args]) == 0
    return ev / "T.json"


# --- outputs that would overwrite inputs, or each other -----------------------------------------

OVERWRITES = [
    # simobj's score file onto its detections
    ["simobj", "{d}/dets.json", "-o", "{d}/dets.json"],
    # rerank onto one of its score files
    ["rerank", "{d}/dets.json", "--score", "{d}/FPrec.json:0.9", "-o", "{d}/FPrec.json"],
    # the PR plot onto the ground truth
    ["evaluate", "{d}/gt.json", "{d}/dets.json", "--pr-plot", "{d}/gt.json"],
    # tune's best setting onto the ground truth
    ["tune", "{d}/gt.json", "{d}/dets.json", "--score", "{d}/FPrec.json", "--csv", "{d}/g.csv",
     "-o", "{d}/gt.json"],
    # calibrate onto the detections
    ["calibrate", "--gt", "{d}/gt.json", "--dets", "{d}/dets.json", "-o", "{d}/dets.json"],
    # a link to an input is the input
    ["simobj", "{d}/link.json", "-o", "{d}/dets.json"],
    # two outputs of one command on one path
    ["tune", "{d}/gt.json", "{d}/dets.json", "--score", "{d}/FPrec.json", "--csv", "{d}/x",
     "-o", "{d}/x"],
    ["ablate", "{d}/gt.json", "{d}/dets.json", "--score", "{d}/FPrec.json:0.5", "--md", "{d}/x",
     "--csv", "{d}/./x"],
]  # fmt: skip


@pytest.mark.parametrize("argv", OVERWRITES)
def test_an_output_never_overwrites_an_input_or_another_output(ev, capsys, argv):
    (ev / "link.json").symlink_to(ev / "dets.json")
    assert_refused(main, [a.format(d=ev) for a in argv], capsys, ev)


def test_apply_onto_its_thresholds_file(ev, capsys):
    t = _thresholds(ev)
    capsys.readouterr()
    argv = ["apply", t, "--dets", ev / "dets.json", "--score", ev / "FPrec.json", "-o", t]
    assert_refused(main, argv, capsys, ev, "would overwrite the input")


def test_show_onto_its_detections(world, capsys):
    argv = verify_args(world)[:-4]  # without --jobs and --out-dir
    argv[0] = "show"
    argv += ["--ids", "0", "-o", str(world / "dets.json")]
    assert_refused(main, argv, capsys, world, "would overwrite the input")


@pytest.mark.parametrize("ids", ["", ",", ",,"])
def test_show_of_no_detection(world, capsys, ids):
    argv = verify_args(world)[:-4]  # without --jobs and --out-dir
    argv[0] = "show"
    argv += ["--ids", ids, "-o", str(world / "sheet.png")]
    assert_refused(main, argv, capsys, world, "no detection ids given")


def test_show_of_an_unknown_detection_before_the_model(world, capsys, monkeypatch):
    from flowverify.verify import verifier

    monkeypatch.setattr(verifier, "Verifier", lambda *a, **k: pytest.fail("loaded the matcher"))
    argv = verify_args(world)[:-4]
    argv[0] = "show"
    argv += ["--ids", "0,99", "-o", str(world / "show.png")]
    assert_refused(main, argv, capsys, world, "no detection with id '99'")


def test_verify_out_dir_holding_an_input(world, capsys):
    assert_refused(main, verify_args(world, out_dir=world), capsys, world, "lies in this output")


# --- write failures are found before the work ---------------------------------------------------

WRITE_FAILURES = [
    # -o names a folder
    (["simobj", "{d}/dets.json", "-o", "{d}"], "is a folder"),
    # a file where a folder should be
    (["simobj", "{d}/dets.json", "-o", "{d}/gt.json/s.json"], "is a file, not a folder"),
    # a place nobody can write
    (["simobj", "{d}/dets.json", "-o", "/proc/flowverify/s.json"], "cannot write"),
    # tune finds out before its grid search and before its CSV
    (["tune", "{d}/gt.json", "{d}/dets.json", "--score", "{d}/FPrec.json", "--csv", "{d}/g.csv",
      "-o", "{d}"], "is a folder"),
    (["evaluate", "{d}/gt.json", "{d}/dets.json", "--pr-plot", "{d}/FPrec.json/pr.png"],
     "is a file"),
]  # fmt: skip


@pytest.mark.parametrize(("argv", "message"), WRITE_FAILURES)
def test_unwritable_outputs_are_refused_before_the_work(ev, capsys, argv, message):
    assert_refused(main, [a.format(d=ev) for a in argv], capsys, ev, message)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder")
def test_a_read_only_folder_is_refused(ev, capsys):
    ro = ev / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        argv = ["simobj", ev / "dets.json", "-o", ro / "s.json"]
        assert_refused(main, argv, capsys, ev, "cannot write")
    finally:
        ro.chmod(0o700)


def test_verify_out_dir_that_is_a_file_or_holds_other_files(world, capsys):
    (world / "notes.txt").write_text("mine")
    assert_refused(
        main, verify_args(world, out_dir=world / "notes.txt"), capsys, world, "is a file"
    )
    other = world / "mine"
    other.mkdir()
    (other / "thesis.tex").write_text("do not delete")
    assert_refused(main, verify_args(world, out_dir=other), capsys, world, "does not write")


# --- malformed input is refused in one line -----------------------------------------------------


def _edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


COCO_EDITS = {
    # an images entry without file_name
    "no file_name": (lambda c: c["images"][0].pop("file_name"), "'file_name'"),
    # file_name null
    "null file_name": (lambda c: c["images"][0].update(file_name=None), "'file_name'"),
    # the same image twice
    "duplicate image": (lambda c: c["images"].append(dict(c["images"][0])), "duplicate image"),
    # ids 1 and "1"
    "mixed id types": (
        lambda c: c["images"].append({"id": "2", "file_name": "scene.png"}),
        "one id type",
    ),
    # the file says 200 x 100, the image is 96 x 64: boxes would be in the wrong frame
    "wrong size": (lambda c: c["images"][0].update(width=200, height=100), "wrong frame"),
}


@pytest.mark.parametrize("case", sorted(COCO_EDITS))
def test_verify_refuses_a_bad_coco_images_file(world, capsys, case):
    edit, message = COCO_EDITS[case]
    _edit_json(world / "images.json", edit)
    assert_refused(main, verify_args(world), capsys, world, message)


def test_coco_holding_a_list(world, capsys):
    (world / "list.json").write_text("[1, 2]")
    assert_refused(main, verify_args(world, coco="list.json"), capsys, world, "JSON object")
    argv = ["detect", "--objects", world / "objects.json", "--coco", world / "list.json"]
    argv += ["--image-root", world, "-o", world / "d.json"]
    assert_refused(main, argv, capsys, world, "JSON object")


def test_deeply_nested_json(ev, capsys):
    (ev / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    assert_refused(main, ["simobj", ev / "deep.json", "-o", ev / "s.json"], capsys, ev, "nested")


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("category_id", 10**30, "'category_id' must be in"),  # would overflow int64
        ("category_id", True, "must be an integer"),  # a boolean is not an id
        ("score", "RAW 1e400", "finite"),  # JSON's 1e400 parses as inf
        ("id", "0", "one id type"),  # 2823 and "2823" in one file
        ("image_id", [1], "int or a string"),
    ],
)
def test_detections_ids_and_numbers(ev, capsys, field, value, message):
    dets = json.loads((ev / "dets.json").read_text())
    dets[1][field] = value
    (ev / "bad.json").write_text(json.dumps(dets).replace('"RAW 1e400"', "1e400"))
    argv = ["rerank", ev / "bad.json", "--score", f"{ev}/FPrec.json:0.5", "-o", ev / "r.json"]
    assert_refused(main, argv, capsys, ev, message)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda g: g["annotations"][0].update(iscrowd="yes"), "'iscrowd' must be 0 or 1"),
        (lambda g: g["annotations"][0].update(category_id=10**30), "'category_id' must be in"),
        (lambda g: g["categories"].append(dict(g["categories"][0])), "duplicate category"),
        (lambda g: g["images"].append(dict(g["images"][0], id=5)), "one id type"),
    ],
)
def test_ground_truth_fields(ev, capsys, edit, message):
    _edit_json(ev / "gt.json", edit)
    assert_refused(main, ["evaluate", ev / "gt.json", ev / "dets.json"], capsys, ev, message)


def test_verify_config_with_a_bad_value_is_refused_before_any_work(world, capsys, monkeypatch):
    from flowverify.verify import objects

    def no_models(*a, **k):  # the refusal must come before templates or models are loaded
        raise AssertionError("loaded objects before refusing the config")

    monkeypatch.setattr(objects, "load_objects", no_models)
    for config, message in [
        ({"thresholds": {"FColor": "high"}}, "threshold of FColor"),
        ({"color": "high"}, "unknown verify settings"),
        ({"checks": {"FRigid": {"method": "ransac9"}}}, "unknown FRigid method"),
        # (SIFT's shipped decision is the pass rule: a probability's setting conflicts)
        ({"decisions": {"relative-2026": {"min_probability": 0.3}}}, "is given but 'decision'"),
        ({"thresholds": {"FColor": 2}}, "threshold of FColor"),
        ({"refine_top_k": 0}, "'refine_top_k'"),
        ({"rival_refine_top_k": -1}, "'rival_refine_top_k'"),
        ({"rival_top_k": 0}, "'rival_top_k'"),
    ]:
        (world / "c.json").write_text(json.dumps(config))
        argv = [*verify_args(world), "--config", str(world / "c.json")]
        assert "c.json" in assert_refused(main, argv, capsys, world, message)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["detect", "--threads", "0"], "--threads"),
        (["detect", "--top-k", "-1"], "--top-k"),
        (["detect", "--viewpoints", "0"], "--viewpoints"),
        (["detect", "--viewpoints", "3"], "--viewpoints must be in 1..2"),
    ],
)
def test_detect_options(world, capsys, argv, message):
    base = ["--objects", world / "objects.json", "--coco", world / "images.json"]
    base += ["--image-root", world, "-o", world / "d.json"]
    assert_refused(main, [*argv, *base], capsys, world, message)


@pytest.mark.parametrize(("viewpoints", "message"), [("0", ">= 1"), ("20", "in 1..2")])
def test_verify_viewpoints_out_of_range(world, capsys, viewpoints, message):
    argv = [*verify_args(world), "--viewpoints", viewpoints]
    assert_refused(main, argv, capsys, world, message)


def test_simobj_viewpoints_bounded(ev, capsys):
    argv = ["simobj", ev / "dets.json", "--viewpoints", "100000000", "-o", ev / "s.json"]
    assert_refused(main, argv, capsys, ev, "--viewpoints")


def test_a_huge_box_is_refused_before_any_crop(world, capsys):
    _edit_json(world / "dets.json", lambda d: d[0].update(bbox=[0, 0, 20000, 20000]))
    assert_refused(main, verify_args(world), capsys, world, "times the 96 x 64 image")


def test_a_huge_box_is_not_cropped_by_the_library():
    from flowverify.verify.crop import CropError, square_crop

    with pytest.raises(CropError, match="times the"):
        square_crop(np.zeros((64, 96, 3), np.uint8), [0, 0, 20000, 20000])


def test_an_image_above_the_pixel_limit_is_refused_from_its_header(tmp_path, monkeypatch):
    from flowverify import io
    from flowverify.errors import InputError

    cv2.imwrite(str(tmp_path / "big.png"), np.zeros((200, 300, 3), np.uint8))
    monkeypatch.setattr(io, "MAX_PIXELS", 200 * 300 - 1)
    monkeypatch.setattr(io.cv2, "imread", lambda *a: pytest.fail("decoded before refusing"))
    with pytest.raises(InputError, match="above the limit"):
        io.read_image(tmp_path / "big.png")


def test_templates_none_of_the_detections_objects(world, capsys):
    _edit_json(world / "dets.json", lambda d: [r.update(category_id=9) for r in d])
    assert_refused(main, verify_args(world), capsys, world, "none of the 3 detections")


# --- thresholds files -------------------------------------------------------------------------

TAMPERED = {
    "certified as a string": (lambda t: t.update(certified="false"), "'certified'"),
    "level out of range": (lambda t: t["rule"].update(level=10**6), "'rule.level'"),
    "cuts not decreasing": (lambda t: t["family"].update(cuts=[0.1, 0.5]), "strictly decreasing"),
    "max per image 0": (lambda t: t["family"].update(max_per_image=0), "max_per_image"),
    "threshold a string": (lambda t: t["criteria"][0].update(threshold="0.5"), "'threshold'"),
    "unknown key": (lambda t: t.update(accept_all=True), "unknown keys"),
    "weights missing": (lambda t: t["p_correct"].pop("weights"), "'p_correct'"),
    "std zero": (lambda t: t["p_correct"].update(std=[0.0] * 3), "'p_correct.std"),
    "cat id huge": (lambda t: t.update(cat_ids=[10**30]), "'cat_ids[0]'"),
    "criteria not a list": (lambda t: t.update(criteria={"FPrec": 0.5}), "'criteria'"),
    # a target every rule meets
    "target precision 0": (lambda t: t.update(target_precision=0), "'target_precision' must be in"),
    "target a string": (lambda t: t.update(target_precision="0.95"), "'target_precision' must be"),
    "delta 1": (lambda t: t.update(delta=1.0), "'delta' must be in (0, 1)"),
    # no class to accept detections of
    "cat ids empty": (lambda t: t.update(cat_ids=[]), "'cat_ids' must be a list of at least 1"),
    "cat ids repeat": (lambda t: t.update(cat_ids=[1, 1]), "'cat_ids' repeat"),
    "max per image huge": (
        lambda t: t["family"].update(max_per_image=10**12),
        "'family.max_per_image' must be in",
    ),
    # the rule's words restate the family's parameters
    "rule max per image 0": (lambda t: t["rule"].update(max_per_image=0), "'rule.max_per_image'"),
    "rule cut set": (lambda t: t["rule"].update(min_detector_score=0.5), "'rule.min_detector"),
    "level without a certificate": (lambda t: t["rule"].update(level=3), "'rule.level'"),
    "bound unknown": (lambda t: t.update(bound="chernoff"), "'bound' must be one of"),
    "starts beyond the levels": (lambda t: t.update(starts=10**6), "'starts' must be in"),
    "seed negative": (lambda t: t.update(seed=-1), "'seed'"),
    "calibration precision 2": (
        lambda t: t["calibration"].update(precision=2.0),
        "'calibration.precision'",
    ),
    "config unknown key": (lambda t: t["config"].update(cat_ids=[1]), "'config' has unknown"),
}


def _certified(t: dict, level: int = 3) -> None:
    """The thresholds as if calibration had certified ``level`` (verified and detector score
    >= the level's cut), its rule's words to match."""
    cuts = t["family"]["cuts"]
    t.update(certified=True, best_certifiable_precision=0.3)
    t["rule"] = {"verified_only": level < len(cuts), "min_detector_score": cuts[level % len(cuts)],
                 "max_per_image": t["family"]["max_per_image"], "level": level}  # fmt: skip


CERTIFIED_TAMPERED = {
    "level past the family": (lambda t: t["rule"].update(level=202), "'rule.level' must be in"),
    "no level": (lambda t: t["rule"].update(level=-1), "'rule.level' must be in [0"),
    "cut of another level": (
        lambda t: t["rule"].update(min_detector_score=t["family"]["cuts"][4]),
        "'rule.min_detector_score'",
    ),
    "verified only as 1": (lambda t: t["rule"].update(verified_only=1), "'rule.verified_only'"),
    "fewer cuts than the level": (
        lambda t: t["family"].update(cuts=t["family"]["cuts"][:1]),
        "'rule.level' must be in [0, 1]",
    ),
}


@pytest.mark.parametrize("case", sorted(TAMPERED))
def test_apply_refuses_a_tampered_thresholds_file(ev, capsys, case):
    t = _thresholds(ev)
    capsys.readouterr()
    edit, message = TAMPERED[case]
    _edit_json(t, edit)
    assert_refused(main, _apply(ev, t), capsys, ev, message)


@pytest.mark.parametrize("case", sorted(CERTIFIED_TAMPERED))
def test_apply_refuses_a_tampered_certified_file(ev, capsys, case):
    t = _thresholds(ev)
    _edit_json(t, _certified)
    assert main(_apply(ev, t)) == 0  # the certified file is applied
    (ev / "a.json").unlink()
    capsys.readouterr()
    edit, message = CERTIFIED_TAMPERED[case]
    _edit_json(t, edit)
    assert_refused(main, _apply(ev, t), capsys, ev, message)


def _apply(ev, t) -> list[str]:
    return [str(a) for a in ("apply", t, "--dets", ev / "dets.json", "--score",
                             ev / "FPrec.json", "-o", ev / "a.json")]  # fmt: skip


def test_apply_of_an_untampered_file_works(ev, capsys):
    assert main(_apply(ev, _thresholds(ev))) == 0
    assert len(json.loads((ev / "a.json").read_text())) == len(
        json.loads((ev / "dets.json").read_text())
    )


# --- options that were silently wrong -----------------------------------------------------------

CAL = ["calibrate", "--gt", "{d}/gt.json", "--dets", "{d}/dets.json", "-o", "{d}/t.json"]
OPTIONS = [
    (["rerank", "{d}/dets.json", "--score", "{d}/FPrec.json:nan", "-o", "{d}/r.json"], "got nan"),
    (["ablate", "{d}/gt.json", "{d}/dets.json", "--score", "{d}/FPrec.json:-nan"], "got nan"),
    # a thresholds file holds finite thresholds (JSON has no inf)
    ([*CAL, "--score", "{d}/FPrec.json:inf"], "finite"),
    ([*CAL, "--starts", "0"], "--starts"),
    ([*CAL, "--starts", "-1"], "--starts"),
    ([*CAL, "--starts", "1000"], "starts must be in 1..202"),
    ([*CAL, "--cuts", "1.5,-1"], "outside the detector scores"),
    ([*CAL, "--cuts", "0.5,0.5"], "repeated"),
    ([*CAL, "--delta", "0"], "--delta"),
    (["evaluate", "{d}/gt.json", "{d}/dets.json", "--iou", "nan"], "--iou"),
    (["evaluate", "{d}/gt.json", "{d}/dets.json", "--max-dets", "0"], "--max-dets"),
    (["tune", "{d}/gt.json", "{d}/dets.json", "--score", "{d}/FPrec.json", "--grid", "0,nan",
      "--csv", "{d}/g.csv", "-o", "{d}/b.json"], "finite"),
    (["ablate", "{d}/gt.json", "{d}/dets.json", "--score", "{d}/FPrec.json:0.5", "--jobs", "0"],
     "--jobs"),
    # a grid of 1001 x 1001 settings would be listed whole before the search
    (["tune", "{d}/gt.json", "{d}/dets.json", "--score", "{d}/FPrec.json", "--score",
      "{d}/b/FPrec2.json", "--grid", ",".join(map(str, range(1001))), "--csv",
      "{d}/g.csv", "-o", "{d}/b.json"], "1002001 settings"),
]  # fmt: skip


@pytest.mark.parametrize(("argv", "message"), OPTIONS)
def test_options_out_of_range_are_refused(ev, capsys, argv, message):
    assert_refused(main, [a.format(d=ev) for a in argv], capsys, ev, message)


# --- enrolment ----------------------------------------------------------------------------------


def _photo(path: Path, size=(80, 100)) -> Path:
    img = np.full((*size, 3), 235, np.uint8)
    img[20:60, 25:75] = (40, 90, 160)
    cv2.imwrite(str(path), img)
    return path


def test_enroll_refusals(tmp_path, capsys):
    out = tmp_path / "objects.json"
    good = _photo(tmp_path / "good.png")
    assert main(["enroll", "--out", str(out), "mug", str(good)]) == 0
    capsys.readouterr()
    cv2.imwrite(str(tmp_path / "dot.png"), np.zeros((1, 1, 3), np.uint8))
    cases = [
        (["mug", good], "already enrolled"),  # an existing name is not replaced silently
        (["", good], "object name"),  # an empty name
        (["../escape", good], "object name"),  # a name that is a path
        (["dot", tmp_path / "dot.png"], "at least 16 x 16"),  # a 1 x 1 photo (cv2 assertion)
        (["two", good, tmp_path / "missing.png"], "cannot read image"),  # no mask left behind
    ]
    for args, message in cases:
        assert_refused(main, ["enroll", "--out", out, *args], capsys, tmp_path, message)
    assert main(["enroll", "--out", str(out), "--replace", "mug", str(good)]) == 0


# --- partial outputs ----------------------------------------------------------------------------


def test_tune_writes_neither_file_when_one_cannot_be_written(ev, capsys):
    (ev / "dir").mkdir()
    argv = ["tune", ev / "gt.json", ev / "dets.json", "--score", ev / "FPrec.json"]
    assert_refused(main, [*argv, "--csv", ev / "g.csv", "-o", ev / "dir"], capsys, ev)


def test_a_verify_rerun_replaces_the_folder_as_a_whole(world, capsys):
    out = world / "out"
    assert main([*verify_args(world), "--all-scores"]) == 0
    assert (out / "SMatches.json").exists()
    assert main(verify_args(world)) == 0  # verdict mode writes no score files
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "verified.json"]
    assert not [p for p in world.iterdir() if p.name.startswith(".out.")]  # no stage left


def test_an_interrupted_write_leaves_the_old_folder(world, capsys, monkeypatch):
    from flowverify.formats import scores

    out = world / "out"
    assert main([*verify_args(world), "--all-scores"]) == 0
    before = snapshot(out)
    calls = []

    def interrupted(path, dets, values):
        calls.append(path)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(path, dets, values)

    real = scores.write_scores
    monkeypatch.setattr(scores, "write_scores", interrupted)
    monkeypatch.setattr("flowverify.formats.write_scores", interrupted)
    capsys.readouterr()
    assert main([*verify_args(world), "--all-scores"]) == 130
    err = capsys.readouterr().err  # the progress line, then one line for the interrupt
    assert err.endswith("\nflowverify: interrupted\n") and "Traceback" not in err
    assert snapshot(out) == before  # the old results, whole
    assert not [p for p in world.iterdir() if p.name.startswith(".out.")]


def test_ctrl_c_is_one_line_and_exit_130(ev, capsys, monkeypatch):
    from flowverify.evaluate import CocoEvaluator

    def interrupted(self, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(CocoEvaluator, "evaluate", interrupted)
    assert main(["evaluate", str(ev / "gt.json"), str(ev / "dets.json")]) == 130
    assert capsys.readouterr().err == "flowverify: interrupted\n"


def test_forked_workers_ignore_ctrl_c(capsys):
    assert main(["simobj", "--iou", "2", "x", "-o", "y"]) == 2  # main installs the fork hook
    pid = os.fork()
    if pid == 0:  # the child: SIGINT must be ignored
        os._exit(0 if signal.getsignal(signal.SIGINT) == signal.SIG_IGN else 1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_outputs_honour_the_umask(ev, mask):
    old = os.umask(mask)
    try:
        assert main(["simobj", str(ev / "dets.json"), "-o", str(ev / "s.json")]) == 0
    finally:
        os.umask(old)
    assert stat.S_IMODE((ev / "s.json").stat().st_mode) == 0o666 & ~mask


def test_a_staged_folder_honours_the_umask(tmp_path):
    from flowverify.formats.outputs import staged_dir

    old = os.umask(0o027)
    try:
        with staged_dir(tmp_path / "r") as stage:
            (stage / "a").write_text("x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "r").stat().st_mode) == 0o750


def test_a_library_error_still_shows_its_traceback(ev, monkeypatch):
    from flowverify.verify import simobj

    monkeypatch.setattr(simobj, "simobj_scores", lambda *a, **k: 1 / 0)
    monkeypatch.setattr("flowverify.verify.simobj_scores", lambda *a, **k: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        main(["simobj", str(ev / "dets.json"), "-o", str(ev / "s.json")])


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"top_k": "10"}, "'top_k' must be an integer"),
        ({"viewpoints": 5}, "'viewpoints' must be a list"),  # was a TypeError in tuple()
        ({"viewpoints": [0, 3]}, "'viewpoints' must be in"),
        ({"grids": {"FColor": [0.5, float("nan")]}}, "NaN"),  # written as NaN: not JSON
        ({"grids": {"Colour": [0.5]}}, "unknown test"),
        ({"jobs": 0}, "'jobs'"),
    ],
)
def test_experiment_settings_are_checked_before_any_stage(tmp_path, capsys, settings, message):
    (tmp_path / "cfg.json").write_text(json.dumps(settings))
    argv = ["experiment", "--config", tmp_path / "cfg.json", "--out", tmp_path / "run"]
    assert_refused(main, argv, capsys, tmp_path, message)


# --- boxes of absurd size -----------------------------------------------------------------------

EVERY_READER_OF_BOXES = [
    ["evaluate", "{d}/gt.json", "{d}/dets.json"],
    ["simobj", "{d}/dets.json", "-o", "{d}/s.json"],
    ["rerank", "{d}/dets.json", "--score", "{d}/FPrec.json:0.5", "-o", "{d}/r.json"],
    ["tune", "{d}/gt.json", "{d}/dets.json", "--score", "{d}/FPrec.json", "--csv", "{d}/g.csv",
     "-o", "{d}/b.json"],
    ["calibrate", "--gt", "{d}/gt.json", "--dets", "{d}/dets.json", "-o", "{d}/t.json"],
]  # fmt: skip


@pytest.mark.parametrize("argv", EVERY_READER_OF_BOXES, ids=lambda a: a[0])
@pytest.mark.parametrize(
    "bbox",
    [
        [0, 0, 1e200, 1e200],  # finite, but its area overflows to inf
        [1e308, 1e308, 1e308, 1e308],  # its far corner is inf
        [2e6, 10, 20, 20],  # a million pixels beyond any real image
        [-5e6, 10, 20, 20],  # ... on the other side of the origin
    ],
)
def test_a_detection_box_of_absurd_size_is_refused(ev, capsys, argv, bbox):
    _edit_json(ev / "dets.json", lambda d: d[3].update(bbox=bbox))
    err = assert_refused(main, [a.format(d=ev) for a in argv], capsys, ev, "'bbox'")
    assert "dets.json: entry 3" in err


def test_a_ground_truth_box_of_absurd_size_is_refused(ev, capsys):
    _edit_json(ev / "gt.json", lambda g: g["annotations"][0].update(bbox=[0, 0, 1e200, 1e200]))
    err = assert_refused(main, ["evaluate", ev / "gt.json", ev / "dets.json"], capsys, ev, "1e+06")
    assert "annotations entry 0" in err


def test_boxes_outside_the_stated_image_size_still_count(ev, capsys):
    """A ground-truth box and its detection at x = 5,000 on a 640 x 480 image (as in the published
    W-RGBD ground truth): matched as a true positive, not refused."""
    from flowverify.evaluate import CocoEvaluator
    from flowverify.formats import load_detections, load_ground_truth

    far = [5000.0, 3000.0, 100.0, 80.0]

    def move(g):
        g["annotations"][0].update(bbox=far, area=8000.0, iscrowd=0)

    _edit_json(ev / "gt.json", move)
    gt = load_ground_truth(ev / "gt.json")
    ann = gt.dataset["annotations"][0]
    dets = [dict(id=0, image_id=ann["image_id"], category_id=ann["category_id"], bbox=far,
                 score=1.0)]  # fmt: skip
    (ev / "far.json").write_text(json.dumps(dets))
    flags = CocoEvaluator(gt, load_detections(ev / "far.json", gt)).match(np.ones(1))
    assert flags.tp.tolist() == [True]
    assert main(["evaluate", str(ev / "gt.json"), str(ev / "far.json")]) == 0


# --- legitimate inputs that were refused ---------------------------------------------------------


@pytest.mark.parametrize(("threshold", "passing"), [("-inf", "all"), ("inf", "none")])
def test_an_infinite_rerank_threshold_accepts_every_or_none(ev, capsys, threshold, passing):
    argv = [
        "rerank",
        ev / "dets.json",
        "--score",
        f"{ev}/FPrec.json:{threshold}",
        "-o",
        ev / "r.json",
    ]
    assert main([str(a) for a in argv]) == 0
    verified = [r["verified"] for r in json.loads((ev / "r.json").read_text())]
    assert verified == [passing == "all"] * len(verified)
    argv = ["ablate", ev / "gt.json", ev / "dets.json", "--score", f"{ev}/FPrec.json:{threshold}"]
    assert main([str(a) for a in argv]) == 0
    assert f"FPrec > {threshold}" in capsys.readouterr().out


# --- truncated images ---------------------------------------------------------------------------


def _jpeg(progressive: bool = False, exif_thumbnail: bool = False) -> bytes:
    """A 64 x 96 textured JPEG (baseline or progressive), optionally with an APP1 segment that
    holds a whole small JPEG, as an EXIF thumbnail does (its end-of-image marker is not the
    file's)."""
    import io as bytes_io

    from PIL import Image

    buf = bytes_io.BytesIO()
    Image.fromarray(_texture_rgb((64, 96))).save(buf, "JPEG", quality=90, progressive=progressive)
    data = buf.getvalue()
    if exif_thumbnail:
        thumb = cv2.imencode(".jpg", np.full((8, 8, 3), 90, np.uint8))[1].tobytes()
        body = b"Exif\x00\x00" + thumb
        data = data[:2] + b"\xff\xe1" + (len(body) + 2).to_bytes(2, "big") + body + data[2:]
    return data


def _texture_rgb(shape) -> np.ndarray:
    rng = np.random.default_rng(5)
    small = rng.integers(0, 255, (shape[0] // 4, shape[1] // 4, 3), dtype=np.uint8)
    return cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


@pytest.mark.parametrize("progressive", [False, True], ids=["baseline", "progressive"])
@pytest.mark.parametrize("exif_thumbnail", [False, True], ids=["", "thumbnail"])
@pytest.mark.parametrize("keep", [0.3, 0.6, 0.9, -2])  # of the bytes; -2: all but the EOI
def test_a_truncated_jpeg_is_unreadable(tmp_path, progressive, exif_thumbnail, keep):
    from flowverify.errors import InputError
    from flowverify.io import read_image, read_mask

    data = _jpeg(progressive, exif_thumbnail)
    whole = tmp_path / "whole.jpg"
    whole.write_bytes(data + b"\x00trailing bytes after the EOI\n")  # allowed, as libjpeg does
    assert read_image(whole).shape == (64, 96, 3)
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data[: int(len(data) * keep)] if keep > 0 else data[:keep])
    with pytest.raises(InputError, match="truncated JPEG"):
        read_image(cut)
    assert read_mask(cut) is None


def test_a_truncated_png_is_unreadable(tmp_path):
    from flowverify.errors import InputError
    from flowverify.io import read_image

    data = cv2.imencode(".png", _texture_rgb((64, 96)))[1].tobytes()
    for keep in (len(data) // 2, len(data) - 12):  # half of it; all but the IEND chunk
        (tmp_path / "cut.png").write_bytes(data[:keep])
        with pytest.raises(InputError, match="cannot read image"):
            read_image(tmp_path / "cut.png")


def test_every_jpeg_of_the_shared_data_is_whole():
    """No false alarm on real files: the shared data's JPEGs (eth80, coco128, bsds500: 4,036
    files) all reach their end-of-image marker."""
    from flowverify.io import JPEG_SOI, jpeg_truncated

    from conftest import shared_data_dir

    files = [p for p in shared_data_dir().rglob("*") if p.suffix.lower() in (".jpg", ".jpeg")]
    if not files:
        pytest.skip("no JPEG in the shared data")
    blobs = ((p, p.read_bytes()) for p in files)
    assert [p for p, b in blobs if b[:3] == JPEG_SOI and jpeg_truncated(b)] == []


def test_verify_reports_a_truncated_scene(world, capsys):
    data = _jpeg()
    (world / "scene.jpg").write_bytes(data[: len(data) * 2 // 3])
    _edit_json(world / "images.json", lambda c: c["images"][0].update(file_name="scene.jpg"))
    assert main(verify_args(world)) == 1
    err = capsys.readouterr().err
    assert "skipped image 1" in err and "truncated JPEG" in err
    verified = json.loads((world / "out" / "verified.json").read_text())
    assert all("truncated JPEG" in r["failed_tests"][0] for r in verified)


# --- a batch in which no detection could be verified ---------------------------------------------


def _boxes(world: Path, *boxes) -> None:
    def edit(dets):
        for rec, box in zip(dets, boxes, strict=True):
            rec.update(bbox=box)

    _edit_json(world / "dets.json", edit)


def _verify(world: Path, capsys, matcher: str = "sift") -> tuple[int, str, list[dict]]:
    argv = verify_args(world)
    argv[argv.index("--matcher") + 1] = matcher
    rc = main(argv)
    err = capsys.readouterr().err
    return rc, err, json.loads((world / "out" / "verified.json").read_text())


def test_verify_where_every_box_lies_outside_its_image(world, capsys):
    _boxes(world, [500, 8, 40, 40], [50, -90, 30, 30], [-60, 20, 30, 40])
    rc, err, verified = _verify(world, capsys)
    assert rc == 1  # written, reported, non-zero
    assert "error: none of the 3 detections could be verified (e.g. box [500" in err
    assert all("outside the 96 x 64 image" in r["failed_tests"][0] for r in verified)


def test_verify_where_every_box_is_too_small_for_the_network(world, capsys):
    # apart from one another (SimObj passes), each crop below FlowMatchNet's 8 x 8 pixels
    _boxes(world, [10, 8, 4, 5], [50, 30, 5, 4], [80, 10, 3, 3])
    rc, err, verified = _verify(world, capsys, "flowmatchnet")
    assert rc == 1
    assert (
        "none of the 3 detections could be verified (e.g. box [10.0, 8.0, 4.0, 5.0] is 4 x 5" in err
    )
    assert all("at least 8 on its longer side" in r["failed_tests"][0] for r in verified)


@pytest.mark.parametrize(
    ("bad", "category", "reason"),
    [
        ([500, 8, 40, 40], 1, "box [500"),  # outside the image
        ([40.0, 20.0, 30.0, 40.0], 77, "unknown object id 77"),  # an object nobody enrolled
        ([60.0, 30.0, 4.0, 3.0], 1, "box [60.0, 30.0, 4.0, 3.0] is 4 x 3 pixels"),  # a few pixels
    ],
)
def test_verify_finishes_the_good_boxes_and_exits_non_zero_on_a_bad_one(
    world, capsys, bad, category, reason
):
    _boxes(world, [10.0, 8.0, 40.0, 40.0], bad, [40.0, 20.0, 30.0, 40.0])
    dets = json.loads((world / "dets.json").read_text())
    dets[1]["category_id"] = category
    (world / "dets.json").write_text(json.dumps(dets))
    rc, err, verified = _verify(world, capsys)
    assert rc == 1  # the good ones written, the bad one reported
    assert f"error: 1 of 3 detections could not be verified (e.g. {reason}" in err
    assert sum(r["best_viewpoint"] >= 0 for r in verified) == 2
    bad_row = next(r for r in verified if r["id"] == dets[1]["id"])
    assert reason in bad_row["failed_tests"][0] and not bad_row["passed"]


def test_show_draws_the_good_boxes_and_reports_one_outside_its_image(world, capsys):
    _boxes(world, [10.0, 8.0, 40.0, 40.0], [500, 8, 40, 40], [40.0, 20.0, 30.0, 40.0])
    ids = [str(d["id"]) for d in json.loads((world / "dets.json").read_text())]
    argv = verify_args(world)[:-4]  # without --jobs and --out-dir
    argv[0] = "show"
    sheet = world / "sheet.png"
    assert main([*argv, "--ids", ",".join(ids[:2]), "-o", str(sheet)]) == 1
    err = capsys.readouterr().err
    assert f"error: detection {ids[1]}: box [500" in err and "outside the 96 x 64 image" in err
    assert sheet.exists()  # the good one is drawn
    sheet.unlink()
    assert_refused(
        main, [*argv, "--ids", ids[1], "-o", str(sheet)], capsys, world, "nothing to draw"
    )
    assert not sheet.exists()


def test_verify_where_every_verified_detection_fails_is_a_result(world, capsys):
    """SIFT finds nothing to match on the random textures: "0 of 3 pass" is a result (exit 0)."""
    rc, err, verified = _verify(world, capsys)
    assert rc == 0 and not any(r["passed"] for r in verified)
    assert "could not be verified" not in err
    assert all(r["best_viewpoint"] >= 0 for r in verified)


def test_the_experiment_refuses_a_split_none_of_whose_detections_could_be_verified(
    tmp_path, monkeypatch
):
    from flowverify.errors import InputError
    from flowverify.experiments import stages
    from flowverify.experiments.config import ExperimentConfig
    from flowverify.formats import Detections
    from flowverify.verify import batch
    from flowverify.verify.verdict import Verdict

    (tmp_path / "val").mkdir()
    (tmp_path / "val" / "gt.json").write_text(json.dumps({"images": [], "annotations": []}))
    dets = Detections.from_records(
        [{"image_id": 1, "category_id": 1, "bbox": [0, 0, 5, 5], "score": 0.5}] * 2
    )
    reason = "box [0, 0, 5, 5] lies outside the 4 x 4 image"
    monkeypatch.setattr(stages, "make_verifier", lambda *a, **k: None)
    monkeypatch.setattr(
        batch, "verify_detections", lambda *a, **k: ([Verdict({}, -1, False, [reason])] * 2, [])
    )
    monkeypatch.setattr(batch, "write_outputs", lambda *a: pytest.fail("wrote the scores"))
    with pytest.raises(InputError, match="none of the 2 detections could be verified"):
        stages.verify_split(
            ExperimentConfig(), "eth80", "val", "sift", {}, dets, tmp_path, tmp_path / "out"
        )
