"""The Python entry points check their arguments before any work (issue 11, "The Python API")."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import synthesize_database

from colmap_sdr import (
    LocationOptions, MapperOptions, estimate_rotations, map_database, read_view_graph, reconstruct,
)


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


# --- every public entry point takes options as the README says, and checks its arguments ----
# (issue 27)

def _lines(n: int = 6):
    import numpy as np

    t = np.random.default_rng(0).normal(size=(n, 3))
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])
    return edges, t[edges[:, 0]] - t[edges[:, 1]]


def _options_entries():
    """Each public function taking options: (name, call(options), options class)."""
    import numpy as np

    from colmap_sdr import (
        DistributedOptions,
        RotationOptions,
        estimate_locations,
        estimate_locations_distributed,
        estimate_rotations,
    )
    from colmap_sdr.motion.rotation_refine import RotationRefineOptions, refine_rotations

    from colmap_sdr import LocationProblem, LowRankOptions
    from colmap_sdr.locations.admm import solve_sdr_admm
    from colmap_sdr.locations.lowrank import solve_sdr_lowrank
    from colmap_sdr.locations.problem import AdmmOptions

    edges, directions = _lines()
    rotations = np.repeat(np.eye(3)[None], len(edges), axis=0)
    problem = LocationProblem(edges=edges, directions=directions, num_nodes=6)
    return {
        "solve_sdr_lowrank": (lambda o: solve_sdr_lowrank(problem, o), {"max_rank": 10},
                              LowRankOptions),
        "solve_sdr_admm": (lambda o: solve_sdr_admm(problem, o), {"max_iterations": 20},
                           AdmmOptions),
        "estimate_locations": (lambda o: estimate_locations(edges, directions, 6, o),
                               {"method": "ls"}, LocationOptions),
        "estimate_locations_distributed": (
            lambda o: estimate_locations_distributed(edges, directions, 6, o),
            {"executor": "serial", "show_progress": False}, DistributedOptions),
        "estimate_rotations": (lambda o: estimate_rotations(6, edges, rotations, o),
                               {"max_iterations": 3}, RotationOptions),
        "refine_rotations": (lambda o: refine_rotations(np.repeat(np.eye(3)[None], 6, axis=0),
                                                        edges, rotations, o),
                             {"max_iterations": 3}, RotationRefineOptions),
    }


@pytest.mark.parametrize("entry", sorted(_options_entries()))
def test_options_may_be_a_dict_and_a_wrong_class_is_named(entry):
    call, values, cls = _options_entries()[entry]
    call(values)  # a dict of the fields, as the README says
    with pytest.raises(TypeError, match=rf"^options is a MapperOptions but expected "
                                        rf"{cls.__name__}, a dict of its fields, or None$"):
        call(MapperOptions())
    with pytest.raises(ValueError, match="unknown option no_such_field"):
        call({"no_such_field": 1})


def test_the_database_stages_take_a_dict_of_options(database, tmp_path):
    from colmap_sdr import estimate_lines, estimate_rotations, global_mapping, read_view_graph

    graph = read_view_graph(database, {"min_num_inliers": 10})
    assert graph.num_nodes == 6
    with pytest.raises(TypeError, match="options is a MapperOptions but expected ViewGraphOptions"):
        read_view_graph(database, MapperOptions())
    rotations = estimate_rotations(graph.num_nodes, graph.edges, graph.relative_rotations)
    assert estimate_lines(graph, rotations.rotations, {"solver": "pca"}).edges.shape[0] > 0
    with pytest.raises(TypeError, match="options is a MapperOptions but expected LineOptions"):
        estimate_lines(graph, rotations.rotations, MapperOptions())
    models = global_mapping(database, tmp_path / "images", tmp_path / "out",
                            {"locations": {"method": "ls"}, "refinement": {"ba_refinements": 1}})
    assert models[0].num_reg_images() == 6


def test_global_mapping_checks_its_arguments_before_mapping(database, tmp_path, monkeypatch):
    from colmap_sdr import global_mapping
    from colmap_sdr.pipeline import mapper

    def no_run(*args, **kwargs):
        raise AssertionError("the mapper ran")

    monkeypatch.setattr(mapper, "run_checked_mapper", no_run)
    images = tmp_path / "images"
    with pytest.raises(TypeError, match="^output_path=None but expected a path"):
        global_mapping(database, images, None)
    with pytest.raises(TypeError, match="^image_path=3 but expected a path"):
        global_mapping(database, 3, tmp_path / "out")
    with pytest.raises(TypeError, match="^options is a LocationOptions but expected MapperOptions"):
        global_mapping(database, images, tmp_path / "out", LocationOptions())
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("overwrite", ["no", 1, None])
def test_overwrite_must_be_a_bool(database, tmp_path, overwrite):
    from colmap_sdr import reconstruct

    images = tmp_path / "images"
    with pytest.raises(ValueError, match=rf"^overwrite={overwrite!r} but expected true or false$"):
        map_database(database, images, tmp_path / "out", overwrite=overwrite)
    with pytest.raises(ValueError, match=rf"^overwrite={overwrite!r} but expected true or false$"):
        reconstruct(images, tmp_path / "out", overwrite=overwrite)
    assert not (tmp_path / "out").exists()


def _bad_lines():
    edges, directions = _lines()
    return [
        ({"edges": None}, r"^edges=None but expected an \(m, 2\) array of node indices$"),
        ({"edges": [["a", "b"]], "directions": directions[:1], "num_nodes": None},
         r"^edges must hold integer node indices, got dtype <U1$"),
        ({"edges": [[0, 1], [1]], "directions": directions[:2]},
         r"^edges=\[\[0, 1\], \[1\]\] but expected an \(m, 2\) array of node indices$"),
        ({"directions": None}, r"^directions=None but expected an \(m, d\) array of numbers$"),
        ({"directions": [["a", "b", "c"]] * len(edges)},
         r"^directions must hold numbers, got dtype <U1$"),
        ({"num_nodes": [6]}, r"^num_nodes=\[6\] but expected a positive integer$"),
        ({"num_nodes": "6"}, r"^num_nodes='6' but expected a positive integer$"),
        # Isolated nodes counted without a count per node (10**12 of them would not fit).
        ({"num_nodes": 10**12}, r"^node 6 has no edge \(999999999994 isolated node\(s\)"),
    ]


@pytest.mark.parametrize("distributed", [False, True], ids=["sdr", "distributed"])
@pytest.mark.parametrize(("change", "message"), _bad_lines())
def test_location_arguments_are_named(change, message, distributed):
    from colmap_sdr import estimate_locations, estimate_locations_distributed

    edges, directions = _lines()
    arguments = {"edges": edges, "directions": directions, "num_nodes": 6, **change}
    solve = estimate_locations_distributed if distributed else estimate_locations
    with pytest.raises(ValueError, match=message):
        solve(**arguments)



@pytest.mark.parametrize("empty", ["", "  "])
def test_an_empty_path_is_no_path(tmp_path, empty, monkeypatch):
    # An empty output path would be the current folder: refused, nothing written there.
    import colmap_sdr

    monkeypatch.chdir(tmp_path)
    for call in (lambda: colmap_sdr.reconstruct(tmp_path, empty),
                 lambda: colmap_sdr.global_mapping(tmp_path / "db", tmp_path, empty),
                 lambda: colmap_sdr.map_database(tmp_path / "db", tmp_path, empty)):
        with pytest.raises(ValueError, match="is empty but expected a path"):
            call()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("client", ["tcp://127.0.0.1:1", 5])
def test_a_client_that_is_no_dask_client_is_named(client, tmp_path):
    import numpy as np

    import colmap_sdr
    from colmap_sdr.locations.synthetic import erdos_renyi_edges

    rng = np.random.default_rng(0)
    edges = erdos_renyi_edges(12, 8, rng)
    directions = rng.normal(size=(len(edges), 3))
    with pytest.raises(TypeError, match="client=.* but expected a dask.distributed.Client"):
        colmap_sdr.estimate_locations_distributed(
            edges, directions, options={"executor": "dask", "max_patch_size": 10}, client=client)
    with pytest.raises(TypeError, match="client=.* but expected a dask.distributed.Client"):
        colmap_sdr.run_mapper(tmp_path / "db", tmp_path, client=client)


@pytest.mark.parametrize("relative", ["R", [[["a"] * 3] * 3] * 2, np.ones((2, 3, 3), dtype=bool)])
def test_relative_rotations_that_are_no_numbers_are_named(relative):
    with pytest.raises(ValueError, match="relative_rotations"):
        estimate_rotations(3, np.array([[0, 1], [1, 2]]), relative)


@pytest.mark.parametrize("path", [None, 5])
def test_read_view_graph_names_a_database_path_that_is_no_path(path):
    for check in (True, False):
        with pytest.raises(TypeError, match=f"database_path={path} but expected a path"):
            read_view_graph(path, check=check)
