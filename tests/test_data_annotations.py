"""The CrossTask release loader: the vendored counts, any root with the official layout, bad input."""

from __future__ import annotations

import shutil

import pytest

from ddn_rl.data.annotations import AnnotationError, load_crosstask
from ddn_rl.data.toy import write_toy_release


def test_vendored_release_has_the_published_counts():
    release = load_crosstask()
    assert len(release.tasks) == 18
    assert sum(t.num_steps for t in release.tasks.values()) == 133
    assert len(release.actions_105) == 133 and len(set(release.actions_105.values())) == 105
    assert len(release.videos) == 2750
    assert release.num_segments == 20919
    assert len(release.related_tasks) == 65 and len(release.val_videos) == 360
    for v in release.videos:
        assert all(a.start <= b.start for a, b in zip(v.segments, v.segments[1:]))
        assert all(1 <= s.step <= release.tasks[v.task].num_steps for s in v.segments)
    pdpp = release.split_lists("pdpp")
    assert (len(pdpp["train"]), len(pdpp["test"])) == (1943, 805)
    plate = release.split_lists("plate")
    assert (len(plate["train"]), len(plate["test"])) == (2200, 340)
    assert set(plate["test"]) <= set(release.val_videos)


def test_any_root_with_the_official_layout_gives_the_same_objects(tmp_path):
    root = write_toy_release(tmp_path / "toy", num_tasks=2, videos_per_task=3)
    a = load_crosstask(root)
    b = load_crosstask(root / "crosstask_release")  # the release folder itself also works
    assert a.tasks == b.tasks and a.videos == b.videos and a.val_videos == b.val_videos
    with pytest.raises(AnnotationError, match="not a CrossTask release root"):
        load_crosstask(tmp_path / "nowhere")


def _release_with(tmp_path, row: str, task_offset: int = 0):
    root = write_toy_release(tmp_path / "r", num_tasks=1, videos_per_task=1)
    ann = next((root / "crosstask_release" / "annotations").glob("*.csv"))
    lines = ann.read_text().splitlines()
    lines.insert(1, row)  # the bad row becomes line 2
    ann.write_text("\n".join(lines) + "\n")
    return root, ann


@pytest.mark.parametrize(
    "row, message",
    [
        ("1,2.0", "expected 'step,start,end'"),
        ("one,2.0,3.0", "expected an integer step"),
        ("1,2.0,nan", "finite"),
        ("0,2.0,3.0", "outside task"),
        ("6,2.0,3.0", "outside task"),  # toy tasks have 5 steps
        ("2,5.0,4.0", "end 4.0 < start 5.0"),
        ("2,-1.0,3.0", "negative time"),
    ],
)
def test_bad_annotation_rows_name_the_file_and_line(tmp_path, row, message):
    root, ann = _release_with(tmp_path, row)
    with pytest.raises(AnnotationError, match=message) as err:
        load_crosstask(root)
    assert f"{ann}:2" in str(err.value)


def test_annotation_for_an_unknown_task_names_the_file(tmp_path):
    root = write_toy_release(tmp_path / "r", num_tasks=1, videos_per_task=1)
    ann = next((root / "crosstask_release" / "annotations").glob("*.csv"))
    bad = ann.with_name("99999_someVideo.csv")
    shutil.copy(ann, bad)
    with pytest.raises(AnnotationError, match="unknown task 99999") as err:
        load_crosstask(root)
    assert str(bad) in str(err.value)


def test_malformed_task_file_names_the_file_and_line(tmp_path):
    root = write_toy_release(tmp_path / "r", num_tasks=2, videos_per_task=1)
    tasks = root / "crosstask_release" / "tasks_primary.txt"
    lines = tasks.read_text().splitlines()
    lines[3] = "7"  # first task declares 7 steps but lists 5
    tasks.write_text("\n".join(lines) + "\n")
    with pytest.raises(AnnotationError, match=f"{tasks}:5: task .* declares 7 steps but lists 5"):
        load_crosstask(root)


def test_malformed_video_list_row_names_the_file_and_line(tmp_path):
    root = write_toy_release(tmp_path / "r", num_tasks=1, videos_per_task=2)
    videos = root / "crosstask_release" / "videos.csv"
    videos.write_text(videos.read_text() + "not-a-task,abc\n")
    with pytest.raises(AnnotationError, match=f"{videos}:3"):
        load_crosstask(root)


@pytest.mark.parametrize("text", ["", "\n\n  \n"])
def test_an_empty_task_file_says_it_lists_no_tasks(tmp_path, text):
    root = write_toy_release(tmp_path / "r", num_tasks=1, videos_per_task=1)
    tasks = root / "crosstask_release" / "tasks_primary.txt"
    tasks.write_text(text)  # was: "annotation for unknown task 10001", naming an annotation file
    with pytest.raises(AnnotationError, match="no tasks") as err:
        load_crosstask(root)
    assert str(err.value).startswith(f"{tasks}: ")
