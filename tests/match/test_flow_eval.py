"""``flow-eval`` prints its tables and writes its JSON on both pair sources, with the baselines
of the same run; the network beats identity on the pairs it is measured on."""

import json

import pytest

pytest.importorskip("torch")

from flowverify.cli import main

from conftest import shared_data_dir


@pytest.mark.parametrize(
    "source, target_bin", [("synthetic", "0-30 deg"), ("stage1", None)], ids=["synthetic", "stage1"]
)
def test_flow_eval_tables(tmp_path, capsys, source, target_bin):
    data = shared_data_dir()
    if not (data / "bsds500").is_dir() or not (data / "coco128").is_dir():
        pytest.skip(f"coco128/bsds500 not found under {data}")
    out = tmp_path / "table.json"
    args = ["flow-eval", "--source", source, "--pairs", "3", "--threads", "1"]
    assert main([*args, "--data", str(data), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    for metric in ("PCK5", "PCK3", "PCK1", "EPE"):
        assert f"\n{metric} by " in printed
    table = json.loads(out.read_text())
    assert set(table) >= {"flowmatchnet", "sift_homography", "identity", "sift_failures"}
    assert table["flowmatchnet"]["all"]["pairs"] == 3
    assert table["flowmatchnet"]["all"]["epe"] < table["identity"]["all"]["epe"]
    if target_bin:
        inside = table["identity"][target_bin]["pairs"]
        parts = [v["pairs"] for k, v in table["identity"].items() if k in ("0-15 deg", "15-30 deg")]
        assert inside == sum(parts)


def test_flow_eval_val_split_and_refusal(tmp_path, capsys):
    data = shared_data_dir()
    if not (data / "bsds500").is_dir():
        pytest.skip(f"bsds500 not found under {data}")
    args = ["flow-eval", "--pairs", "1", "--threads", "1", "--data", str(data)]
    assert main([*args, "--split", "val"]) == 0
    assert "synthetic family, val objects" in capsys.readouterr().out
    assert main([*args, "--source", "stage1", "--split", "val"]) == 2
    assert "--split applies to --source synthetic" in capsys.readouterr().err
