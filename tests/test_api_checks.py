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
                          {"locations": {"method": "ls"}, "refinement": {"ba_refinements": 1}})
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


@pytest.mark.parametrize(("table", "column"), [("images", "camera_id"), ("two_view_geometries", "qvec")])
def test_a_database_missing_a_column_is_named(database, tmp_path, table, column):
    import sqlite3
    from contextlib import closing

    with closing(sqlite3.connect(database)) as connection:
        if column == "camera_id":  # SQLite cannot drop a column a foreign key uses: rebuild
            connection.executescript(
                "CREATE TABLE images2 AS SELECT image_id, name FROM images; DROP TABLE images; "
                "ALTER TABLE images2 RENAME TO images;")
        else:
            connection.execute(f"ALTER TABLE {table} DROP COLUMN {column}")
        connection.commit()
    with pytest.raises(ValueError, match=f"its table {table} lacks the column.s. {column}"):
        map_database(database, tmp_path / "images", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_config_files_that_are_not_toml_name_the_file(tmp_path):
    from colmap_sdr.pipeline.presets import build_options

    latin1 = tmp_path / "latin1.toml"
    latin1.write_bytes('[mapper]\n# café\n'.encode("latin-1"))
    with pytest.raises(ValueError, match="latin1.toml is not UTF-8 text"):
        build_options(config=latin1)
    typo = tmp_path / "typo.toml"
    typo.write_text("[mapper.refinement]\nba_refinements = \"five\"\n")
    with pytest.raises(ValueError, match="mapper.refinement.ba_refinements='five' but expected an integer"):
        build_options(config=typo)
