"""The output-path rules in bordertwin.outputs: refusals before anything is written, strict JSON."""

import json
import os

import numpy as np
import pytest

from bordertwin.outputs import OutputError, inside, output_dir, output_file, to_json


def test_output_dir_creates_nested_folders(tmp_path):
    out = output_dir(tmp_path / "a" / "b")
    assert out.is_dir()


def test_output_dir_refuses_a_file(tmp_path):
    f = tmp_path / "f"
    f.write_text("keep")
    with pytest.raises(OutputError, match="not a folder"):
        output_dir(f)
    assert f.read_text() == "keep"


@pytest.mark.parametrize("path", ["/proc/bordertwin", "/sys/x", "/dev/shm/../null/x"])
def test_pseudo_file_systems_are_never_outputs(path):
    with pytest.raises(OutputError, match="not a place for output"):
        output_dir(path)
    with pytest.raises(OutputError, match="not a place for output"):
        output_file(path)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_output_dir_refuses_a_read_only_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(OutputError, match="not writable"):
            output_dir(ro / "run")
        with pytest.raises(OutputError, match="not writable"):
            output_file(ro / "x.rrd")
    finally:
        ro.chmod(0o700)


def test_output_file_never_overwrites_without_force(tmp_path):
    f = tmp_path / "x.rrd"
    f.write_text("old")
    with pytest.raises(OutputError, match="exists"):
        output_file(f)
    assert output_file(f, force=True) == f
    assert f.read_text() == "old"


def test_output_file_is_never_an_input_even_with_force(tmp_path):
    src = tmp_path / "ep.mcap"
    src.write_bytes(b"data")
    link = tmp_path / "link.mcap"
    link.symlink_to(src)
    for spelling in (src, tmp_path / "." / "ep.mcap", link):
        with pytest.raises(OutputError, match="input"):
            output_file(spelling, force=True, inputs=[src])
    assert src.read_bytes() == b"data"


def test_output_file_refuses_a_folder_and_a_missing_parent(tmp_path):
    with pytest.raises(OutputError, match="is a folder"):
        output_file(tmp_path, force=True)
    with pytest.raises(OutputError, match="no such folder"):
        output_file(tmp_path / "nope" / "x.rrd")


@pytest.mark.parametrize("name", ["../x.mcap", "/tmp/x.mcap", "a/../../x.mcap"])
def test_inside_refuses_names_that_leave_the_folder(tmp_path, name):
    with pytest.raises(OutputError, match="outside"):
        inside(tmp_path, name)


def test_inside_refuses_a_link_that_leaves_the_folder(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "esc").symlink_to(tmp_path)
    with pytest.raises(OutputError, match="outside"):
        inside(out, "esc/x.mcap")
    assert inside(out, "ep-1.mcap") == out / "ep-1.mcap"


def test_to_json_writes_null_for_non_finite_numbers():
    text = to_json({"a": float("nan"), "b": [np.float64("-inf"), 1.5, np.int64(3)], "c": (float("inf"),)})
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [None, 1.5, 3], "c": [None]}
