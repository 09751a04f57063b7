"""The output policy (formats/outputs.py): what check_outputs refuses, how staged_dir replaces."""

from __future__ import annotations

import os

import pytest

from flowverify.errors import InputError
from flowverify.formats.outputs import check_outputs, staged_dir, write_files


@pytest.fixture
def folder(tmp_path):
    (tmp_path / "in.json").write_text("[]")
    return tmp_path


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        # a hard link is the same file under another name
        ({"inputs": ["in.json"], "files": ["hard.json"]}, "would overwrite the input"),
        # the same path spelled two ways
        ({"files": ["a.json", "./sub/../a.json"]}, "two outputs on one path"),
        # a folder output that holds an input would delete it when replaced
        ({"inputs": ["res/in2.json"], "dirs": ["res"]}, "lies in this output folder"),
        # a folder with someone else's files is not replaced
        ({"dirs": ["res"], "dir_contents": {"verified.json"}}, "does not write"),
        # a work folder that is a file
        ({"work_dirs": ["in.json"]}, "is a file"),
    ],
)
def test_check_outputs_refuses(folder, kwargs, message):
    os.link(folder / "in.json", folder / "hard.json")
    (folder / "res").mkdir()
    (folder / "res" / "in2.json").write_text("{}")
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        with pytest.raises(InputError, match=message):
            check_outputs(**kwargs)
    finally:
        os.chdir(cwd)


def test_check_outputs_accepts_new_paths_and_previous_results(folder):
    (folder / "res").mkdir()
    (folder / "res" / "verified.json").write_text("[]")
    check_outputs(
        inputs=[folder / "in.json"],
        files=[folder / "new" / "deep" / "o.json"],  # folders are created on writing
        dirs=[folder / "res"],
        dir_contents={"verified.json", "config.json"},
    )
    assert sorted(p.name for p in folder.iterdir()) == ["in.json", "res"]  # the probe is gone


def test_staged_dir_keeps_the_old_folder_on_error(folder):
    res = folder / "res"
    res.mkdir()
    (res / "old.json").write_text("old")
    with pytest.raises(RuntimeError), staged_dir(res) as stage:
        (stage / "new.json").write_text("new")
        raise RuntimeError("failed half way")
    assert [p.name for p in res.iterdir()] == ["old.json"]
    with staged_dir(res) as stage:
        (stage / "new.json").write_text("new")
    assert [p.name for p in res.iterdir()] == ["new.json"]
    assert sorted(p.name for p in folder.iterdir()) == ["in.json", "res"]  # no stage, no old


def test_write_files_writes_each_payload(folder):
    write_files({folder / "a.txt": "a", folder / "b.bin": b"\x00"})
    assert (folder / "a.txt").read_text() == "a" and (folder / "b.bin").read_bytes() == b"\x00"
