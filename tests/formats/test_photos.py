"""The COCO image list made from photos and folders (``--images``, ``find``)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from flowverify.errors import InputError
from flowverify.formats.photos import photo_list


def _photo(path, w=40, h=30):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((h, w, 3), 128, np.uint8))
    return path


@pytest.fixture
def photos(tmp_path):
    _photo(tmp_path / "a" / "b.png", 40, 30)
    _photo(tmp_path / "a" / "A.JPG", 50, 20)
    _photo(tmp_path / "a" / "c.jpeg", 16, 16)
    _photo(tmp_path / "a" / "deeper" / "skipped.png")  # a folder's own photos, not its sub-folders'
    (tmp_path / "a" / "notes.txt").write_text("not a photo")
    _photo(tmp_path / "z" / "x.png", 20, 24)
    (tmp_path / "z" / "broken.png").write_bytes(b"not an image")
    return tmp_path


def test_folders_and_files_give_sorted_numbered_entries_with_sizes(photos):
    listed = photo_list([photos / "z" / "x.png", photos / "a", photos / "z" / "broken.png"])
    assert listed.root == str(photos)  # the deepest folder that holds them all
    assert listed.images == [
        {"id": 1, "file_name": "a/A.JPG", "width": 50, "height": 20},  # suffixes in any case
        {"id": 2, "file_name": "a/b.png", "width": 40, "height": 30},
        {"id": 3, "file_name": "a/c.jpeg", "width": 16, "height": 16},
        {"id": 4, "file_name": "z/broken.png"},  # no size: the command that reads it reports it
        {"id": 5, "file_name": "z/x.png", "width": 20, "height": 24},
    ]


def test_the_same_photos_give_the_same_ids_whatever_the_order_and_repeats(photos):
    a = photo_list([photos / "a", photos / "z"])
    b = photo_list([photos / "z", photos / "a" / "b.png", photos / "a"])
    assert a == b


def test_one_folder_is_its_own_root(photos):
    listed = photo_list([photos / "z"])
    assert listed.root == str(photos / "z")
    assert [i["file_name"] for i in listed.images] == ["broken.png", "x.png"]


@pytest.mark.parametrize(
    "name, message",
    [
        ("missing.png", "no such file or folder"),  # a typo
        ("a/notes.txt", "not a photo"),  # named, but not a photo
        ("empty", "no photos"),  # a folder without photos
    ],
)
def test_bad_paths_are_refused_with_their_name(photos, name, message):
    (photos / "empty").mkdir()
    with pytest.raises(InputError, match=message) as err:
        photo_list([photos / name])
    assert name.split("/")[-1] in str(err.value)
