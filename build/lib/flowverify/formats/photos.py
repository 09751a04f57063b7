"""A COCO image list made from photos and folders of photos, for the commands that take
``--images`` (``detect``, ``verify``, ``show``, ``find``) instead of ``--coco`` and
``--image-root``.

A folder contributes its ``.jpg``, ``.jpeg`` and ``.png`` files (any case; not its sub-folders);
a file named on the command line must have one of those suffixes. The photos are sorted by their
path relative to the image root, the deepest folder that holds them all, and numbered ``1..N`` in
that order, so that the same photos give the same ids in every command. An entry has ``id``,
``file_name`` (relative to the root, ``/``-separated) and, when the file's header gives them,
``width`` and ``height``; a photo whose header cannot be read is listed without them, and the
command that reads it reports it (its other photos are done).

:class:`ImageSource` is what a command works on either way: a COCO file's images (with
``--image-root``) or these (:func:`photo_source`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from flowverify.errors import InputError
from flowverify.formats.coco import index_images
from flowverify.io import image_size

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class PhotoList:
    """The COCO ``images`` made from photos: ``images`` (``[{id, file_name, width?, height?}]``)
    and ``root``, the folder the file names are relative to."""

    images: list[dict]
    root: str


def _absolute(path: Path) -> Path:
    return Path(os.path.abspath(path))  # links kept: the names are the user's


def _is_photo(path: Path) -> bool:
    return path.suffix.lower() in PHOTO_SUFFIXES


def find_photos(paths: list[str | os.PathLike]) -> list[Path]:
    """The photo files of ``paths`` (files and folders), absolute, each once, unsorted; a missing
    path, a file that is not a photo or a folder without photos raises InputError."""
    found: dict[Path, None] = {}
    for given in paths:
        path = Path(given)
        if path.is_dir():
            inside = [p for p in path.iterdir() if p.is_file() and _is_photo(p)]
            if not inside:
                raise InputError(
                    f"no photos ({', '.join(PHOTO_SUFFIXES)}) in this folder", str(given)
                )
            found.update(dict.fromkeys(_absolute(p) for p in inside))
        elif path.is_file():
            if not _is_photo(path):
                raise InputError(
                    f"not a photo: the name must end in {', '.join(PHOTO_SUFFIXES)}", str(given)
                )
            found[_absolute(path)] = None
        else:
            raise InputError("no such file or folder", str(given))
    if not found:
        raise InputError("no photos given")
    return list(found)


def photo_list(paths: list[str | os.PathLike]) -> PhotoList:
    """The COCO image list of the photos in ``paths`` (see the module docstring)."""
    files = find_photos(paths)
    root = Path(os.path.commonpath([str(p.parent) for p in files]))
    names = sorted(p.relative_to(root).as_posix() for p in files)
    images = []
    for k, name in enumerate(names, 1):
        entry: dict = {"id": k, "file_name": name}
        size = image_size(root / name)
        if size is not None:
            entry["width"], entry["height"] = size
        images.append(entry)
    return PhotoList(images, str(root))


@dataclass(frozen=True)
class ImageSource:
    """The images a command works on (a COCO file's, or photos'): COCO ``images`` entries, the
    ``root`` their file names are relative to, ``label`` (what messages name: the COCO file or
    the photos) and ``index``, ``{image_id: ImageEntry}``, validated."""

    images: list[dict]
    root: str
    label: str
    index: dict


def photo_source(paths: list[str | os.PathLike]) -> ImageSource:
    """The :class:`ImageSource` of photos and folders of photos (:func:`photo_list`)."""
    photos = photo_list(paths)
    label = "the photos given"
    return ImageSource(
        photos.images, photos.root, label, index_images(photos.images, photos.root, label)
    )
