"""``find``'s page: the summary per object, the pictures by relative path, names escaped."""

from __future__ import annotations

from flowverify.found import FoundPage, index_html, picture_name, summary_rows


def _r(image_id, cat, passed):
    return {"image_id": image_id, "category_id": cat, "passed": passed, "detector_score": 0.5}


RESULTS = [_r(1, 1, True), _r(1, 1, False), _r(2, 1, True), _r(2, 2, False), _r(2, 1, True)]
NAMES = {1: "mug", 2: "<b>cup</b>", 3: "never seen"}


def test_the_summary_counts_found_refused_and_photos_per_object():
    assert summary_rows(RESULTS, NAMES) == [
        {"object": "<b>cup</b>", "found": 0, "refused": 1, "photos": 0},
        {"object": "mug", "found": 3, "refused": 1, "photos": 2},
        {"object": "never seen", "found": 0, "refused": 0, "photos": 0},  # enrolled, not detected
    ]


def test_the_page_links_pictures_relatively_and_escapes_what_users_named():
    images = [
        {"id": 1, "file_name": "a b/photo #1.jpg"},
        {"id": 2, "file_name": "x.png"},
        {"id": 3, "file_name": "<bad>.png"},
    ]
    page = index_html(images, FoundPage(RESULTS, NAMES, 3), {3: "cannot read image"})
    assert picture_name(images[0]) == "pictures/0001-photo__1.jpg"
    assert 'src="pictures/0001-photo__1.jpg"' in page and 'src="pictures/0002-x.jpg"' in page
    assert page.count("<img ") == 2  # the unreadable photo is listed, not drawn
    assert "&lt;bad&gt;.png: cannot read image" in page
    assert "&lt;b&gt;cup&lt;/b&gt;" in page and "<b>cup</b>" not in page
    assert "<h1>3 found in 3 photos (2 candidates refused)</h1>" in page
    assert "http" not in page and "<script" not in page
