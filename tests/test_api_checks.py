"""The Python entry points check their arguments before any work (issue 11, "The Python API")."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import synthesize_database

from colmap_sdr import LocationOptions, MapperOptions, map_database, reconstruct


@pytest.fixture
def database(tmp_path) -> Path:
    path = tmp_path / "database.db"
    synthesize_database(path, relative_pose=True, num_frames=6)
    (tmp_path / "images").mkdir()
    return path


def test_nested_options_must_be_options_not_dicts():
    with pytest.raises(TypeError, match=r"MapperOptions.locations=\{'method': 'ls'\} but expected a LocationOptions"):
        MapperOptions(locations={"method": "ls"})
    assert MapperOptions(locations=LocationOptions(method="ls")).locations.method == "ls"


def test_map_database_takes_a_dict_of_options(database, tmp_path):
    models = map_database(database, tmp_path / "images", tmp_path / "out",
                          {"locations": {"method": "ls"}, "ba_refinements": 1})
    assert models[0].num_reg_images() == 6
    assert (tmp_path / "out" / "0" / "images.bin").is_file()


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"output_path": None}, TypeError, "output_path=None but expected a path"),
        ({"image_path": 3}, TypeError, "image_path=3 but expected a path"),
        ({"options": "fast"}, TypeError, "options='fast' but expected MapperOptions"),
        ({"options": {"ba_rounds": 2}}, ValueError, "unknown option ba_rounds"),
    ],
)
def test_map_database_refuses_bad_arguments_before_any_work(database, tmp_path, kwargs, error, message):
    arguments = {"database_path": database, "image_path": tmp_path / "images",
                 "output_path": tmp_path / "out", **kwargs}
    with pytest.raises(error, match=message):
        map_database(**arguments)
    assert not (tmp_path / "out").exists()


def test_a_text_file_as_database_is_a_value_error(tmp_path):
    text = tmp_path / "notes.db"
    text.write_text("not a database")
    (tmp_path / "images").mkdir()
    with pytest.raises(ValueError, match="not an SQLite database"):
        map_database(text, tmp_path / "images", tmp_path / "out")


def test_reconstruct_refuses_bad_arguments_before_any_work(tmp_path):
    (tmp_path / "images").mkdir()
    with pytest.raises(TypeError, match="output_path=None but expected a path"):
        reconstruct(tmp_path / "images", None)
    with pytest.raises(TypeError, match=r"options=\[1\] but expected ReconstructOptions"):
        reconstruct(tmp_path / "images", tmp_path / "out", [1])
    assert not (tmp_path / "out").exists()
