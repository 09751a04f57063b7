import argparse
import json
import subprocess
import sys

import pytest

from flowverify.cli import main

from conftest import WRGBD_CATS
from hostile import eval_world


@pytest.fixture
def files(tmp_path):
    return eval_world(tmp_path, "fprec.json")


def test_evaluate_json_and_plot(files, capsys):
    assert (
        main(
            [
                "evaluate",
                str(files / "gt.json"),
                str(files / "dets.json"),
                "--json",
                "--pr-plot",
                str(files / "pr.png"),
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"map", "max_precision", "per_class"} and 0 < out["map"] < 1
    assert (files / "pr.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_says_what_passing_means(tmp_path, capsys):
    # verdicts in the detections (verify's "passed"): how many pass, the share of them that are
    # right, the share of the right ones that pass
    gt = {
        "images": [{"id": i, "file_name": f"{i}.png", "width": 100, "height": 100} for i in (1, 2)],
        "categories": [{"id": 7, "name": "mug"}],
        "annotations": [
            {"id": 1, "image_id": 1, "category_id": 7, "bbox": [10, 10, 20, 20], "area": 400},
            {"id": 2, "image_id": 2, "category_id": 7, "bbox": [50, 50, 30, 30], "area": 900},
        ],
    }
    boxes = [(1, [10, 10, 20, 20], True), (2, [50, 50, 30, 30], False), (1, [70, 0, 9, 9], True)]
    dets = [
        {"image_id": i, "category_id": 7, "bbox": b, "score": 0.9 - 0.1 * k, "passed": ok}
        for k, (i, b, ok) in enumerate(boxes)
    ]
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    (tmp_path / "verified.json").write_text(json.dumps(dets))
    assert (
        main(["evaluate", str(tmp_path / "gt.json"), str(tmp_path / "verified.json"), "--json"])
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["passed"] == {"accepted": 2, "precision": 0.5, "recall": 0.5}
    assert main(["evaluate", str(tmp_path / "gt.json"), str(tmp_path / "verified.json")]) == 0
    table = capsys.readouterr().out
    assert "right among passed" in table and "| 2 | 0.500 | 0.500 |" in table


def test_simobj_rerank_tune_ablate_pipeline(files, capsys):
    d = str(files / "dets.json")
    assert main(["simobj", d, "-o", str(files / "simobj.json"), "--viewpoints", "2"]) == 0
    assert (
        main(
            [
                "rerank",
                d,
                "--score",
                f"{files}/fprec.json:0.5",
                "--score",
                f"{files}/simobj.json:0",
                "-o",
                str(files / "rr.json"),
            ]
        )
        == 0
    )
    rr = json.loads((files / "rr.json").read_text())
    assert len(rr) == len(json.loads((files / "dets.json").read_text()))
    assert {"verified", "detector_score", "score"} <= set(rr[0])
    assert (
        main(
            [
                "tune",
                str(files / "gt.json"),
                d,
                "--score",
                f"{files}/fprec.json:0,0.5",
                "--score",
                f"{files}/simobj.json",
                "--grid",
                "0,0.1",
                "--csv",
                str(files / "grid.csv"),
                "-o",
                str(files / "best.json"),
                "--jobs",
                "1",
            ]
        )
        == 0
    )
    assert len((files / "grid.csv").read_text().splitlines()) == 1 + 2 * 2
    best = json.loads((files / "best.json").read_text())
    assert set(best["best"]["thresholds"]) == {"fprec", "simobj"}
    assert (
        main(
            [
                "ablate",
                str(files / "gt.json"),
                d,
                "--score",
                f"{files}/fprec.json:0.5",
                "--md",
                str(files / "ab.md"),
            ]
        )
        == 0
    )
    assert "All tests - fprec" in (files / "ab.md").read_text()
    # a re-ranked file is itself a valid results file
    assert main(["evaluate", str(files / "gt.json"), str(files / "rr.json")]) == 0


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (
            lambda dets, scores: dets.__setitem__(0, dict(dets[0], image_id="nowhere")),
            "image_id 'nowhere'",
        ),
        (
            lambda dets, scores: dets.__setitem__(0, dict(dets[0], bbox=[1, 1, -2, 3])),
            "width and height",
        ),
        (lambda dets, scores: scores.pop(), "misses 1 of"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(files, capsys, mutate, message):
    dets = json.loads((files / "dets.json").read_text())
    scores = json.loads((files / "fprec.json").read_text())
    mutate(dets, scores)
    (files / "bad.json").write_text(json.dumps(dets))
    (files / "badscores.json").write_text(json.dumps(scores))
    rc = main(
        [
            "tune",
            str(files / "gt.json"),
            str(files / "bad.json"),
            "--score",
            str(files / "badscores.json"),
            "--csv",
            str(files / "g.csv"),
            "-o",
            str(files / "b.json"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and message in err and err.count("\n") == 1
    assert not (files / "g.csv").exists() and not (files / "b.json").exists()


def test_malformed_json_exit_2(tmp_path, capsys):
    (tmp_path / "gt.json").write_text("{not json")
    assert main(["evaluate", str(tmp_path / "gt.json"), str(tmp_path / "gt.json")]) == 2
    assert "malformed JSON" in capsys.readouterr().err


def test_console_script_on_published_files(wrgbd):
    # The README's first job, through the installed entry point and without importing torch.
    cmd = [
        sys.executable,
        "-c",
        "import sys; from flowverify.cli import main; rc = main(sys.argv[1:]); "
        "assert 'torch' not in sys.modules; sys.exit(rc)",
        "evaluate",
        str(wrgbd / "WRGBD_GT.json"),
        str(wrgbd / "TDID_RGBD_OUT_030.json"),
        "--cat-ids",
        ",".join(map(str, WRGBD_CATS)),
        "--json",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    figures = json.loads(out)
    assert (round(figures["map"], 3), round(figures["max_precision"], 3)) == (0.222, 0.587)


def test_an_os_error_on_a_user_file_exits_2(files, capsys):
    blocker = files / "gt.json"  # a file where the plot's folder should be
    rc = main(
        ["evaluate", str(blocker), str(files / "dets.json"), "--pr-plot", f"{blocker}/pr.png"]
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("flowverify: error:") and err.count("\n") == 1


def test_a_library_bug_is_not_reported_as_bad_input(files, monkeypatch):
    from flowverify.evaluate import CocoEvaluator

    def broken(self):
        raise ValueError("a bug, not bad input")

    monkeypatch.setattr(CocoEvaluator, "evaluate", broken)
    with pytest.raises(ValueError, match="a bug"):
        main(["evaluate", str(files / "gt.json"), str(files / "dets.json")])


def test_help_opens_for_a_user_and_groups_every_command(capsys):
    from flowverify.cli import COMMAND_GROUPS, build_parser

    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    description = text.split("\n\n")[1]
    assert description.startswith("Find your own objects in photos")
    assert "parses arguments" not in text and "--quiet" in text
    sub = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    commands = sub[0].choices
    listing = text[text.index("set up:") :]
    titles = [line[:-1] for line in listing.splitlines() if line and not line.startswith(" ")]
    assert titles == ["set up", "find", "verify", "evaluate", "train", "serve"]
    listed = [line.split()[0] for line in listing.splitlines() if line.startswith("  ")]
    assert sorted(listed) == sorted(commands)  # every command, each once
    assert [c for names in COMMAND_GROUPS.values() for c in names] == listed
